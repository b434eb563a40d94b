//! urs data in the robotics ecosystem's tools: the live view (`urs view`, Foxglove's WebSocket
//! protocol, spoken here by a real WebSocket client) and recordings whose every channel Python
//! decodes from its schema alone (`tools/check_recording.py`: `mcap`, mcap-protobuf-support,
//! jsonschema).

#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message as Ws;
use urs_bus::zenoh::Session;
use urs_protocol::{
    ArmCommand, ArmState, ArmStatus, Assignment, ClusteringSpec, Decision, ErrorCode, Features,
    Frame, ImageEncoding, Key, Method, ObjectSpec, Pose, SessionError, SessionManifest,
};
use urs_recording::viewable::Viewables;
use urs_tests::{router_hub, sample_dir, skip_unless_required, urs_bin, workspace_root, Proc};

const OBJECTS: u32 = 3;

fn jpeg() -> Vec<u8> {
    std::fs::read(sample_dir().join("usb/11.jpg")).unwrap()
}

fn manifest(cell: &str, sid: &str) -> SessionManifest {
    SessionManifest {
        session: sid.into(),
        cell: cell.into(),
        created_ns: 1,
        source: "viewers test".into(),
        bins: 2,
        seed: 1,
        clustering: ClusteringSpec::default(),
        objects: (0..OBJECTS)
            .map(|id| ObjectSpec {
                id,
                views: 1,
                pose: Pose {
                    x_m: 0.3 + 0.05 * f64::from(id),
                    y_m: -0.25,
                    z_m: 0.02,
                    yaw_rad: 0.0,
                },
                label: None,
            })
            .collect(),
        feature_space: None,
    }
}

fn frame(sid: &str, object: u32) -> Frame {
    Frame {
        session: sid.into(),
        object,
        view: 0,
        capture_ns: 1_000 + u64::from(object),
        encoding: ImageEncoding::Jpeg,
        width: 320,
        height: 240,
        data: jpeg(),
        roi: None,
    }
}

fn frame_key(cell: &str, sid: &str, object: u32) -> Key {
    Key::Frame {
        cell: cell.into(),
        session: sid.into(),
        worker: "w1".into(),
        object,
        view: 0,
    }
}

/// A whole session as the cell's nodes would publish it: manifest, frames, features, decision,
/// arm commands and states; and a failed one (a session error).
async fn publish_session(s: &Session, cell: &str, sid: &str) {
    let m = manifest(cell, sid);
    let key = Key::Manifest {
        cell: cell.into(),
        session: sid.into(),
    };
    urs_bus::publish(s, &key, &m).await.unwrap();
    for o in 0..OBJECTS {
        urs_bus::publish(s, &frame_key(cell, sid, o), &frame(sid, o))
            .await
            .unwrap();
        let f = Features {
            session: sid.into(),
            object: o,
            view: 0,
            model_id: "test".into(),
            model_sha256: "00".into(),
            dim: 4,
            values: vec![o as f32, 0.5, -0.25, 1.0],
            worker: "w1".into(),
            capture_ns: 1_000,
            compute_us: 7,
        };
        let key = Key::Features {
            cell: cell.into(),
            session: sid.into(),
            worker: Some("w1".into()),
            object: o,
            view: 0,
        };
        urs_bus::publish(s, &key, &f).await.unwrap();
    }
    let d = Decision {
        memory: None,
        session: sid.into(),
        cell: cell.into(),
        method: Method::SingleView,
        clustering: ClusteringSpec::default(),
        bins: 2,
        seed: 1,
        model_sha256: "00".into(),
        features_used: OBJECTS,
        assignments: (0..OBJECTS)
            .map(|object| Assignment {
                object,
                bin: object % 2,
                confidence: 1.0,
            })
            .collect(),
    };
    let key = Key::Decision {
        cell: cell.into(),
        session: sid.into(),
    };
    urs_bus::publish(s, &key, &d).await.unwrap();
    for (seq, o) in m.objects.iter().enumerate() {
        let c = ArmCommand {
            session: sid.into(),
            arm: "arm0".into(),
            seq: seq as u32,
            object: o.id,
            bin: o.id % 2,
            pick: o.pose,
            place: Pose {
                x_m: 0.2,
                y_m: 0.45,
                z_m: 0.1,
                yaw_rad: 0.0,
            },
            joints: vec![[0.1, -1.2, 1.3, -1.6, -1.57, 0.0]],
            motion_ms: 900,
        };
        let key = Key::ArmCommand {
            cell: cell.into(),
            arm: "arm0".into(),
        };
        urs_bus::publish(s, &key, &c).await.unwrap();
        let st = ArmStatus {
            session: sid.into(),
            arm: "arm0".into(),
            seq: seq as u32,
            object: o.id,
            state: ArmState::Done,
            sim_time_ms: 900 * (seq as u64 + 1),
            detail: String::new(),
            joints: [0.1 * seq as f64, -1.2, 1.3, -1.6, -1.57, 0.0],
        };
        let key = Key::ArmStatus {
            cell: cell.into(),
            arm: "arm0".into(),
        };
        urs_bus::publish(s, &key, &st).await.unwrap();
    }
    let e = SessionError {
        session: format!("{sid}-failed"),
        cell: cell.into(),
        stage: "consensus".into(),
        code: ErrorCode::Timeout,
        reason: "features of 1 view never arrived".into(),
        missing: vec![urs_protocol::ViewRef { object: 0, view: 0 }],
    };
    let key = Key::SessionError {
        cell: cell.into(),
        session: format!("{sid}-failed"),
    };
    urs_bus::publish(s, &key, &e).await.unwrap();
}

