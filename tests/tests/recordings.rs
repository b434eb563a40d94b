//! The committed recordings: each verifies, an altered copy does not, other MCAP readers open them,
//! and a recorder killed with SIGKILL leaves a recoverable file.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use urs_embed::Embedder;
use urs_protocol::{decode, encode, Decision, ImageEncoding, Inbound, NodeConfig};
use urs_recording::{McapSink, Recording};
use urs_tests::{model_options, skip_unless_required, urs_bin, workspace_root};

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

/// The embedder `urs verify` runs for a recording: its workers' recorded configuration, else the
/// feature space its features name.
fn embedder_for(rec: &Recording) -> Option<Embedder> {
    let opts = model_options()?;
    let (config, _) = urs_replay::embedding_for(rec).unwrap();
    let dir = opts.model_dir.unwrap();
    if !dir.join(format!("{}.json", config.model)).is_file() {
        skip_unless_required(&format!(
            "{} is not installed: run tools/setup.sh",
            config.model
        ));
        return None;
    }
    Some(Embedder::from_config(&config, &dir, opts.ort_lib.as_deref()).unwrap())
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
        // Recorded before nodes published their configuration: the defaults are what ran.
        assert_eq!(verdict.embedding.config.recorded_by, None);
        assert!(verdict
            .sessions
            .iter()
            .all(|s| s.arm.as_ref().is_some_and(|(_, c)| c.recorded_by.is_none())));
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
    let report = urs_recording::recover(&file, &fixed).unwrap();
    assert!(report.was_damaged);
    let rec = Recording::open(&fixed).unwrap();
    // The recorder's own configuration comes first; then the frames.
    let frames = rec
        .urs_messages()
        .filter(|m| m.topic.contains("/frame/"))
        .count() as u64;
    assert!(frames >= 50, "recovered {frames} frames");
    assert!(
        report.messages >= frames,
        "viewable copies are recovered too"
    );
    for m in rec.urs_messages().filter(|m| m.topic.contains("/frame/")) {
        decode::<urs_protocol::Frame>(&m.data).unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recorder_splits_files_by_size_and_honours_excludes() {
    let dir = tempfile::tempdir().unwrap();
    let (port, hub) = urs_tests::router_hub().await;
    let out = dir.path().join("split.mcap");
    let args = urs_recorder::RecorderConfig {
        cell: "rot".into(),
        keys: "urs/rot/**".into(),
        exclude: vec!["urs/rot/session/*/features/*/*/*".into()],
        split_size_mb: Some(1),
        no_viz: true,
        output: out.clone(),
        ..urs_recorder::RecorderConfig::default()
    };
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let recorder = tokio::spawn(urs_recorder::run(
        urs_bus::open(&urs_bus::BusConfig::loopback_peer(port))
            .await
            .unwrap(),
        args.clone(),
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
            worker: Some("w".into()),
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
    let mut configs: Vec<NodeConfig> = Vec::new();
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
        frames += rec
            .messages
            .iter()
            .filter(|m| m.topic.contains("/frame/"))
            .count();
        configs.extend(rec.node_configs());
    }
    assert_eq!(frames, 120, "every frame in exactly one file");
    // The recorder records its own configuration, and every new file starts with it again: one
    // file alone says what ran.
    assert_eq!(configs.len(), summary.files.len(), "{configs:?}");
    assert!(configs.iter().all(|c| *c == configs[0]), "{configs:?}");
    assert_eq!(configs[0].role, "recorder");
    let recorded: urs_recorder::RecorderConfig =
        serde_json::from_str(&configs[0].config_json).unwrap();
    assert_eq!(recorded, args);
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
    let args = urs::args::replay::ReplayArgs::into_options(
        urs::args::parse_args(&["--rate", "max", "--remap-cell", "demo=rp"]).unwrap(),
    );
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

/// Rewrites a recording, passing each recorded node configuration of `role` through `edit`.
fn with_edited_config(src: &Path, dst: &Path, role: &str, edit: impl Fn(&mut serde_json::Value)) {
    let rec = Recording::open(src).unwrap();
    let metadata = rec.metadata.get("urs").cloned().unwrap_or_default();
    let mut sink = McapSink::create(dst, metadata).unwrap();
    let mut edited = 0;
    for m in &rec.messages {
        let mut m = m.clone();
        if let Ok((_, Inbound::NodeConfig(mut c))) = m.decode() {
            if c.role == role {
                let mut json: serde_json::Value = serde_json::from_str(&c.config_json).unwrap();
                edit(&mut json);
                c.config_json = json.to_string();
                m.data = encode(&c).unwrap();
                edited += 1;
            }
        }
        sink.write_message(&m).unwrap();
    }
    sink.finish().unwrap();
    assert!(edited > 0, "no {role} configuration in {}", src.display());
}

/// A cell that ran with a non-default tool length, a bins file and another model than the
/// default one verifies identical with the configuration it recorded; the same recording with its
/// arm configuration edited diverges in the arm commands, and nowhere else.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_cell_run_with_its_own_configuration_verifies_with_the_recorded_one() {
    use urs::args::camera::CameraArgs;
    use urs::cell::{args_from, load_workers, CellOptions, LocalCell, Observer};

    let Some(model) = model_options() else {
        return;
    };
    assert_ne!(model.model, urs_embed::EmbedConfig::DEFAULT_MODEL);
    let dir = tempfile::tempdir().unwrap();
    let bins = dir.path().join("bins.json");
    let poses: Vec<serde_json::Value> = (0..8)
        .map(|i| serde_json::json!({"x_m": 0.25 + 0.04 * f64::from(i), "y_m": 0.40, "z_m": 0.12, "yaw_rad": 0.0}))
        .collect();
    std::fs::write(&bins, serde_json::to_string(&poses).unwrap()).unwrap();
    let recording = dir.path().join("run.mcap");
    let cell = "cfg";
    let local = LocalCell::start(
        CellOptions {
            cell: cell.into(),
            recording: Some(recording.clone()),
            arm_argv: vec![
                "--tool-m".into(),
                "0.2".into(),
                "--bins-file".into(),
                bins.display().to_string(),
            ],
            ..CellOptions::default()
        },
        load_workers(cell, 1, &model).unwrap(),
    )
    .await
    .unwrap();
    let argv = [
        "--cell",
        cell,
        "--session",
        "cfg-1",
        "--require",
        "consensus,arm-bridge,recorder,observer",
        "--views",
        "1",
        "--source",
    ];
    let source = urs_tests::sample_dir().display().to_string();
    let mut argv: Vec<&str> = argv.to_vec();
    argv.push(&source);
    let args = args_from::<CameraArgs>(&argv)
        .unwrap()
        .into_config()
        .unwrap();
    let clock: std::sync::Arc<dyn urs_bus::Clock> = std::sync::Arc::new(urs_bus::SystemClock);
    let prepared = urs_camera_edge::prepare_from_config(&args, &clock).unwrap();
    let observer = Observer::start(local.peer().await.unwrap(), cell, "cfg-1", false, 0)
        .await
        .unwrap();
    let camera = local.peer().await.unwrap();
    tokio::time::timeout(
        Duration::from_secs(120),
        urs_camera_edge::run_session(&camera, &prepared, &args, &urs_bus::Counters::default()),
    )
    .await
    .unwrap()
    .unwrap();
    let observed = tokio::time::timeout(Duration::from_secs(60), observer.finish())
        .await
        .unwrap()
        .unwrap();
    assert!(observed.decision.is_some() && observed.complete.is_some());
    local.stop().await.unwrap();

    // What the nodes ran is in the recording.
    let rec = Recording::open(&recording).unwrap();
    let roles: Vec<String> = rec.node_configs().iter().map(|c| c.role.clone()).collect();
    for role in ["arm-bridge", "inference-worker", "recorder"] {
        assert!(roles.iter().any(|r| r == role), "{role} not in {roles:?}");
    }
    let Some(mut emb) = embedder_for(&rec) else {
        return;
    };
    assert_eq!(emb.model().spec.id, model.model);
    let verdict = urs_replay::verify(&rec, &mut emb, &Default::default()).unwrap();
    assert!(verdict.identical(), "{:?}", verdict.sessions);
    let s = &verdict.sessions[0];
    assert!(s.decision_compared);
    assert_eq!(s.commands_compared, observed.commands.len());
    assert!(s.commands_compared > 0);
    let (arm, used) = s.arm.clone().unwrap();
    assert_eq!(arm, "arm0");
    assert_eq!(used.recorded_by.as_deref(), Some("arm-bridge/arm0"));
    for field in ["tool_m=0.2", "bins=[8 entries]"] {
        assert!(used.non_default.iter().any(|f| f == field), "{used:?}");
    }
    assert_eq!(
        verdict.embedding.config.recorded_by.as_deref(),
        Some("inference-worker/worker-0")
    );

    // Not passing for the wrong reason: with the defaults, the arm commands differ.
    let defaults = dir.path().join("defaults.mcap");
    with_edited_config(&recording, &defaults, "arm-bridge", |json| {
        let (cell, arm) = (json["cell"].clone(), json["arm"].clone());
        *json = serde_json::json!({"cell": cell, "arm": arm});
    });
    let verdict = urs_replay::verify(
        &Recording::open(&defaults).unwrap(),
        &mut emb,
        &Default::default(),
    )
    .unwrap();
    assert!(!verdict.identical());

    // An edited tool length is reported as exactly that: the arm commands, nothing else.
    let edited = dir.path().join("edited.mcap");
    with_edited_config(&recording, &edited, "arm-bridge", |json| {
        json["tool_m"] = serde_json::json!(0.25);
    });
    let verdict = urs_replay::verify(
        &Recording::open(&edited).unwrap(),
        &mut emb,
        &Default::default(),
    )
    .unwrap();
    assert!(!verdict.identical());
    let s = &verdict.sessions[0];
    assert!(!s.divergences.is_empty());
    assert!(
        s.divergences.iter().all(|d| d.starts_with("arm")),
        "{:?}",
        s.divergences
    );
    assert!(s
        .arm
        .as_ref()
        .unwrap()
        .1
        .non_default
        .iter()
        .any(|f| f == "tool_m=0.25"));

    // And the command line says so with its exit code.
    let opts = model_options().unwrap();
    for (file, code) in [(&recording, 0), (&edited, 1)] {
        let status = Command::new(urs_bin())
            .arg("verify")
            .arg(file)
            .arg("--model-dir")
            .arg(opts.model_dir.clone().unwrap())
            .arg("--ort-lib")
            .arg(opts.ort_lib.clone().unwrap())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert_eq!(status.code(), Some(code), "{}", file.display());
    }
}

/// What an arm-bridge sends in a rewritten recording.
enum ArmScript {
    /// The arm starts the session away from home (where a previous session, in a previous file,
    /// left it).
    AwayFromHome,
    /// Command `seq` fails mid-motion (halted above its pick) and is sent again, re-planned from
    /// there.
    InterruptedAt(u32),
}

/// Copies `src` with its arm commands and statuses replaced by what a bridge running `script`
/// sends: real plans (the recorded configuration: here the defaults), each from where the arm is.
fn with_arm_script(src: &Path, dst: &Path, script: &ArmScript) -> usize {
    use urs_arm::{ArmConfig, Joints};
    use urs_protocol::{ArmCommand, ArmState, ArmStatus, Key};

    let rec = Recording::open(src).unwrap();
    let is_arm = |m: &urs_recording::RecordedMessage| m.topic.contains("/arm/");
    let templates: Vec<ArmCommand> = rec
        .decoded()
        .filter_map(|(_, d)| match d {
            Ok((_, Inbound::ArmCommand(c))) => Some(c),
            _ => None,
        })
        .collect();
    let (cell, arm) = ("demo", templates[0].arm.clone());
    let planner = ArmConfig {
        cell: cell.into(),
        arm: arm.clone(),
        ..ArmConfig::default()
    }
    .planner()
    .unwrap();
    let command_key = Key::ArmCommand {
        cell: cell.into(),
        arm: arm.clone(),
    }
    .to_string();
    let status_key = Key::ArmStatus {
        cell: cell.into(),
        arm: arm.clone(),
    }
    .to_string();
    let status = |c: &ArmCommand, state, joints: Joints| ArmStatus {
        session: c.session.clone(),
        arm: c.arm.clone(),
        seq: c.seq,
        object: c.object,
        state,
        sim_time_ms: 0,
        detail: String::new(),
        joints,
    };
    let mut at = match script {
        ArmScript::AwayFromHome => *templates.last().unwrap().joints.last().unwrap(),
        ArmScript::InterruptedAt(_) => planner.home(),
    };
    let mut out: Vec<(String, Vec<u8>)> = Vec::new();
    let mut sent = 0;
    for t in &templates {
        let mut send = |from: Joints, out: &mut Vec<(String, Vec<u8>)>| {
            let m = planner.plan(&t.pick, &t.place, &from).unwrap();
            let c = ArmCommand {
                joints: m.joint_targets(),
                motion_ms: m.duration_ms(),
                ..t.clone()
            };
            out.push((command_key.clone(), encode(&c).unwrap()));
            out.push((
                status_key.clone(),
                encode(&status(&c, ArmState::Started, from)).unwrap(),
            ));
            sent += 1;
            c
        };
        let mut c = send(at, &mut out);
        if matches!(script, ArmScript::InterruptedAt(s) if *s == t.seq) {
            let halted = c.joints[0];
            out.push((
                status_key.clone(),
                encode(&status(&c, ArmState::Failed, halted)).unwrap(),
            ));
            c = send(halted, &mut out);
        }
        at = *c.joints.last().unwrap();
        out.push((
            status_key.clone(),
            encode(&status(&c, ArmState::Done, at)).unwrap(),
        ));
    }
    let last = templates.last().unwrap();
    out.push((
        status_key.clone(),
        encode(&status(last, ArmState::SessionComplete, at)).unwrap(),
    ));
    let metadata = rec.metadata.get("urs").cloned().unwrap_or_default();
    let mut sink = McapSink::create(dst, metadata).unwrap();
    let mut script_out = Some(out);
    for m in &rec.messages {
        if m.is_urs() && is_arm(m) {
            // The whole script where the first arm message was.
            for (i, (key, bytes)) in script_out.take().into_iter().flatten().enumerate() {
                let t = m.log_time_ns + i as u64;
                sink.write(&key, &bytes, t, t).unwrap();
            }
            continue;
        }
        sink.write_message(m).unwrap();
    }
    sink.finish().unwrap();
    sent
}

/// Copies `src`, passing every message through `keep` (false: left out) and `edit`.
fn filtered_copy(
    src: &Path,
    dst: &Path,
    mut keep: impl FnMut(&urs_recording::RecordedMessage) -> bool,
) {
    let rec = Recording::open(src).unwrap();
    let metadata = rec.metadata.get("urs").cloned().unwrap_or_default();
    let mut sink = McapSink::create(dst, metadata).unwrap();
    for m in rec.messages.iter().filter(|m| keep(m)) {
        sink.write_message(m).unwrap();
    }
    sink.finish().unwrap();
}

fn verify_cli(files: &[&Path], extra: &[&str]) -> Option<i32> {
    let opts = model_options().unwrap();
    Command::new(urs_bin())
        .arg("verify")
        .args(files)
        .args(extra)
        .arg("--model-dir")
        .arg(opts.model_dir.unwrap())
        .arg("--ort-lib")
        .arg(opts.ort_lib.unwrap())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap()
        .code()
}

/// What a shift's recordings hold: a session that starts where the previous one left the arm, a
/// command re-planned after an interruption, commands lost in transit, a session across two
/// files; verify tells each apart from a real divergence.
#[test]
fn verify_knows_what_a_shift_records() {
    let original = workspace_root().join("recordings/single-view.mcap");
    let Some(mut emb) = embedder_for(&Recording::open(&original).unwrap()) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let verify = |path: &Path, emb: &mut Embedder| {
        urs_replay::verify(&Recording::open(path).unwrap(), emb, &Default::default()).unwrap()
    };

    // The first command starts away from home: planned from where the arm was.
    let away = dir.path().join("away.mcap");
    assert_eq!(
        with_arm_script(&original, &away, &ArmScript::AwayFromHome),
        28
    );
    let v = verify(&away, &mut emb);
    assert!(v.identical(), "{:?}", v.sessions);
    assert_eq!(v.sessions[0].commands_compared, 28);

    // A command failed mid-motion and sent again, re-planned from where the arm halted.
    let again = dir.path().join("again.mcap");
    assert_eq!(
        with_arm_script(&original, &again, &ArmScript::InterruptedAt(5)),
        29
    );
    let v = verify(&again, &mut emb);
    assert!(v.identical(), "{:?}", v.sessions);
    assert_eq!(
        (v.sessions[0].commands_compared, v.commands_replanned()),
        (29, 1)
    );

    // Two commands lost in transit: incomplete, not diverged.
    let lossy = dir.path().join("lossy.mcap");
    let mut n = 0;
    filtered_copy(&original, &lossy, |m| {
        if m.schema.as_deref() == Some("urs.ArmCommand") {
            n += 1;
            return n != 4 && n != 9;
        }
        true
    });
    let v = verify(&lossy, &mut emb);
    assert_eq!(
        v.outcome(),
        urs_replay::Outcome::Incomplete,
        "{:?}",
        v.sessions
    );
    assert_eq!(
        v.sessions[0].incomplete,
        vec!["26 of 28 commands recorded (missing seq 3, 8)".to_string()]
    );
    assert_eq!(v.sessions[0].commands_compared, 26);

    // An edited command still diverges.
    let edited = dir.path().join("edited.mcap");
    let rec = Recording::open(&original).unwrap();
    let mut sink = McapSink::create(&edited, Default::default()).unwrap();
    for m in &rec.messages {
        let mut m = m.clone();
        if let Ok((_, Inbound::ArmCommand(mut c))) = m.decode() {
            if c.seq == 7 {
                c.motion_ms += 1;
                m.data = encode(&c).unwrap();
            }
        }
        sink.write_message(&m).unwrap();
    }
    sink.finish().unwrap();
    let v = verify(&edited, &mut emb);
    assert!(v.diverged());
    assert!(
        v.sessions[0]
            .divergences
            .iter()
            .all(|d| d.starts_with("arm command 7: recorded joints/motion")),
        "{:?}",
        v.sessions[0].divergences
    );

    // A session across two files (a rotation at its decision): the second alone is incomplete,
    // both together are identical.
    let (first, second) = (dir.path().join("part0.mcap"), dir.path().join("part1.mcap"));
    let cut = rec
        .messages
        .iter()
        .position(|m| m.schema.as_deref() == Some("urs.Decision"))
        .unwrap();
    let mut i = 0;
    filtered_copy(&original, &first, |_| {
        i += 1;
        i <= cut
    });
    let mut i = 0;
    filtered_copy(&original, &second, |_| {
        i += 1;
        i > cut
    });
    let v = verify(&second, &mut emb);
    assert_eq!(
        v.outcome(),
        urs_replay::Outcome::Incomplete,
        "{:?}",
        v.sessions
    );
    let parts = [
        Recording::open(&first).unwrap(),
        Recording::open(&second).unwrap(),
    ];
    assert_eq!(urs_replay::joinable(&parts[0], &parts[1]), None);
    let v = urs_replay::verify_joined(&parts, &mut emb, &Default::default()).unwrap();
    assert!(v.identical(), "{:?}", v.sessions);
    assert_eq!(v.sessions[0].commands_compared, 28);

    // The exit codes: 0 identical, 1 diverged, 3 incomplete (0 when allowed); the files of a
    // shift given together are one stream.
    assert_eq!(verify_cli(&[&again], &[]), Some(0));
    assert_eq!(verify_cli(&[&edited], &[]), Some(1));
    assert_eq!(verify_cli(&[&lossy], &[]), Some(3));
    assert_eq!(verify_cli(&[&lossy], &["--allow-incomplete"]), Some(0));
    assert_eq!(verify_cli(&[&second, &first], &[]), Some(0));
    assert_eq!(verify_cli(&[&first, &second], &["--separately"]), Some(3));
}

/// A frame whose bytes come again is embedded once (the soak re-sorts the same sample), and the
/// features recorded for it are still compared, each against the fresh ones.
#[test]
fn a_repeated_frame_is_embedded_once_and_its_features_still_compared() {
    use urs_protocol::{Features, Frame};
    let original = workspace_root().join("recordings/single-view.mcap");
    let Some(mut emb) = embedder_for(&Recording::open(&original).unwrap()) else {
        return;
    };
    let rec = Recording::open(&original).unwrap();
    // Object 0's message of a kind, decoded.
    fn of_object_0<T: urs_protocol::Message>(
        rec: &Recording,
        schema: &str,
        object: impl Fn(&T) -> u32,
    ) -> T {
        rec.messages
            .iter()
            .filter(|m| m.schema.as_deref() == Some(schema))
            .map(|m| decode::<T>(&m.data).unwrap())
            .find(|m| object(m) == 0)
            .unwrap()
    }
    let first_frame: Frame = of_object_0(&rec, "urs.Frame", |f: &Frame| f.object);
    let first_features: Features = of_object_0(&rec, "urs.Features", |f: &Features| f.object);
    // Object 27 (in a later batch than object 0) shows object 0's image, and its features are
    // object 0's, plus `shift` on one value.
    let copy_with = |dst: &Path, shift: f32| {
        let metadata = rec.metadata.get("urs").cloned().unwrap_or_default();
        let mut sink = McapSink::create(dst, metadata).unwrap();
        for m in &rec.messages {
            let mut m = m.clone();
            match m.schema.as_deref() {
                Some("urs.Frame") => {
                    let mut f: Frame = decode(&m.data).unwrap();
                    if f.object == 27 {
                        f.data = first_frame.data.clone();
                        f.encoding = first_frame.encoding;
                        f.roi = first_frame.roi;
                        m.data = encode(&f).unwrap();
                    }
                }
                Some("urs.Features") => {
                    let mut f: Features = decode(&m.data).unwrap();
                    if f.object == 27 {
                        f.values = first_features.values.clone();
                        f.values[3] += shift;
                        m.data = encode(&f).unwrap();
                    }
                }
                _ => {}
            }
            sink.write_message(&m).unwrap();
        }
        sink.finish().unwrap();
    };
    let dir = tempfile::tempdir().unwrap();
    let verify = |path: &Path, emb: &mut Embedder, frame_cache: usize| {
        let opts = urs_replay::VerifyOptions {
            frame_cache,
            ..Default::default()
        };
        urs_replay::verify(&Recording::open(path).unwrap(), emb, &opts).unwrap()
    };
    let feature_divergences = |v: &urs_replay::Verdict| -> Vec<String> {
        v.sessions[0]
            .divergences
            .iter()
            .filter(|d| d.starts_with("features"))
            .cloned()
            .collect()
    };

    let same = dir.path().join("same.mcap");
    copy_with(&same, 0.0);
    let v = verify(&same, &mut emb, urs_replay::cache::DEFAULT_FRAME_CACHE);
    assert_eq!((v.sessions[0].frames, v.sessions[0].frames_cached), (28, 1));
    assert!(feature_divergences(&v).is_empty(), "{:?}", v.sessions);
    assert_eq!(v.sessions[0].max_feature_diff, 0.0);

    let shifted = dir.path().join("shifted.mcap");
    copy_with(&shifted, 0.01);
    for cache in [urs_replay::cache::DEFAULT_FRAME_CACHE, 0] {
        let v = verify(&shifted, &mut emb, cache);
        assert_eq!(v.sessions[0].frames_cached, usize::from(cache > 0));
        assert_eq!(
            feature_divergences(&v).len(),
            1,
            "cache {cache}: {:?}",
            v.sessions
        );
        assert!(feature_divergences(&v)[0].starts_with("features 27/0: max abs difference"));
    }
}
