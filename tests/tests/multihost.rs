//! The cell across hosts: every component its own OS process in its own network namespace (router,
//! camera, two inference workers, consensus, arm, and an observer running `urs watch`), joined
//! over real veth links through a bridge, all Zenoh traffic through the router host. Then the
//! failure cases, each checked against an undisturbed session: a worker killed with SIGKILL, the
//! camera's link cut for longer than the Zenoh lease, consensus killed and restarted, the arm-bridge
//! killed and restarted on its journal; and large frames over a throttled link (tc).
//!
//! Needs root and iproute2 (CI runs as root); elsewhere the tests say why and skip, unless
//! `URS_REQUIRE_NETNS=1` (set by the README's test command) makes that a failure.
//! Zenoh's shared-memory transport, which would bypass the namespaces, is not compiled in (the
//! workspace does not enable zenoh's `shared-memory` feature).
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::mpsc;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::Value;
use urs_tests::netns::{self, Hosts};
use urs_tests::{model_options, sample_dir, urs_bin, worker_options, Proc};

/// One topology at a time: the machine has two cores and the cases measure recovery, not speed.
static SERIAL: Mutex<()> = Mutex::new(());

/// The start of every case: `None` (the case is skipped, and says why) without network
/// namespaces or the model; otherwise the lock that runs the cases one at a time.
fn serial_case() -> Option<MutexGuard<'static, ()>> {
    if let Some(reason) = netns::skip_reason() {
        eprintln!("skipped: {reason}");
        return None;
    }
    model_options()?;
    Some(SERIAL.lock().unwrap_or_else(|e| e.into_inner()))
}

const HOSTS: [&str; 7] = ["router", "cam", "w1", "w2", "cons", "arm", "obs"];

struct Cell {
    hosts: Hosts,
    cell: String,
    logs: Logs,
    procs: BTreeMap<String, Proc>,
    journal: PathBuf,
}

/// The nodes' logs: removed after a passing test, kept (and named) after a failing one.
struct Logs(PathBuf);

