//! The recorder as a service runs it (real `urs record` processes): killed with -9 under a
//! restart loop it truncates nothing and numbers on, the torn file recovers with everything up to
//! its last flush; thousands of sessions stay on a handful of channels; what it drops is in the
//! file and in `urs info`; `urs info` and `urs verify` read a large shift in bounded memory.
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
        worker: Some("w".into()),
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

/// Pads a JPEG to at least `size` bytes with comment segments (`FF FE`) right after its start
/// marker: every decoder skips them, so the pixels, the features and the decision stay those of
/// the original. A camera with a 12-megapixel sensor sends frames of this size.
fn padded_jpeg(jpeg: &[u8], size: usize) -> Vec<u8> {
    assert_eq!(&jpeg[..2], &[0xFF, 0xD8], "a JPEG");
    let mut out = Vec::with_capacity(size + 65_536);
    out.extend_from_slice(&jpeg[..2]);
    while out.len() + jpeg.len() < size {
        let n = (size - out.len() - jpeg.len()).clamp(1, 65_533);
        out.extend_from_slice(&[0xFF, 0xFE]);
        out.extend_from_slice(&u16::try_from(n + 2).unwrap().to_be_bytes());
        out.extend(std::iter::repeat_n(0x5Au8, n));
    }
    out.extend_from_slice(&jpeg[2..]);
    out
}

/// A shift's recording, written by the recorder's sink (viewable copies on): `copies` back-to-back
/// copies of the committed single-view session (28 objects, its decision and 28 arm commands),
/// each under its own session id, with every frame padded to `frame_bytes` (see [`padded_jpeg`]).
/// Every copy verifies identical. Returns the file's size.
fn shift_recording(path: &Path, copies: u32, frame_bytes: usize) -> u64 {
    use urs_protocol::{encode, Inbound};
    let src = urs_tests::workspace_root().join("recordings/single-view.mcap");
    let rec = Recording::open(&src).unwrap();
    let original = "single-view";
    let (t0, t1) = (
        rec.messages.iter().map(|m| m.log_time_ns).min().unwrap(),
        rec.messages.iter().map(|m| m.log_time_ns).max().unwrap(),
    );
    let span = t1 - t0 + 1_000_000_000;
    let mut sink = urs_recording::McapSink::create(path, Default::default()).unwrap();
    for k in 0..u64::from(copies) {
        let sid = format!("{original}-{k:04}");
        let rename = |s: &mut String| {
            if s == original {
                s.clone_from(&sid);
            }
        };
        for m in rec.urs_messages() {
            let (_, message) = m.decode().unwrap();
            let bytes = match message {
                Inbound::Manifest(mut x) => {
                    rename(&mut x.session);
                    encode(&x)
                }
                Inbound::Frame(mut x) => {
                    rename(&mut x.session);
                    x.data = padded_jpeg(&x.data, frame_bytes);
                    encode(&x)
                }
                Inbound::Features(mut x) => {
                    rename(&mut x.session);
                    encode(&x)
                }
                Inbound::Decision(mut x) => {
                    rename(&mut x.session);
                    encode(&x)
                }
                Inbound::ArmCommand(mut x) => {
                    rename(&mut x.session);
                    encode(&x)
                }
                Inbound::ArmStatus(mut x) => {
                    rename(&mut x.session);
                    encode(&x)
                }
                other => panic!("the sample session holds no {:?}", other.kind()),
            }
            .unwrap();
            let key = m.topic.replace(
                &format!("/session/{original}/"),
                &format!("/session/{sid}/"),
            );
            let t = m.log_time_ns + k * span;
            sink.write(&key, &bytes, t, t).unwrap();
        }
    }
    sink.finish().unwrap();
    std::fs::metadata(path).unwrap().len()
}

/// Runs `urs` to its end and returns its exit status, stdout and peak resident memory
/// (`VmHWM` of /proc/<pid>/status, read every 10 ms while it runs: the peak only grows, so the
/// last reading misses at most the last 10 ms).
fn peak_rss(args: &[std::ffi::OsString]) -> (std::process::ExitStatus, String, u64) {
    let mut child = Command::new(urs_bin())
        .args(args)
        .current_dir(urs_tests::workspace_root())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || std::io::read_to_string(stdout).unwrap());
    let status_file = format!("/proc/{}/status", child.id());
    let mut peak_kb = 0u64;
    let status = loop {
        if let Ok(s) = std::fs::read_to_string(&status_file) {
            if let Some(kb) = s
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            {
                peak_kb = peak_kb.max(kb);
            }
        }
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    (status, reader.join().unwrap(), peak_kb * 1024)
}

