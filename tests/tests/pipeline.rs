//! The whole pipeline in one process over real Zenoh sessions, with real inference, and the
//! recording it leaves.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use urs::args::camera::CameraArgs;
use urs::cell::{args_from, load_workers, CellOptions, LocalCell, Observer};
use urs_bus::{Clock, SystemClock};
use urs_protocol::{decode, Decision, Features, SessionManifest, ViewRef};
use urs_tests::{model_options, sample_dir};

fn nmi_of(manifest: &SessionManifest, decision: &Decision) -> f64 {
    let classes: Vec<String> = manifest
        .objects
        .iter()
        .map(|o| o.label.clone().unwrap())
        .collect();
    let mut names: Vec<&String> = classes.iter().collect();
    names.sort();
    names.dedup();
    let truth: Vec<usize> = classes
        .iter()
        .map(|c| names.iter().position(|n| *n == c).unwrap())
        .collect();
    let pred: Vec<usize> = decision
        .assignments
        .iter()
        .map(|a| a.bin as usize)
        .collect();
    urs_cluster::nmi(&truth, &pred).unwrap()
}

struct Outcome {
    manifest: SessionManifest,
    observed: urs::cell::Observed,
    recording: std::path::PathBuf,
    counters: BTreeMap<String, BTreeMap<String, u64>>,
    _dir: tempfile::TempDir,
}

async fn run_sample(session: &str, views: Option<usize>) -> Option<Outcome> {
    let model = model_options()?;
    let dir = tempfile::tempdir().unwrap();
    let recording = dir.path().join("run.mcap");
    let cell = format!("t-{session}");
    let workers = load_workers(&cell, 2, &model).unwrap();
    let local = LocalCell::start(
        CellOptions {
            cell: cell.clone(),
            recording: Some(recording.clone()),
            metadata: BTreeMap::new(),
            // The paper's pipeline, session by session (decided again below with
            // `urs_decide::decide`); the bin memory's own tests are shift.rs and the stream eval.
            consensus_argv: vec!["--bin-memory".into(), "off".into()],
            arm_argv: vec![],
        },
        workers,
    )
    .await
    .unwrap();
    let mut argv = vec![
        "--cell".to_string(),
        cell.clone(),
        "--session".into(),
        session.into(),
        "--require".into(),
        "consensus,arm-bridge,recorder,observer".into(),
        "--source".into(),
        sample_dir().display().to_string(),
    ];
    if let Some(v) = views {
        argv.extend(["--views".into(), v.to_string()]);
    }
    let argv: Vec<&str> = argv.iter().map(String::as_str).collect();
    let args = args_from::<CameraArgs>(&argv)
        .unwrap()
        .into_config()
        .unwrap();
    let clock: Arc<dyn Clock> = Arc::new(SystemClock);
    let prepared = urs_camera_edge::prepare_from_config(&args, &clock).unwrap();
    let observer = Observer::start(local.peer().await.unwrap(), &cell, session, false, 0)
        .await
        .unwrap();
    let camera = local.peer().await.unwrap();
    let counters = urs_bus::Counters::default();
    let report = tokio::time::timeout(
        Duration::from_secs(120),
        urs_camera_edge::run_session(&camera, &prepared, &args, &counters),
    )
    .await
    .unwrap()
    .unwrap();
    assert_eq!(report.frames, prepared.frames.len());
    assert_eq!(
        report.per_worker.len(),
        2,
        "both workers took frames: {:?}",
        report.per_worker
    );
    let observed = tokio::time::timeout(Duration::from_secs(60), observer.finish())
        .await
        .unwrap()
        .unwrap();
    let counters = local.counter_snapshot();
    local.stop().await.unwrap();
    Some(Outcome {
        manifest: prepared.manifest,
        observed,
        recording,
        counters,
        _dir: dir,
    })
}

