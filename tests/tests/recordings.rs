//! The committed recordings: each verifies, an altered copy does not, other MCAP readers open them,
//! and a recorder killed with SIGKILL leaves a recoverable file.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use urs_inference_worker::{ort_environment, Embedder, Recipe, ResolvedModel};
use urs_protocol::{decode, encode, Decision, ImageEncoding};
use urs_recorder::{McapSink, Recording};
use urs_tests::{model_options, urs_bin, workspace_root};

fn recordings() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(workspace_root().join("recordings"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    assert!(
        files.len() >= 3,
        "recordings/ holds {} recordings",
        files.len()
    );
    files
}

/// The embedder of the feature space a recording's features were made in (model and recipe).
fn embedder_for(rec: &Recording) -> Option<Embedder> {
    let opts = model_options()?;
    let space = urs_replay::recorded_feature_space(rec).unwrap();
    let (id, recipe) = Recipe::parse(&space).unwrap();
    let dir = opts.model_dir.unwrap();
    if !dir.join(format!("{id}.json")).is_file() {
        let msg = format!("{id} is not installed: run tools/setup.sh");
        assert!(std::env::var_os("URS_REQUIRE_MODEL").is_none(), "{msg}");
        eprintln!("skipped: {msg}");
        return None;
    }
    let model = ResolvedModel::find(&dir, id).unwrap();
    let env = ort_environment(&opts.ort_lib.unwrap()).unwrap();
    Some(Embedder::new(&env, model, 1).unwrap().with_recipe(recipe))
}

#[test]
fn every_committed_recording_verifies_bit_for_bit() {
    for file in recordings() {
        let rec = Recording::open(&file).unwrap();
        let Some(mut emb) = embedder_for(&rec) else {
            return;
        };
        let verdict =
            urs_replay::verify(&rec, &mut emb, &urs_replay::VerifyOptions::default()).unwrap();
        assert!(
            verdict.identical(),
            "{}: {:?}",
            file.display(),
            verdict.sessions
        );
        assert!(verdict
            .sessions
            .iter()
            .all(|s| s.decision_compared && s.commands_compared == 28));
    }
}

/// Copies a recording, changing the bin of object 0 in its decision.
fn altered_copy(src: &Path, dst: &Path) {
    let rec = Recording::open(src).unwrap();
    let mut sink = McapSink::create(dst, Default::default()).unwrap();
    let mut altered = false;
    for m in &rec.messages {
        let mut m = m.clone();
        if m.schema.as_deref() == Some("urs.Decision") {
            let mut d: Decision = decode(&m.data).unwrap();
            d.assignments[0].bin = (d.assignments[0].bin + 1) % d.bins;
            m.data = encode(&d).unwrap();
            altered = true;
        }
        sink.write_message(&m).unwrap();
    }
    sink.finish().unwrap();
    assert!(altered);
}

#[test]
fn an_altered_decision_is_caught_with_a_readable_diff_and_a_failing_exit_code() {
    let original = workspace_root().join("recordings/multi-view.mcap");
    let Some(mut emb) = embedder_for(&Recording::open(&original).unwrap()) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("altered.mcap");
    altered_copy(&original, &copy);
    let verdict = urs_replay::verify(
        &Recording::open(&copy).unwrap(),
        &mut emb,
        &Default::default(),
    )
    .unwrap();
    assert!(!verdict.identical());
    let all: Vec<&String> = verdict
        .sessions
        .iter()
        .flat_map(|s| &s.divergences)
        .collect();
    assert!(
        all.iter()
            .any(|d| d.starts_with("decision: object 0: recorded bin")),
        "{all:?}"
    );
    let opts = model_options().unwrap();
    let status = Command::new(urs_bin())
        .args(["verify", copy.to_str().unwrap(), "--model-dir"])
        .arg(opts.model_dir.unwrap())
        .arg("--ort-lib")
        .arg(opts.ort_lib.unwrap())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert_eq!(status.code(), Some(1));
}

#[test]
fn python_mcap_reads_every_recording_and_sees_foxglove_images() {
    let python = workspace_root().join(".venv/bin/python");
    if !python.is_file() {
        eprintln!("skipped: .venv is absent (run tools/setup.sh)");
        return;
    }
    let script = r#"
import sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    r = make_reader(f)
    counts = {}
    for schema, channel, message in r.iter_messages():
        name = schema.name if schema else ""
        counts[name] = counts.get(name, 0) + 1
print(counts.get("foxglove.CompressedImage", 0), counts.get("urs.Frame", 0), counts.get("urs.Decision", 0))
"#;
    for file in recordings() {
        let out = Command::new(&python)
            .arg("-c")
            .arg(script)
            .arg(&file)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let n: Vec<u64> = String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .map(|s| s.parse().unwrap())
            .collect();
        assert!(n[0] > 0 && n[0] == n[1], "{}: {n:?}", file.display());
        assert_eq!(n[2], 1);
    }
}

#[test]
fn info_lists_the_sessions_and_their_decisions() {
    let rec = Recording::open(&workspace_root().join("recordings/worker-lost.mcap")).unwrap();
    let info = urs_replay::info(&rec);
    assert_eq!(info.sessions.len(), 1);
    let s = &info.sessions[0];
    assert_eq!((s.objects, s.views, s.bins, s.picks_done), (28, 112, 7, 28));
    assert_eq!(s.method.as_deref(), Some("mvec"));
    let frames = info
        .groups
        .iter()
        .find(|g| g.schema == "urs.Frame")
        .unwrap();
    assert!(
        frames.messages > 112,
        "re-dispatched frames are in the recording"
    );
    assert!(info.metadata["urs"].contains_key("model_sha256"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_killed_with_sigkill_leaves_a_recoverable_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("killed.mcap");
    let (port, hub) = urs_tests::router_hub().await;
    let mut child = Command::new(urs_bin())
        .args([
            "record",
            "--cell",
            "kill",
            "--keys",
            "urs/kill/**",
            "--connect",
        ])
        .arg(format!("tcp/127.0.0.1:{port}"))
        .arg("--output")
        .arg(&file)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    urs_bus::wait_for_roles(&hub, "kill", &["recorder".into()], Duration::from_secs(20))
        .await
        .unwrap();
    // ~6 MB of frames: several 1 MiB chunks reach the disk before the kill.
    let image = std::fs::read(workspace_root().join("samples/tools-blc2/usb/11.jpg")).unwrap();
    for i in 0..300u32 {
        let frame = urs_protocol::Frame {
            session: "s".into(),
            object: i,
            view: 0,
            capture_ns: u64::from(i),
            encoding: ImageEncoding::Jpeg,
            width: 320,
            height: 240,
            data: image.clone(),
            roi: None,
        };
        let key = urs_protocol::Key::Frame {
            cell: "kill".into(),
            session: "s".into(),
            worker: "w".into(),
            object: i,
            view: 0,
        };
        urs_bus::publish(&hub, &key, &frame).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(
        Recording::open(&file).is_err(),
        "a killed recorder leaves no summary"
    );
    let fixed = dir.path().join("recovered.mcap");
    let report = urs_recorder::recover(&file, &fixed).unwrap();
    assert!(report.was_damaged);
    let rec = Recording::open(&fixed).unwrap();
    let frames = rec.urs_messages().count() as u64;
    assert!(frames >= 50, "recovered {frames} frames");
    assert!(
        report.messages >= frames,
        "viewable copies are recovered too"
    );
    for m in rec.urs_messages() {
        decode::<urs_protocol::Frame>(&m.data).unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorder_splits_files_by_size_and_honours_excludes() {
    let dir = tempfile::tempdir().unwrap();
    let (port, hub) = urs_tests::router_hub().await;
    let out = dir.path().join("split.mcap");
    let args: urs_recorder::RecorderArgs = urs_bus::parse_args(&[
        "--cell",
        "rot",
        "--keys",
        "urs/rot/**",
        "--exclude",
        "urs/rot/session/*/features/*/*",
        "--split-size-mb",
        "1",
        "--no-viz",
        "--output",
        out.to_str().unwrap(),
    ])
    .unwrap();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let recorder = tokio::spawn(urs_recorder::run(
        urs_bus::open(&urs_bus::BusConfig::loopback_peer(port))
            .await
            .unwrap(),
        args,
        Default::default(),
        std::sync::Arc::new(urs_bus::SystemClock),
        urs_bus::Counters::default(),
        shutdown,
    ));
    urs_bus::wait_for_roles(&hub, "rot", &["recorder".into()], Duration::from_secs(20))
        .await
        .unwrap();
    let image = std::fs::read(workspace_root().join("samples/tools-blc2/usb/11.jpg")).unwrap();
    for i in 0..120u32 {
        let frame = urs_protocol::Frame {
            session: "s".into(),
            object: i,
            view: 0,
            capture_ns: 0,
            encoding: ImageEncoding::Jpeg,
            width: 320,
            height: 240,
            data: image.clone(),
            roi: None,
        };
        let key = urs_protocol::Key::Frame {
            cell: "rot".into(),
            session: "s".into(),
            worker: "w".into(),
            object: i,
            view: 0,
        };
        urs_bus::publish(&hub, &key, &frame).await.unwrap();
        let f = urs_protocol::Features {
            session: "s".into(),
            object: i,
            view: 0,
            model_id: "m".into(),
            model_sha256: "00".into(),
            dim: 2,
            values: vec![0.0, 1.0],
            worker: "w".into(),
            capture_ns: 0,
            compute_us: 0,
        };
        let key = urs_protocol::Key::Features {
            cell: "rot".into(),
            session: "s".into(),
            object: i,
            view: 0,
        };
        urs_bus::publish(&hub, &key, &f).await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(1000)).await;
    trigger.trigger();
    let summary = recorder.await.unwrap().unwrap();
    assert!(summary.files.len() >= 2, "{:?}", summary.files);
    assert_eq!(summary.files[0], out);
    let mut frames = 0;
    for f in &summary.files {
        let rec = Recording::open(f).unwrap();
        assert!(
            rec.messages.iter().all(|m| !m.topic.contains("/features/")),
            "features were excluded"
        );
        assert!(
            rec.messages
                .iter()
                .all(|m| m.encoding == urs_protocol::MESSAGE_ENCODING),
            "no viz copies"
        );
        frames += rec.messages.len();
    }
    assert_eq!(frames, 120, "every frame in exactly one file");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_republishes_every_urs_message_in_order_under_a_remapped_cell() {
    let rec = Recording::open(&workspace_root().join("recordings/single-view.mcap")).unwrap();
    let expected: Vec<String> = rec
        .urs_messages()
        .map(|m| m.topic.replacen("urs/demo/", "urs/rp/", 1))
        .collect();
    let (port, hub) = urs_tests::router_hub().await;
    let remapped = hub.declare_subscriber("urs/rp/**").await.unwrap();
    let original = hub.declare_subscriber("urs/demo/**").await.unwrap();
    let _presence = urs_bus::announce(&hub, "rp", "listener", "test")
        .await
        .unwrap();
    let replayer = urs_bus::open(&urs_bus::BusConfig::loopback_peer(port))
        .await
        .unwrap();
    urs_bus::wait_for_roles(
        &replayer,
        "rp",
        &["listener".into()],
        Duration::from_secs(20),
    )
    .await
    .unwrap();
    let args: urs_replay::ReplayArgs =
        urs_bus::parse_args(&["--rate", "max", "--remap-cell", "demo=rp"]).unwrap();
    let report = urs_replay::replay(&replayer, &rec, &args).await.unwrap();
    assert_eq!(report.messages as usize, expected.len());
    let mut got = Vec::new();
    while got.len() < expected.len() {
        let s = tokio::time::timeout(Duration::from_secs(10), remapped.recv_async())
            .await
            .expect("a replayed message is missing")
            .unwrap();
        got.push(s.key_expr().as_str().to_string());
    }
    assert_eq!(
        got, expected,
        "same keys, same order (one publisher, one link)"
    );
    assert!(
        original.try_recv().unwrap().is_none(),
        "nothing under the old cell"
    );
}