/// `urs view` started on the hub at `port`, and the WebSocket port it printed.
fn start_view(port: u16, cell: &str, log: &Path) -> (Proc, u16) {
    let file = std::fs::File::create(log).unwrap();
    let mut p = Proc::new(
        Command::new(urs_bin())
            .args(["view", "--cell", cell, "--host", "127.0.0.1", "--port", "0"])
            .arg("--connect")
            .arg(format!("tcp/127.0.0.1:{port}"))
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(file)
            .spawn()
            .unwrap(),
    );
    let stdout = p.child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    let line = rx
        .recv_timeout(Duration::from_secs(30))
        .unwrap_or_else(|_| panic!("urs view printed no address: {}", log_text(log)));
    let ws_port = line
        .split("ws://127.0.0.1:")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no port in {line:?}"));
    (p, ws_port)
}

fn log_text(log: &Path) -> String {
    std::fs::read_to_string(log).unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn urs_view_serves_the_cells_frames_to_a_foxglove_websocket_client() {
    let cell = "view";
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("view.log");
    let (port, hub) = router_hub().await;
    let (_view, ws_port) = start_view(port, cell, &log);

    let mut request = format!("ws://127.0.0.1:{ws_port}")
        .into_client_request()
        .unwrap();
    request
        .headers_mut()
        .insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
    let (mut ws, response) = tokio_tungstenite::connect_async(request).await.unwrap();
    assert_eq!(
        response
            .headers()
            .get("sec-websocket-protocol")
            .and_then(|v| v.to_str().ok()),
        Some("foxglove.sdk.v1")
    );

    // serverInfo, then the advertisement of the cell's topics (there from the start).
    let mut topics = std::collections::BTreeMap::new();
    let camera = format!("/urs/{cell}/camera");
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while !topics.contains_key(&camera) {
        let msg = tokio::time::timeout_at(deadline, ws.next())
            .await
            .unwrap_or_else(|_| panic!("no advertise of {camera}: got {topics:?}"))
            .unwrap()
            .unwrap();
        let Ws::Text(text) = msg else { continue };
        let v: serde_json::Value = serde_json::from_str(text.as_str()).unwrap();
        if v["op"] == "advertise" {
            for c in v["channels"].as_array().unwrap() {
                topics.insert(c["topic"].as_str().unwrap().to_string(), c.clone());
            }
        }
    }
    let cam = &topics[&camera];
    assert_eq!(cam["encoding"], "protobuf");
    assert_eq!(cam["schemaName"], "foxglove.CompressedImage");
    for stream in [
        "scene",
        "tf",
        "log",
        "decision",
        "arm_status",
        "session_error",
    ] {
        assert!(
            topics.contains_key(&format!("/urs/{cell}/{stream}")),
            "{stream} advertised: {:?}",
            topics.keys()
        );
    }
    let subscribe = serde_json::json!({
        "op": "subscribe",
        "subscriptions": [{"id": 7, "channelId": cam["id"]}],
    });
    ws.send(Ws::Text(subscribe.to_string().into()))
        .await
        .unwrap();

    // A session published on the bus by a client of the cell (until the view has joined, the
    // first ones may be lost: publish again).
    // What each frame of the session becomes: its CompressedImage, whichever comes first.
    let expected: Vec<Vec<u8>> = (0..OBJECTS)
        .map(|o| {
            let bytes = urs_protocol::encode(&frame("v1", o)).unwrap();
            let key = frame_key(cell, "v1", o).to_string();
            let (k, m) = urs_protocol::decode_keyed(&key, &bytes).unwrap();
            Viewables::new().copies(&k, &m, 0).remove(0).data
        })
        .collect();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    let payload = 'got: loop {
        publish_session(&hub, cell, "v1").await;
        let until = tokio::time::Instant::now() + Duration::from_millis(500);
        while let Ok(msg) = tokio::time::timeout_at(until.min(deadline), ws.next()).await {
            if let Ws::Binary(b) = msg.unwrap().unwrap() {
                // opcode 1 (message data), subscription id, log time, the message.
                assert_eq!(b[0], 1, "a message data frame");
                assert_eq!(u32::from_le_bytes(b[1..5].try_into().unwrap()), 7);
                break 'got b[13..].to_vec();
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "no image over the WebSocket: {}",
            log_text(&log)
        );
    };
    // An image of the session: foxglove.CompressedImage as protobuf, the frame's JPEG.
    assert!(
        expected.contains(&payload),
        "not one of the session's images"
    );
    let jpeg = jpeg();
    assert!(payload.windows(jpeg.len()).any(|w| w == jpeg.as_slice()));
}

/// `.venv/bin/python` with the checker's packages, or `None` (skipped) when tools/setup.sh has
/// not been run; with `URS_REQUIRE_MODEL=1` (CI) a missing one fails.
fn python() -> Option<PathBuf> {
    let py = workspace_root().join(".venv/bin/python");
    let ok = py.is_file()
        && Command::new(&py)
            .args(["-c", "import mcap, mcap_protobuf, jsonschema"])
            .status()
            .is_ok_and(|s| s.success());
    if ok {
        return Some(py);
    }
    skip_unless_required("the Python checker's packages are not installed: run tools/setup.sh");
    None
}

/// `node tools/foxglove/check.mjs` (Foxglove's own libraries: @mcap/core, @mcap/support,
/// @foxglove/ws-protocol; `tools/setup.sh` installs them where npm is), or `None` (skipped, or a
/// panic when the setup is required) without them.
fn foxglove_check() -> Option<Command> {
    let dir = workspace_root().join("tools/foxglove");
    let node = Command::new("node")
        .arg("--version")
        .stdout(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if node && dir.join("node_modules/@mcap/core").is_dir() {
        let mut c = Command::new("node");
        c.arg(dir.join("check.mjs"));
        return Some(c);
    }
    skip_unless_required("Foxglove's libraries are not installed (node and tools/foxglove/node_modules): run tools/setup.sh");
    None
}

/// What check.mjs printed: per topic, and its summary (last), having exited 0.
fn foxglove_report(out: &std::process::Output) -> (Vec<serde_json::Value>, serde_json::Value) {
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "check.mjs failed: {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let summary = lines.pop().unwrap();
    (lines, summary)
}

/// The topic `name`'s line of a check.mjs report.
fn foxglove_topic<'a>(topics: &'a [serde_json::Value], name: &str) -> &'a serde_json::Value {
    topics
        .iter()
        .find(|t| t["topic"] == name)
        .unwrap_or_else(|| panic!("no {name} in {topics:#?}"))
}

