//! Soak: many sessions back to back through the multi-process pipeline (a router, consensus, the
//! arm-bridge and two real inference workers as long-running OS processes, one camera-edge process
//! per session), checking that nothing is lost and that the long-running processes' memory stays
//! flat. Consensus runs with the bin memory on (the default) and saved (`--state-dir`): every
//! session is the sample's 28 objects into the same 7 bins, so the bins' counts grow with the
//! shift while what the memory keeps (at most 64 items per bin), its file and consensus's
//! resident memory stay bounded; its version counts every session once. A recorder (`urs record`,
//! one file, no split) records the whole shift beside them: its channels stay a handful (one per
//! message kind, not per key), it drops nothing, and `urs verify` on the file finds every session
//! identical and every memory version re-computed the same. `URS_SOAK_SESSIONS` sets the number
//! of sessions (CI's short form: 40; the figures in `docs/figures.md` come from a longer run).
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use urs::cell::Observer;
use urs_bus::BusConfig;
use urs_tests::{model_options, sample_dir, spawn_logged, urs_bin, worker_options, Proc};

fn spawn(args: &[String], log: &Path) -> Proc {
    spawn_logged(&urs_bin(), args, log, "warn")
}

/// Resident memory of a process, kB (VmRSS).
fn rss_kb(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_back_to_back_lose_nothing_and_keep_memory_flat() {
    let Some(model) = model_options() else { return };
    let sessions: usize = std::env::var("URS_SOAK_SESSIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(40)
        .max(3);
    let logs = tempfile::tempdir().unwrap();
    let port = urs_bus::free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let cell = "soak";
    let node = |kind: &str, extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = ["node", kind, "--mode", "client", "--connect", &endpoint]
            .map(String::from)
            .to_vec();
        if kind != "router" {
            v.extend(["--cell".to_string(), cell.to_string()]);
        }
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let _router = spawn(
        &[
            "node".into(),
            "router".into(),
            "--listen".into(),
            endpoint.clone(),
        ],
        &logs.path().join("router.log"),
    );
    let journal = logs.path().join("arm.journal").display().to_string();
    let state = logs.path().join("consensus-state");
    let state_arg = state.display().to_string();
    let mut long_running: BTreeMap<&str, Proc> = BTreeMap::new();
    long_running.insert(
        "consensus",
        spawn(
            &node("consensus", &["--state-dir", &state_arg]),
            &logs.path().join("consensus.log"),
        ),
    );
    long_running.insert(
        "arm-bridge",
        spawn(
            &node("arm-bridge", &["--journal", &journal]),
            &logs.path().join("arm.log"),
        ),
    );
    let recording = logs.path().join("soak.mcap");
    let mut record: Vec<String> = ["record", "--cell", cell, "--keys", "urs/soak/**", "--mode"]
        .map(String::from)
        .to_vec();
    record.extend(["client".into(), "--connect".into(), endpoint.clone()]);
    record.extend(["--output".into(), recording.display().to_string()]);
    long_running.insert(
        "recorder",
        spawn(&record, &logs.path().join("recorder.log")),
    );
    for id in ["worker-1", "worker-2"] {
        let opts = worker_options(&model, id);
        let opts: Vec<&str> = opts.iter().map(String::as_str).collect();
        let args = node("inference-worker", &opts);
        long_running.insert(id, spawn(&args, &logs.path().join(format!("{id}.log"))));
    }
    let peer = BusConfig {
        mode: Some(urs_bus::Mode::Client),
        ..BusConfig::loopback_peer(port)
    };
    let mut rss: Vec<BTreeMap<&str, u64>> = Vec::new();
    let mut memory_file: Vec<u64> = Vec::new();
    let started = Instant::now();
    let mut redispatched = 0u64;
    for i in 0..sessions {
        let sid = format!("soak-{i}");
        let observer = Observer::start(urs_bus::open(&peer).await.unwrap(), cell, &sid, false, 0)
            .await
            .unwrap();
        let camera = spawn(
            &node(
                "camera-edge",
                &[
                    "--session",
                    &sid,
                    "--source",
                    &sample_dir().display().to_string(),
                    "--views",
                    "1",
                    "--require",
                    "consensus,arm-bridge,observer,recorder",
                    "--worker-wait-ms",
                    "60000",
                ],
            ),
            &logs.path().join("camera.log"),
        );
        let seen = tokio::time::timeout(Duration::from_secs(120), observer.finish())
            .await
            .unwrap_or_else(|_| panic!("session {sid} did not complete"))
            .unwrap();
        let out = tokio::task::spawn_blocking(move || {
            let mut camera = camera;
            let out = camera.child.stdout.take().map(|mut s| {
                let mut text = String::new();
                std::io::Read::read_to_string(&mut s, &mut text).unwrap();
                text
            });
            let status = camera.child.wait().unwrap();
            (status, out.unwrap_or_default())
        })
        .await
        .unwrap();
        assert!(out.0.success(), "camera-edge of {sid} failed");
        let report: serde_json::Value = serde_json::from_str(out.1.trim()).unwrap();
        redispatched += report["redispatched"].as_u64().unwrap_or(0);
        assert!(seen.error.is_none(), "{sid}: {:?}", seen.error);
        assert_eq!(seen.done.len(), 28, "{sid}: every object placed");
        assert_eq!(seen.commands.len(), 28, "{sid}: one command per object");
        let decision = seen.decision.unwrap().1;
        assert_eq!(decision.assignments.len(), 28);
        assert_eq!(decision.features_used, 28, "{sid}: no frame lost");
        let used = decision.memory.as_ref().map(|m| m.version);
        assert_eq!(
            used,
            Some(i as u64),
            "{sid}: decided with the memory every session before it made"
        );
        memory_file.push(
            std::fs::metadata(state.join("bin-memory.bin"))
                .map(|m| m.len())
                .unwrap_or(0),
        );
        rss.push(
            long_running
                .iter()
                .map(|(name, p)| (*name, rss_kb(p.child.id())))
                .collect(),
        );
    }
    let secs = started.elapsed().as_secs_f64();
    // The memory after the shift: every session once, every object counted, what it keeps bounded.
    let out = std::process::Command::new(urs_bin())
        .args([
            "bins",
            "--cell",
            cell,
            "--json",
            "--mode",
            "client",
            "--connect",
        ])
        .arg(&endpoint)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "urs bins: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bins: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(bins["version"].as_u64(), Some(sessions as u64), "{bins}");
    let capacity = bins["capacity"].as_u64().unwrap();
    let per_bin = bins["bins"].as_array().unwrap();
    let placed: u64 = per_bin.iter().map(|b| b["placed"].as_u64().unwrap()).sum();
    let items: u64 = per_bin.iter().map(|b| b["items"].as_u64().unwrap()).sum();
    assert_eq!(
        placed,
        28 * sessions as u64,
        "every object counted once: {bins}"
    );
    assert!(
        per_bin
            .iter()
            .all(|b| b["items"].as_u64().unwrap() <= capacity),
        "{bins}"
    );
    let (file_first, file_last) = (memory_file[0], memory_file[memory_file.len() - 1]);
    let file_max = memory_file.iter().copied().max().unwrap_or(0);
    eprintln!(
        "soak: bin memory version {sessions}, {placed} objects placed, {items} items kept ({capacity} per bin at most); its file {file_first} B after session 1, {file_max} B at most, {file_last} B at the end"
    );
    // Full reservoirs: the file stops growing once every bin holds `capacity` items.
    let full = (capacity * per_bin.len() as u64 * 1280 * 4 * 2).max(1 << 20);
    assert!(file_max <= full, "the memory file grew to {file_max} B");
    // Warm-up (allocator pools, ONNX Runtime arenas) is over after the first sessions.
    let warm = &rss[1];
    let last = &rss[rss.len() - 1];
    eprintln!(
        "soak: {sessions} sessions of 28 frames in {secs:.1} s ({:.1} sessions/min), {redispatched} re-dispatched",
        sessions as f64 * 60.0 / secs
    );
    for (name, kb) in last {
        let w = warm[name];
        let peak = rss.iter().map(|r| r[name]).max().unwrap_or(0);
        eprintln!(
            "soak: {name:<10} RSS after session 2 {:>7.1} MB, peak {:>7.1} MB, after session {sessions} {:>7.1} MB",
            w as f64 / 1024.0,
            peak as f64 / 1024.0,
            *kb as f64 / 1024.0
        );
        assert!(*kb > 0, "{name} is alive");
        assert!(
            *kb <= w + w / 4 + 16 * 1024,
            "{name}: resident memory grew from {w} kB to {kb} kB over {sessions} sessions"
        );
    }
    check_recording(
        long_running.remove("recorder").unwrap(),
        &recording,
        sessions,
        &model,
    );
}

/// The recorder of the whole shift: stopped (SIGINT) and its file read back with `urs info` (a
/// handful of channels, nothing dropped, every session there and executed), then `urs verify`
/// (every session and every memory version identical).
fn check_recording(
    mut recorder: Proc,
    recording: &Path,
    sessions: usize,
    model: &urs::cell::ModelOptions,
) {
    let status = recorder.interrupt(Duration::from_secs(30));
    assert!(
        status.is_some_and(|s| s.success()),
        "the recorder did not stop cleanly: {status:?}"
    );
    let bytes = std::fs::metadata(recording).map(|m| m.len()).unwrap_or(0);
    let out = std::process::Command::new(urs_bin())
        .args(["info", "--json"])
        .arg(recording)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "urs info: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let channels = info["channels"].as_u64().unwrap();
    assert!(
        channels <= 32,
        "{channels} channels: one per message kind, not per key"
    );
    for (why, n) in info["dropped"].as_object().unwrap() {
        assert_eq!(n.as_u64(), Some(0), "the recorder dropped messages ({why})");
    }
    let recorded = info["sessions"].as_array().unwrap();
    assert_eq!(recorded.len(), sessions, "every session recorded");
    assert!(
        recorded.iter().all(|s| s["end"] == "executed"),
        "every recorded session executed"
    );
    let began = Instant::now();
    let mut verify = std::process::Command::new(urs_bin());
    verify.args(["verify", "--json"]).arg(recording);
    if let Some(dir) = &model.model_dir {
        verify.arg("--model-dir").arg(dir);
    }
    if let Some(lib) = &model.ort_lib {
        verify.arg("--ort-lib").arg(lib);
    }
    let out = verify.output().unwrap();
    let verdict: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
    assert!(
        out.status.success() && verdict["outcome"] == "identical",
        "urs verify: {}\n{}",
        verdict["outcome"],
        String::from_utf8_lossy(&out.stderr)
    );
    let identical = verdict["sessions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["outcome"] == "identical")
        .count();
    assert_eq!(identical, sessions, "every session re-decided the same");
    assert_eq!(
        verdict["memory"]["versions"].as_u64(),
        Some(sessions as u64)
    );
    assert_eq!(
        verdict["memory"]["chain_checked"].as_u64(),
        Some(sessions as u64)
    );
    eprintln!(
        "soak: recording {:.1} MB, {channels} channels, {} messages, 0 dropped; urs verify: {identical} of {sessions} sessions identical, {sessions} memory versions re-computed, {:.1} s",
        bytes as f64 / 1e6,
        info["messages"],
        began.elapsed().as_secs_f64()
    );
}