impl Logs {
    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for Logs {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("node logs kept in {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

impl Cell {
    fn new(tag: &str) -> Self {
        let hosts = Hosts::build(tag, &HOSTS).unwrap();
        let logs = std::env::temp_dir().join(format!("urs-multihost-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&logs).unwrap();
        let logs = Logs(logs);
        let journal = logs.path().join("arm.journal");
        Self {
            hosts,
            cell: format!("mh{tag}"),
            logs,
            procs: BTreeMap::new(),
            journal,
        }
    }

    fn router_endpoint(&self) -> String {
        format!("tcp/{}:7447", self.hosts.host("router").ip)
    }

    /// The options every node gets: a Zenoh client of the router host.
    fn bus(&self) -> Vec<String> {
        vec![
            "--mode".into(),
            "client".into(),
            "--connect".into(),
            self.router_endpoint(),
        ]
    }

    fn spawn(
        &mut self,
        name: &str,
        host: &str,
        args: &[String],
        stdout: bool,
    ) -> &mut std::process::Child {
        let log_path = self.logs.path().join(format!("{name}.log"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log_path)
            .unwrap();
        let child = self
            .hosts
            .command(host, &urs_bin())
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(if stdout {
                Stdio::piped()
            } else {
                Stdio::null()
            })
            .stderr(log)
            .spawn()
            .unwrap();
        self.procs.insert(name.to_string(), Proc::new(child));
        &mut self.procs.get_mut(name).unwrap().child
    }

    fn node(&mut self, name: &str, host: &str, kind: &str, extra: &[&str]) {
        let mut args = vec!["node".to_string(), kind.to_string()];
        args.extend(self.bus());
        args.extend(["--cell".into(), self.cell.clone()]);
        args.extend(extra.iter().map(|s| s.to_string()));
        self.spawn(name, host, &args, false);
    }

    /// SIGKILL: no goodbye to Zenoh.
    fn kill(&mut self, name: &str) {
        if let Some(mut p) = self.procs.remove(name) {
            p.child.kill().unwrap();
            let _ = p.child.wait();
            eprintln!("killed {name}");
        }
    }

    fn start_router(&mut self) {
        let args = vec![
            "node".into(),
            "router".into(),
            "--listen".into(),
            self.router_endpoint(),
        ];
        self.spawn("router", "router", &args, false);
    }

    fn start_consensus(&mut self) {
        self.node("consensus", "cons", "consensus", &["--requery-ms", "3000"]);
    }

    fn start_arm(&mut self, time_scale: &str) {
        let journal = self.journal.display().to_string();
        self.node(
            "arm-bridge",
            "arm",
            "arm-bridge",
            &["--journal", &journal, "--time-scale", time_scale],
        );
    }

    fn start_worker(&mut self, id: &str, host: &str) {
        let opts = worker_options(&model_options().unwrap(), id);
        let opts: Vec<&str> = opts.iter().map(String::as_str).collect();
        self.node(id, host, "inference-worker", &opts);
    }

    fn start_all(&mut self, arm_time_scale: &str) {
        self.start_router();
        self.start_consensus();
        self.start_arm(arm_time_scale);
        self.start_worker("worker-1", "w1");
        self.start_worker("worker-2", "w2");
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.logs.path().join(format!("{name}.log"))).unwrap_or_default()
    }

    fn logs_tail(&self) -> String {
        let mut out = String::new();
        for name in [
            "router",
            "consensus",
            "arm-bridge",
            "worker-1",
            "worker-2",
            "camera",
            "watch",
        ] {
            let text = self.log(name);
            let lines: Vec<&str> = text.lines().collect();
            let tail = lines[lines.len().saturating_sub(40)..].join("\n");
            out.push_str(&format!("--- {name}.log\n{tail}\n"));
        }
        out
    }
}

/// What the observer host saw of one session.
#[derive(Debug, Default)]
struct Seen {
    features: usize,
    decisions: Vec<BTreeMap<String, Value>>,
    done: BTreeMap<u64, usize>,
    completes: usize,
    errors: Vec<String>,
    camera: Option<Value>,
}

impl Seen {
    fn bins(&self) -> BTreeMap<String, Value> {
        self.decisions.first().cloned().unwrap_or_default()
    }
}

/// Runs one session: the observer (`urs watch`) on its host, camera-edge on its host; `during` is
/// called with each event the observer prints, and may disturb the cell.
fn session(
    c: &mut Cell,
    sid: &str,
    source: &Path,
    extra: &[&str],
    mut during: impl FnMut(&mut Cell, &Value),
) -> Seen {
    let mut watch = vec!["watch".to_string()];
    watch.extend(c.bus());
    watch.extend(
        [
            "--cell",
            &c.cell,
            "--session",
            sid,
            "--json",
            "--linger-ms",
            "1500",
            "--timeout-s",
            "300",
        ]
        .map(String::from),
    );
    let child = c.spawn("watch", "obs", &watch, true);
    let out = child.stdout.take().unwrap();
    let (tx, rx) = mpsc::channel::<Value>();
    let cam_tx = tx.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if let Ok(v) = serde_json::from_str::<Value>(&line) {
                if tx.send(v).is_err() {
                    return;
                }
            }
        }
    });
    let mut camera = vec!["node".to_string(), "camera-edge".to_string()];
    camera.extend(c.bus());
    camera.extend(
        [
            "--cell",
            &c.cell,
            "--session",
            sid,
            "--source",
            &source.display().to_string(),
            "--require",
            "consensus,arm-bridge,observer",
            "--worker-wait-ms",
            "120000",
        ]
        .map(String::from),
    );
    camera.extend(extra.iter().map(|s| s.to_string()));
    let cam = c.spawn("camera", "cam", &camera, true);
    let cam_out = cam.stdout.take().unwrap();
    // camera-edge prints its report when it is done; it tells the loop below when it exits.
    std::thread::spawn(move || {
        let mut text = String::new();
        for line in BufReader::new(cam_out).lines().map_while(Result::ok) {
            text = line;
        }
        let report = serde_json::from_str::<Value>(&text).unwrap_or(Value::Null);
        let _ = cam_tx.send(serde_json::json!({"event": "camera_exit", "report": report}));
    });

    let mut seen = Seen::default();
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(v) => {
                match v["event"].as_str() {
                    Some("features") => seen.features += 1,
                    Some("decision") => {
                        let bins = v["bin_of"].as_object().cloned().unwrap_or_default();
                        seen.decisions.push(bins.into_iter().collect());
                    }
                    Some("arm") => match v["state"].as_str() {
                        Some("done") => {
                            *seen.done.entry(v["object"].as_u64().unwrap()).or_default() += 1;
                        }
                        Some("sessioncomplete") => seen.completes += 1,
                        _ => {}
                    },
                    Some("error") => seen.errors.push(v.to_string()),
                    Some("camera_exit") => {
                        assert!(
                            v["report"].is_object(),
                            "session {sid}: camera-edge failed\n{}",
                            c.logs_tail()
                        );
                        seen.camera = Some(v["report"].clone());
                    }
                    _ => {}
                }
                during(c, &v);
            }
            // The observer exited (the session completed, then lingered) or time ran out.
            Err(_) => break,
        }
    }
    let status = c.procs.get_mut("watch").map(|p| p.child.wait().unwrap());
    if let Some(mut p) = c.procs.remove("camera") {
        let _ = p.child.wait();
    }
    c.procs.remove("watch");
    assert_eq!(
        status.and_then(|s| s.code()),
        Some(0),
        "session {sid}: the observer did not see it complete: {seen:?}\n{}",
        c.logs_tail()
    );
    seen
}