fn check_recording(py: &Path, file: &Path) -> serde_json::Value {
    let out = Command::new(py)
        .arg(workspace_root().join("tools/check_recording.py"))
        .arg(file)
        .arg("--json")
        .output()
        .unwrap();
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "no report ({e}): {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    assert!(
        out.status.success(),
        "check_recording.py failed: {:#}",
        report["failures"]
    );
    report
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_decodes_every_channel_of_a_recorders_file_from_its_schemas() {
    let Some(py) = python() else { return };
    let cell = "pyrec";
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("rec.mcap");
    let (port, hub) = router_hub().await;
    let log = std::fs::File::create(dir.path().join("record.log")).unwrap();
    let mut recorder = Proc::new(
        Command::new(urs_bin())
            .args([
                "record",
                "--cell",
                cell,
                "--keys",
                &format!("urs/{cell}/**"),
            ])
            .arg("--connect")
            .arg(format!("tcp/127.0.0.1:{port}"))
            .arg("--output")
            .arg(&file)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap(),
    );
    urs_bus::wait_for_roles(&hub, cell, &["recorder".into()], Duration::from_secs(30))
        .await
        .unwrap();
    publish_session(&hub, cell, "r1").await;
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let status = recorder
        .interrupt(Duration::from_secs(30))
        .expect("the recorder stops on SIGINT");
    assert!(status.success(), "recorder: {status:?}");
    // The recorder may have split or named the file by its start time: take what it wrote.
    let written: Vec<PathBuf> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    assert_eq!(written.len(), 1, "{written:?}");
    let report = check_recording(&py, &written[0]);
    assert_eq!(report["images"], OBJECTS, "{report:#}");
    let json: Vec<&str> = report["json_kinds"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    for kind in [
        "SessionManifest",
        "Features",
        "Decision",
        "ArmCommand",
        "ArmStatus",
        "SessionError",
    ] {
        assert!(json.contains(&kind), "{kind} has a JSON copy: {json:?}");
    }
    let topics: Vec<&str> = report["channels"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|c| c["topic"].as_str())
        .collect();
    for t in ["camera", "scene", "tf", "log"] {
        assert!(
            topics.contains(&format!("/urs/{cell}/{t}").as_str()),
            "{t}: {topics:?}"
        );
    }

    // The same file read by Foxglove's own libraries, as the app opens it.
    let Some(mut node) = foxglove_check() else {
        return;
    };
    let out = node.arg("file").arg(&written[0]).output().unwrap();
    let (topics, summary) = foxglove_report(&out);
    assert_eq!(summary["failed"], 0, "{topics:#?}");
    assert_eq!(summary["images_decoded"], OBJECTS, "{topics:#?}");
    for (t, schema) in [
        ("scene", "foxglove.SceneUpdate"),
        ("tf", "foxglove.FrameTransform"),
        ("log", "foxglove.Log"),
        ("decision", "urs.json.Decision"),
    ] {
        let line = foxglove_topic(&topics, &format!("/urs/{cell}/{t}"));
        assert_eq!(line["schema"], schema);
        assert!(line["decoded"].as_u64().unwrap() > 0, "{line}");
    }
}

/// Foxglove's own WebSocket client (@foxglove/ws-protocol, through tools/foxglove/check.mjs)
/// subscribes to every topic `urs view` advertises and decodes what comes, as the app does.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxgloves_own_client_reads_the_live_view() {
    let Some(mut node) = foxglove_check() else {
        return;
    };
    let cell = "fgview";
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("view.log");
    let (port, hub) = router_hub().await;
    let (_view, ws_port) = start_view(port, cell, &log);
    let client = node
        .args(["live", &format!("ws://127.0.0.1:{ws_port}"), "8"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Connected and subscribed (the view advertises every topic from the start).
    tokio::time::sleep(Duration::from_millis(2500)).await;
    publish_session(&hub, cell, "fg1").await;
    let out = tokio::task::spawn_blocking(move || client.wait_with_output())
        .await
        .unwrap()
        .unwrap();
    let (topics, summary) = foxglove_report(&out);
    assert_eq!(summary["failed"], 0, "{topics:#?}");
    assert_eq!(
        summary["images_decoded"],
        OBJECTS,
        "{topics:#?}\n{}",
        log_text(&log)
    );
    for t in ["scene", "tf", "log", "decision", "arm_status"] {
        let line = foxglove_topic(&topics, &format!("/urs/{cell}/{t}"));
        assert!(line["decoded"].as_u64().unwrap() > 0, "{line}");
    }
}

/// Rewrites a committed recording's urs messages through the recorder's sink, with viewable
/// copies (`viewable`) or without; returns the file's size.
fn rerecord(src: &Path, dst: &Path, viewable: bool) -> u64 {
    let rec = urs_recording::Recording::open(src).unwrap();
    let mut sink = urs_recording::McapSink::create(dst, Default::default()).unwrap();
    if !viewable {
        sink = sink.without_viz();
    }
    for m in rec.urs_messages() {
        sink.write(&m.topic, &m.data, m.log_time_ns, m.publish_time_ns)
            .unwrap();
    }
    sink.finish().unwrap();
    std::fs::metadata(dst).unwrap().len()
}

/// The sample's multi-view recording (28 objects, 112 views, 7 bins) through the recorder's
/// sink: Python decodes every channel from its schemas; each frame is stored once, as its camera
/// image (`urs_recording::frame_image`), and the copies cost the JSON of the other messages, at
/// most 2.5 times their bincode. With `$URS_RERUN` or `.venv/bin/rerun` (rerun-sdk 0.41,
/// tools/requirements-viewers.txt, installed by tools/setup.sh; required with `URS_REQUIRE_MODEL`)
/// `rerun mcap convert` is checked to make the camera topic `EncodedImage`s. Measured 2026-12-16 (default sink, uncompressed chunks): 1 848 752 bytes
/// without copies, 3 290 356 with (+78.0 %, nearly all of it the features' JSON). Before frames
/// were their own image: 1 841 161 and 4 487 135 (+143.7 %: images +1.20 MB, features JSON
/// +1.30 MB, the rest +0.1 MB).
#[test]
fn the_samples_recording_with_viewable_copies_decodes_in_python_at_a_bounded_overhead() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let src = workspace_root().join("recordings/multi-view.mcap");
    let with = dir.path().join("with.mcap");
    let without = dir.path().join("without.mcap");
    let (a, b) = (rerecord(&src, &with, true), rerecord(&src, &without, false));
    let rec = urs_recording::Recording::open(&src).unwrap();
    let (mut images, mut others, mut frames) = (0u64, 0u64, 0u64);
    for m in rec.urs_messages() {
        if m.schema.as_deref() == Some("urs.Frame") {
            frames += 1;
            images += m.data.len() as u64;
        } else {
            others += m.data.len() as u64;
        }
    }
    println!(
        "multi-view: {b} bytes without viewable copies, {a} with: +{:.1} % (urs frames {images} \
         bytes, other urs messages {others} bytes)",
        (a as f64 / b as f64 - 1.0) * 100.0
    );
    // A frame is its own image (stored once, with or without the copies): the copies cost the
    // JSON of the other messages, at most 2.5 times their bincode, and the scene, tf and log.
    assert!(
        a - b <= others * 5 / 2,
        "viewable copies cost {} bytes",
        a - b
    );
    assert!(
        b <= images + others + 100_000,
        "{b} bytes without the copies for {} bytes of urs messages",
        images + others
    );
    let report = check_recording(&py, &with);
    assert_eq!(report["images"], frames, "every frame's image decodes");
    let rerun = std::env::var_os("URS_RERUN")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join(".venv/bin/rerun"));
    if rerun.is_file() {
        let rrd = dir.path().join("with.rrd");
        let ok = Command::new(&rerun)
            .args(["mcap", "convert"])
            .arg(&with)
            .arg("-o")
            .arg(&rrd)
            .env("RERUN_ANALYTICS", "false")
            .status()
            .unwrap();
        assert!(ok.success());
        let out = Command::new(&rerun)
            .args(["rrd", "print"])
            .arg(&rrd)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.lines()
                .any(|l| l.contains("/urs/demo/camera") && l.contains("EncodedImage:blob")),
            "rerun made no EncodedImage of the camera topic"
        );
    } else {
        skip_unless_required(
            "rerun is not installed in .venv (tools/requirements-viewers.txt): run tools/setup.sh",
        );
    }
}