/// `urs info` and `urs verify` on a shift of `copies` sessions with frames of `frame_bytes`:
/// identical, and in memory bounded by a session, not by the file. Returns (file MB, info peak
/// MB, verify peak MB, verify peak on the committed single session MB).
fn large_recording_in_bounded_memory(copies: u32, frame_bytes: usize) -> Option<[f64; 4]> {
    let model = urs_tests::model_options()?;
    let ort = model.ort_lib.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("shift.mcap");
    let began = Instant::now();
    let size = shift_recording(&path, copies, frame_bytes);
    let written_s = began.elapsed().as_secs_f64();
    let mb = |b: u64| b as f64 / 1e6;
    let verify_args = |file: &Path| -> Vec<std::ffi::OsString> {
        vec![
            "verify".into(),
            "--json".into(),
            "--model-dir".into(),
            "models".into(),
            "--ort-lib".into(),
            ort.clone().into_os_string(),
            file.as_os_str().to_owned(),
        ]
    };

    let began = Instant::now();
    let (status, out, info_peak) = peak_rss(&["info".into(), "--json".into(), path.clone().into()]);
    let info_s = began.elapsed().as_secs_f64();
    assert!(status.success(), "urs info: {status}");
    let info: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(info["sessions"].as_array().unwrap().len(), copies as usize);

    let single = urs_tests::workspace_root().join("recordings/single-view.mcap");
    let (status, _, base_peak) = peak_rss(&verify_args(&single));
    assert!(
        status.success(),
        "urs verify on the single session: {status}"
    );
    let began = Instant::now();
    let (status, out, verify_peak) = peak_rss(&verify_args(&path));
    let verify_s = began.elapsed().as_secs_f64();
    assert!(status.success(), "urs verify on the shift: {status}\n{out}");
    let verdict: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let sessions = verdict["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), copies as usize, "{verdict}");

    let figures = [mb(size), mb(info_peak), mb(verify_peak), mb(base_peak)];
    eprintln!(
        "shift of {copies} sessions, frames of {:.1} MB: {:.0} MB written in {written_s:.1} s; \
         urs info peak {:.0} MB ({info_s:.1} s); urs verify peak {:.0} MB ({verify_s:.1} s), \
         {:.0} MB on the single session",
        mb(frame_bytes as u64),
        figures[0],
        figures[1],
        figures[2],
        figures[3]
    );
    // The file would not fit under either bound: reading it whole fails.
    assert!(size > 250_000_000, "the shift is {size} bytes");
    assert!(
        info_peak < 150_000_000,
        "urs info peaked at {:.0} MB",
        mb(info_peak)
    );
    // verify holds the model (the same for any file) and one session's frames (28 of them).
    let session_frames = 28 * frame_bytes as u64;
    assert!(
        verify_peak < base_peak + session_frames + 80_000_000,
        "urs verify peaked at {:.0} MB, {:.0} MB on the single session",
        mb(verify_peak),
        mb(base_peak)
    );
    // What the whole-file read (`Recording::open`, what verify did before it streamed) holds:
    // every message, more than either bound allows.
    let held: u64 = Recording::open(&path)
        .unwrap()
        .messages
        .iter()
        .map(|m| m.data.len() as u64)
        .sum();
    assert!(
        held > 150_000_000 && held > session_frames + 80_000_000,
        "{held}"
    );
    Some(figures)
}

/// `urs info` and `urs verify` stream a recording: on a 295 MB shift of three sessions (frames of
/// 3.5 MB) info stays under 150 MB and verify under its single-session peak (the model) plus one
/// session's frames (98 MB) and 80 MB; a whole-file read holds more than either (checked).
/// Measured 2026-12-16 (debug build, 2 cores): 296 MB written in 0.5 s; info peak 23 MB (0.4 s),
/// verify 553 MB (5.0 s) against 449 MB on the single session (the bound: 627 MB; a whole-file
/// read would be past 745 MB). With 5 sessions of 2.5 MB frames, 353 MB: info 20 MB, verify
/// 521 MB against 458 MB.
#[test]
fn a_large_recording_is_read_in_bounded_memory() {
    large_recording_in_bounded_memory(3, 3_500_000);
}

/// The same on a 4 GB shift (the figure), by hand:
/// `URS_REQUIRE_MODEL=1 cargo test -p urs-tests --test recorder -- --ignored four_gigabytes --nocapture`.
/// Measured 2026-12-16 (debug build, 2 loaded cores): 50 sessions of 2.9 MB frames, 4 090 MB
/// written in 33.9 s; `urs info` peak 21 MB resident (5.2 s); `urs verify` (1 400 frames
/// re-embedded, every session identical) peak 533 MB (112.4 s) against 441 MB on the committed
/// single session; 159 s in all.
#[test]
#[ignore = "writes 4 GB and verifies 1 400 frames: minutes"]
fn a_four_gigabytes_recording_is_read_in_bounded_memory_by_hand() {
    large_recording_in_bounded_memory(50, 2_900_000);
}