/// The checks every session must pass: every object placed exactly once, one decision.
fn check_complete(c: &Cell, sid: &str, seen: &Seen, objects: usize) {
    assert!(
        seen.errors.is_empty(),
        "{sid}: errors {:?}\n{}",
        seen.errors,
        c.logs_tail()
    );
    assert_eq!(
        seen.decisions.len(),
        1,
        "{sid}: decided once\n{}",
        c.logs_tail()
    );
    assert_eq!(
        seen.done.len(),
        objects,
        "{sid}: every object placed: {seen:?}"
    );
    assert!(
        seen.done.values().all(|&n| n == 1),
        "{sid}: no object placed twice: {:?}",
        seen.done
    );
    assert_eq!(
        seen.completes, 1,
        "{sid}: the arm completed the session once"
    );
}

#[test]
fn a_cell_across_hosts_survives_kills_link_cuts_and_restarts() {
    let Some(_serial) = serial_case() else { return };
    let mut c = Cell::new("f");
    c.start_all("0.02");
    let sample = sample_dir();

    // The reference: an undisturbed session.
    let calm = session(&mut c, "calm", &sample, &[], |_, _| {});
    check_complete(&c, "calm", &calm, 28);
    assert_eq!(calm.features, 112);
    let reference = calm.bins();

    // 1. A worker killed with SIGKILL in the middle of the session.
    let mut killed = false;
    let seen = session(&mut c, "kill", &sample, &[], |c, v| {
        if !killed && v["event"] == "features" && v["n"] == 30 {
            c.kill("worker-1");
            killed = true;
        }
    });
    assert!(killed);
    check_complete(&c, "kill", &seen, 28);
    assert_eq!(seen.bins(), reference, "kill: same decision as undisturbed");
    let redispatched = seen.camera.as_ref().map(|r| r["redispatched"].clone());
    eprintln!("kill: camera report {redispatched:?}");
    c.start_worker("worker-1", "w1");

    // 2. The camera's link cut for 5 s (longer than the 3 s lease) mid-session, then restored.
    let mut cut = false;
    let seen = session(&mut c, "cut", &sample, &[], |c, v| {
        if !cut && v["event"] == "features" && v["n"] == 30 {
            c.hosts.link_down("cam").unwrap();
            eprintln!("camera link down");
            std::thread::sleep(Duration::from_secs(5));
            c.hosts.link_up("cam").unwrap();
            eprintln!("camera link up");
            cut = true;
        }
    });
    assert!(cut);
    check_complete(&c, "cut", &seen, 28);
    assert_eq!(seen.bins(), reference, "cut: same decision as undisturbed");
    eprintln!("cut: camera report {:?}", seen.camera);

    // 3. Consensus killed mid-session and started again: it asks camera-edge for the session.
    let mut restarted = false;
    let seen = session(&mut c, "consensus", &sample, &[], |c, v| {
        if !restarted && v["event"] == "features" && v["n"] == 30 {
            c.kill("consensus");
            std::thread::sleep(Duration::from_millis(500));
            c.start_consensus();
            restarted = true;
        }
    });
    assert!(restarted);
    check_complete(&c, "consensus", &seen, 28);
    assert_eq!(seen.bins(), reference, "consensus restart: same decision");
    assert!(
        c.log("consensus").contains("session state recovered"),
        "the restarted consensus recovered the session from camera-edge\n{}",
        c.logs_tail()
    );

    // 4. The arm-bridge killed after 5 picks and started again on its journal.
    let mut arm_restarted = false;
    let seen = session(&mut c, "arm", &sample, &[], |c, v| {
        if !arm_restarted && v["event"] == "arm" && v["state"] == "done" && v["seq"] == 4 {
            c.kill("arm-bridge");
            std::thread::sleep(Duration::from_millis(300));
            c.start_arm("0.02");
            arm_restarted = true;
        }
    });
    assert!(arm_restarted);
    check_complete(&c, "arm", &seen, 28);
    assert_eq!(seen.bins(), reference, "arm restart: same decision");
    assert!(
        c.log("arm-bridge")
            .contains("resuming a session accepted before a restart"),
        "the restarted bridge resumed from its journal\n{}",
        c.logs_tail()
    );
}