/// Reads every message of a recording (urs_recording's streaming reader, which strips the
/// channel-per-kind envelope): (key, payload, is a urs message), in log-time order.
fn read_recording(path: &std::path::Path) -> Vec<(String, Vec<u8>, bool)> {
    urs_recording::Recording::stream(path)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            let raw = m.is_urs();
            (m.topic, m.data, raw)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn multi_view_sample_is_sorted_recorded_and_redecidable() {
    let Some(out) = run_sample("mv", None).await else {
        return;
    };
    let (_, decision) = out.observed.decision.clone().unwrap_or_else(|| {
        panic!(
            "no decision: error {:?}, {} features seen, done {:?}, counters {:?}",
            out.observed.error,
            out.observed.features_at.len(),
            out.observed.done,
            out.counters
        )
    });
    assert_eq!(decision.method, urs_protocol::Method::Mvec);
    assert_eq!(decision.assignments.len(), 28);
    assert_eq!(decision.features_used, 112);
    let nmi = nmi_of(&out.manifest, &decision);
    assert!(nmi >= 0.85, "MVEC NMI {nmi}");
    assert_eq!(out.observed.done.len(), 28, "every object picked");
    assert!(out.observed.complete.is_some());
    assert_eq!(out.observed.commands.len(), 28);
    for (node, c) in &out.counters {
        for (name, v) in c {
            let fine = matches!(
                name.as_str(),
                "features_published"
                    | "sessions_decided"
                    | "commands_executed"
                    | "sessions_completed"
                    | "messages_recorded"
                    | "state_queries"
                    | "remote_queries"
                    | "manifests_heard"
            );
            assert!(fine || *v == 0, "{node}.{name} = {v}");
        }
    }

    // The recording holds the whole session, and deciding again from its features gives the
    // recorded decision bit for bit.
    let messages = read_recording(&out.recording);
    let mut features = BTreeMap::new();
    let mut recorded_decision = None;
    let mut manifest = None;
    // The viewable JSON copies (e.g. `/urs/<cell>/decision`) are not urs messages.
    for (topic, data, _) in messages.iter().filter(|(_, _, raw)| *raw) {
        if topic.contains("/features/") {
            let f: Features = decode(data).unwrap();
            features.insert(
                ViewRef {
                    object: f.object,
                    view: f.view,
                },
                f,
            );
        } else if topic.ends_with("/decision") {
            recorded_decision = Some(decode::<Decision>(data).unwrap());
        } else if topic.ends_with("/manifest") {
            manifest = Some(decode::<SessionManifest>(data).unwrap());
        }
    }
    let frames = messages
        .iter()
        .filter(|(t, _, raw)| *raw && t.contains("/frame/"))
        .count();
    assert_eq!(frames, 112);
    assert_eq!(features.len(), 112);
    let recorded_decision = recorded_decision.expect("decision recorded");
    assert_eq!(recorded_decision, decision);
    let again = urs_decide::decide(&manifest.expect("manifest recorded"), &features).unwrap();
    assert_eq!(
        urs_protocol::encode(&again).unwrap(),
        urs_protocol::encode(&decision).unwrap()
    );

    // Other MCAP readers open it: the Python `mcap` package installed by tools/setup.sh.
    let python = urs_tests::workspace_root().join(".venv/bin/python");
    if python.is_file() {
        let script = "import sys\nfrom mcap.reader import make_reader\nr = make_reader(open(sys.argv[1], 'rb'))\ns = r.get_summary()\nn = sum(1 for _ in r.iter_messages())\nprint(n, s.statistics.message_count, len(s.schemas))\n";
        let out_py = std::process::Command::new(python)
            .arg("-c")
            .arg(script)
            .arg(&out.recording)
            .output()
            .unwrap();
        assert!(
            out_py.status.success(),
            "{}",
            String::from_utf8_lossy(&out_py.stderr)
        );
        let text = String::from_utf8_lossy(&out_py.stdout);
        let fields: Vec<u64> = text
            .split_whitespace()
            .map(|s| s.parse().unwrap())
            .collect();
        assert_eq!(fields[0], messages.len() as u64);
        assert_eq!(fields[1], messages.len() as u64);
        assert!(fields[2] >= 5, "schemas: {text}");
    } else {
        eprintln!("skipped the Python MCAP check: .venv is absent (run tools/setup.sh)");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn single_view_session_uses_agglomerative_clustering() {
    let Some(out) = run_sample("sv", Some(1)).await else {
        return;
    };
    let (_, decision) = out.observed.decision.clone().expect("a decision");
    assert_eq!(decision.method, urs_protocol::Method::SingleView);
    assert_eq!(decision.features_used, 28);
    assert!(decision.assignments.iter().all(|a| a.confidence == 1.0));
    let nmi = nmi_of(&out.manifest, &decision);
    // The reference single-view NMI on BLC2 is 0.84 on average over random views.
    assert!(nmi > 0.6, "single-view NMI {nmi}");
    assert_eq!(out.observed.done.len(), 28);
}
