//! The recorder as a service runs it (real `urs record` processes): killed with -9 under a
//! restart loop it truncates nothing and numbers on, the torn file recovers with everything up to
//! its last flush; thousands of sessions stay on a handful of channels; what it drops is in the
//! file and in `urs info`.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use urs_protocol::{Features, Key};
use urs_recording::Recording;
use urs_tests::urs_bin;

fn recorder(port: u16, cell: &str, dir: &Path, extra: &[&str]) -> Child {
    Command::new(urs_bin())
        .args(["record", "--cell", cell, "--keys"])
        .arg(format!("urs/{cell}/**"))
        .arg("--connect")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .arg("--output-dir")
        .arg(dir)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn features(cell: &str, session: &str, object: u32) -> (Key, Features) {
    let key = Key::Features {
        cell: cell.into(),
        session: session.into(),
        object,
        view: 0,
    };
    let f = Features {
        session: session.into(),
        object,
        view: 0,
        model_id: "m".into(),
        model_sha256: "00".into(),
        dim: 4,
        values: vec![0.25; 4],
        worker: "w".into(),
        capture_ns: 0,
        compute_us: 0,
    };
    (key, f)
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    out.sort();
    out
}

async fn wait_recorders(hub: &urs_bus::zenoh::Session, cell: &str, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let replies = hub
            .liveliness()
            .get(format!("urs/{cell}/node/recorder/*"))
            .await
            .unwrap();
        let mut count = 0;
        while let Ok(r) = replies.recv_async().await {
            if r.result().is_ok() {
                count += 1;
            }
        }
        if count == n {
            return;
        }
        assert!(Instant::now() < deadline, "{count} recorders up, want {n}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Three recorder runs in one folder, each killed with -9 after its messages were flushed (the
/// restart loop of `Restart=always`): three files numbered 1, 2, 3, none truncated by a
/// restart, each recovering every message published before its last flush.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_killed_under_a_restart_loop_loses_nothing_flushed_and_numbers_on() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec");
    let (port, hub) = urs_tests::router_hub().await;
    let mut sizes: Vec<u64> = Vec::new();
    for run in 0..3u32 {
        let mut child = recorder(port, "kr", &out, &[]);
        wait_recorders(&hub, "kr", 1).await;
        let session = format!("s{run}");
        for o in 0..40 {
            let (k, f) = features("kr", &session, o);
            urs_bus::publish(&hub, &k, &f).await.unwrap();
        }
        // More than a flush interval (200 ms): every message is in a closed chunk on disk.
        tokio::time::sleep(Duration::from_millis(1200)).await;
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        // Its presence gone (the router saw the link drop), so the next one is the restarted.
        wait_recorders(&hub, "kr", 0).await;
        // The earlier files are as their recorder left them.
        let now = files(&out);
        assert_eq!(now.len(), run as usize + 1, "{now:?}");
        for (f, size) in now.iter().zip(&sizes) {
            assert_eq!(std::fs::metadata(f).unwrap().len(), *size, "{f:?} changed");
        }
        sizes.push(std::fs::metadata(now.last().unwrap()).unwrap().len());
    }
    let names: Vec<String> = files(&out)
        .iter()
        .map(|f| f.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for (i, n) in names.iter().enumerate() {
        assert!(n.starts_with(&format!("kr-{:06}-", i + 1)), "{names:?}");
    }
    for (run, f) in files(&out).iter().enumerate() {
        assert!(
            Recording::open(f).is_err(),
            "a killed recorder leaves no summary"
        );
        let fixed = dir.path().join(format!("fixed-{run}.mcap"));
        let status = Command::new(urs_bin())
            .arg("record")
            .arg("--recover")
            .arg(f)
            .arg("-o")
            .arg(&fixed)
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(status.success());
        let rec = Recording::open(&fixed).unwrap();
        let got = rec
            .urs_messages()
            .filter(|m| m.topic.contains(&format!("/session/s{run}/features/")))
            .count();
        assert_eq!(got, 40, "{f:?}: every flushed message recovered");
    }
}

/// 2000 sessions through one recorder (a test client publishing small synthetic sessions):
/// a handful of channels, nothing dropped, every message back with its key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_thousand_sessions_stay_on_a_handful_of_channels() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec");
    let (port, hub) = urs_tests::router_hub().await;
    let mut child = recorder(port, "many", &out, &[]);
    wait_recorders(&hub, "many", 1).await;
    let sessions = 2000u32;
    let per = 3u32;
    for s in 0..sessions {
        for o in 0..per {
            let (k, f) = features("many", &format!("s{s}"), o);
            urs_bus::publish(&hub, &k, &f).await.unwrap();
        }
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // SIGTERM: the recorder finishes its file.
    let _ = Command::new("kill")
        .arg(child.id().to_string())
        .status()
        .unwrap();
    assert!(child.wait().unwrap().success());
    let f = files(&out);
    assert_eq!(f.len(), 1);
    let info = Command::new(urs_bin())
        .args(["info", "--json"])
        .arg(&f[0])
        .output()
        .unwrap();
    assert!(info.status.success());
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    let channels = info["channels"].as_u64().unwrap();
    assert!(channels <= 8, "{channels} channels");
    assert_eq!(info["dropped"]["queue_full"], 0);
    let rec = Recording::open(&f[0]).unwrap();
    let keys: std::collections::BTreeSet<&str> = rec
        .urs_messages()
        .filter(|m| m.topic.contains("/features/"))
        .map(|m| m.topic.as_str())
        .collect();
    assert_eq!(keys.len(), (sessions * per) as usize);
}

/// An oversized message is dropped, counted in the file and shown by `urs info`; a folder past
/// `--max-total-bytes` stops the recorder with a non-zero exit and a log line saying why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drops_are_in_the_file_and_a_full_folder_stops_the_recorder_loudly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec");
    let (port, hub) = urs_tests::router_hub().await;
    let mut child = recorder(port, "dr", &out, &["--max-message-bytes", "1500"]);
    wait_recorders(&hub, "dr", 1).await;
    let (k, mut f) = features("dr", "s", 0);
    urs_bus::publish(&hub, &k, &f).await.unwrap();
    f.values = vec![0.5; 400];
    f.dim = 400;
    urs_bus::publish(&hub, &k, &f).await.unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    let _ = Command::new("kill")
        .arg(child.id().to_string())
        .status()
        .unwrap();
    assert!(child.wait().unwrap().success());
    let file = files(&out).pop().unwrap();
    let info = Command::new(urs_bin())
        .arg("info")
        .arg(&file)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(
        text.contains("dropped:  1 messages (queue full 0, oversized 1, write error 0)"),
        "{text}"
    );

    // The folder now holds more than 100 bytes: a recorder with that quota stops at its first
    // message, exits non-zero, and says so.
    // (Its own configuration, recorded first, is already past the quota.)
    let mut child = recorder(port, "dr", &out, &["--max-total-bytes", "100"]);
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "the recorder did not stop");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(!status.success());
    let mut log = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut log).unwrap();
    assert!(
        log.contains("recording stopped") && log.contains("--max-total-bytes 100 reached"),
        "{log}"
    );
    // Its file is closed and complete (what it wrote before stopping reads back).
    let last = files(&out).pop().unwrap();
    assert_ne!(last, file);
    Recording::open(&last).unwrap();
}