/// Writes the sample's first views, upscaled to `w`x`h` JPEG (about 150 KB at 1024x768... 600 KB
/// at 2048x1536), as a one-view-per-object tool-layout folder.
fn large_frames(dir: &Path, w: u32, h: u32) -> u64 {
    let mut total = 0;
    for class in std::fs::read_dir(sample_dir()).unwrap() {
        let class = class.unwrap().path();
        if !class.is_dir() {
            continue;
        }
        let name = class.file_name().unwrap().to_owned();
        std::fs::create_dir_all(dir.join(&name)).unwrap();
        for f in std::fs::read_dir(&class).unwrap() {
            let f = f.unwrap().path();
            let stem = f.file_stem().unwrap().to_string_lossy().to_string();
            if !stem.ends_with('1') {
                continue;
            }
            let img =
                image::open(&f)
                    .unwrap()
                    .resize_exact(w, h, image::imageops::FilterType::Triangle);
            let out = dir.join(&name).join(format!("{stem}.jpg"));
            let mut file = std::fs::File::create(&out).unwrap();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut file, 95)
                .encode_image(&img)
                .unwrap();
            total += std::fs::metadata(&out).unwrap().len();
        }
    }
    total
}

#[test]
fn large_frames_cross_a_throttled_link_without_loss() {
    let Some(_serial) = serial_case() else { return };
    let dir = tempfile::tempdir().unwrap();
    let bytes = large_frames(dir.path(), 2048, 1536);
    let mut c = Cell::new("t");
    // 40 Mbit/s on the camera's link, a 100 ms queue: TCP sees drops and backs off, Zenoh must not.
    c.hosts.limit("cam", "40mbit", "100ms").unwrap();
    c.start_all("0");
    let started = Instant::now();
    let seen = session(
        &mut c,
        "throttled",
        dir.path(),
        &["--views", "1"],
        |_, _| {},
    );
    let secs = started.elapsed().as_secs_f64();
    check_complete(&c, "throttled", &seen, 28);
    assert_eq!(seen.features, 28, "every frame made it to a worker");
    let report = seen.camera.clone().unwrap_or_default();
    let drops = c.hosts.tc_drops("cam").unwrap();
    eprintln!(
        "throttled: {:.1} MB of frames in {secs:.1} s over 40 Mbit/s; packets the link dropped: {drops}; camera report {report}",
        bytes as f64 / 1e6
    );
    assert_eq!(report["frames"], 28);
    assert_eq!(report["decided"], true);
    let unique: BTreeSet<u64> = seen.done.keys().copied().collect();
    assert_eq!(unique.len(), 28);
}

#[test]
fn a_worker_that_joins_mid_session_takes_work_and_two_cameras_share_the_workers() {
    let Some(_serial) = serial_case() else { return };
    let mut c = Cell::new("j");
    c.start_router();
    c.start_consensus();
    c.start_arm("0");
    c.start_worker("worker-1", "w1");
    let sample = sample_dir();
    let mut joined = false;
    let seen = session(&mut c, "a", &sample, &[], |c, v| {
        if !joined && v["event"] == "features" && v["n"] == 20 {
            // A second worker joins, and a second camera (on the observer's host) starts a session
            // of its own on the same workers.
            c.start_worker("worker-2", "w2");
            let mut camera = vec!["node".to_string(), "camera-edge".to_string()];
            camera.extend(c.bus());
            camera.extend(
                [
                    "--cell",
                    &c.cell,
                    "--session",
                    "b",
                    "--source",
                    &sample_dir().display().to_string(),
                    "--worker-wait-ms",
                    "120000",
                ]
                .map(String::from),
            );
            c.spawn("camera-b", "obs", &camera, true);
            joined = true;
        }
    });
    assert!(joined);
    check_complete(&c, "a", &seen, 28);
    let report = seen.camera.clone().unwrap_or_default();
    let late = report["per_worker"]["worker-2"].as_u64().unwrap_or(0);
    eprintln!("camera a: {report}");
    assert!(
        late > 0,
        "the worker that joined took frames of the running session: {report}"
    );
    // The second camera's session completes on the same workers.
    let mut b = c.procs.remove("camera-b").unwrap();
    let mut out = String::new();
    std::io::Read::read_to_string(&mut b.child.stdout.take().unwrap(), &mut out).unwrap();
    assert!(
        b.child.wait().unwrap().success(),
        "camera b failed\n{}",
        c.logs_tail()
    );
    let report: Value = serde_json::from_str(out.lines().last().unwrap_or("")).unwrap();
    eprintln!("camera b: {report}");
    assert_eq!(report["frames"], 112);
    assert_eq!(report["decided"], true);
    let used: u64 = report["per_worker"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(used, 112, "every frame of camera b answered once");
}
