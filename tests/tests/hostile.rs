//! Bad input against running nodes: each piece is refused with a clear error and a counter, and
//! the real session running beside it still completes correctly.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use urs::args::camera::CameraArgs;
use urs::cell::{args_from, load_workers, CellOptions, LocalCell, Observed, Observer};
use urs_bus::{publish, publish_bytes, Clock, Counters, SystemClock};
use urs_camera_edge::CameraConfig;
use urs_protocol::{encode, Decision, ErrorCode, Features, Key, Pose, SessionManifest};
use urs_tests::messages::{self, table_pose as pose};
use urs_tests::{model_options, sample_dir};

const CELL: &str = "hostile";

fn manifest(session: &str, poses: &[Pose], views: u32, bins: u32) -> SessionManifest {
    messages::manifest(CELL, session, "test", poses, views, bins)
}

fn features(session: &str, object: u32, values: Vec<f32>) -> Features {
    Features {
        session: session.into(),
        object,
        view: 0,
        model_id: "test".into(),
        model_sha256: "00".into(),
        dim: values.len() as u32,
        values,
        worker: "intruder".into(),
        capture_ns: 0,
        compute_us: 0,
    }
}

fn decision(session: &str, objects: &[u32], bins: u32) -> Decision {
    messages::decision(
        CELL,
        session,
        3,
        bins,
        "00",
        objects.iter().map(|&o| (o, 0)),
    )
}

fn camera_args(session: &str, extra: &[&str]) -> CameraConfig {
    let source = sample_dir().display().to_string();
    let mut argv = vec![
        "--cell",
        CELL,
        "--session",
        session,
        "--source",
        &source,
        "--require",
        "consensus,arm-bridge,observer",
    ];
    argv.extend_from_slice(extra);
    args_from::<CameraArgs>(&argv)
        .unwrap()
        .into_config()
        .unwrap()
}

fn feature_key(session: &str, object: u32, view: u32) -> Key {
    Key::Features {
        cell: CELL.into(),
        session: session.into(),
        worker: Some("intruder".into()),
        object,
        view,
    }
}

/// What camera-edge says when it takes the intruder's answer for a view (the intruder plays
/// camera-edge for the sessions it makes up).
async fn accept(bus: &urs_bus::zenoh::Session, session: &str, object: u32, view: u32) {
    let key = Key::Accepted {
        cell: CELL.into(),
        session: session.into(),
        object,
        view,
    };
    send(
        bus,
        &key,
        &messages::accepted(session, object, view, "intruder"),
    )
    .await;
}

fn decision_key(session: &str) -> Key {
    Key::Decision {
        cell: CELL.into(),
        session: session.into(),
    }
}

fn manifest_key(session: &str) -> Key {
    Key::Manifest {
        cell: CELL.into(),
        session: session.into(),
    }
}

/// Publishes as the intruder does: the bus accepts it, the receivers must refuse it.
async fn send<M: urs_protocol::Message>(bus: &urs_bus::zenoh::Session, key: &Key, message: &M) {
    publish(bus, key, message)
        .await
        .unwrap_or_else(|e| panic!("publish on {key}: {e}"));
}

async fn finish(o: Observer) -> Observed {
    tokio::time::timeout(Duration::from_secs(90), o.finish())
        .await
        .expect("observer timed out")
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_input_is_refused_and_counted_while_the_session_completes() {
    let Some(model) = model_options() else { return };
    let workers = load_workers(CELL, 1, &model).unwrap();
    let local = LocalCell::start(
        CellOptions {
            cell: CELL.into(),
            recording: None,
            metadata: BTreeMap::new(),
            consensus_argv: vec![
                "--orphan-timeout-ms".into(),
                "1000".into(),
                // Long enough for the real sessions on a loaded machine (the main one's 112 frames
                // take about 2.5 s on one worker here); the reach session ends on it.
                "--session-timeout-ms".into(),
                "8000".into(),
                // Sessions of 1, 2 and 7 bins side by side, each on its own: with the bin memory
                // on, a cell's bins keep one number (tests/tests/shift.rs).
                "--bin-memory".into(),
                "off".into(),
            ],
            arm_argv: vec!["--manifest-wait-ms".into(), "1000".into()],
        },
        workers,
    )
    .await
    .unwrap();
    let bad = local.peer().await.unwrap();
    let clock: Arc<dyn Clock> = Arc::new(SystemClock);
    urs_bus::wait_for_roles(
        &bad,
        CELL,
        &["consensus".into(), "arm-bridge".into()],
        Duration::from_secs(20),
    )
    .await
    .unwrap();

    // The real session, and a second real one whose frame 0/1 is a truncated JPEG.
    let main_args = camera_args("main", &[]);
    let main = urs_camera_edge::prepare_from_config(&main_args, &clock).unwrap();
    let corrupt_args = camera_args("corrupt", &["--views", "2", "--bins", "2"]);
    let mut corrupt = urs_camera_edge::prepare_from_config(&corrupt_args, &clock).unwrap();
    {
        let objects: Vec<_> = corrupt.manifest.objects.drain(4..).collect();
        corrupt.frames.retain(|v, _| v.object < 4);
        drop(objects);
        let f = corrupt
            .frames
            .get_mut(&urs_protocol::ViewRef { object: 0, view: 1 })
            .unwrap();
        f.data.truncate(f.data.len() / 2);
    }
    let observe = |sid: &'static str| {
        let local = &local;
        async move {
            Observer::start(local.peer().await.unwrap(), CELL, sid, false, 0)
                .await
                .unwrap()
        }
    };
    let obs_main = observe("main").await;
    let obs_corrupt = observe("corrupt").await;
    let obs_reach = observe("reach").await;
    let obs_phantom = observe("phantom").await;
    let obs_dims = observe("dims").await;

    // Malformed bytes on every kind of key.
    let good = encode(&features("ghost", 0, vec![1.0; 8])).unwrap();
    let mut other_version = good.clone();
    other_version[3] = 99;
    let mut oversized = good[..5].to_vec();
    oversized.resize(2 * 1024 * 1024, 0);
    let mut nan = good.clone();
    let at = nan
        .windows(4)
        .rposition(|w| w == 1.0f32.to_le_bytes())
        .unwrap();
    nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let fkey = |s: &str, o: u32| {
        Key::Features {
            cell: CELL.into(),
            session: s.into(),
            worker: Some("intruder".into()),
            object: o,
            view: 0,
        }
        .to_string()
    };
    for bytes in [
        good[..good.len() - 3].to_vec(),
        other_version,
        oversized,
        nan,
    ] {
        publish_bytes(&bad, &fkey("ghost", 0), bytes).await.unwrap();
    }
    let frame_key = Key::Frame {
        cell: CELL.into(),
        session: "junk".into(),
        worker: "worker-0".into(),
        object: 0,
        view: 0,
    }
    .to_string();
    publish_bytes(&bad, &frame_key, b"URS\x01\x02\xff\xff".to_vec())
        .await
        .unwrap();
    let mkey = Key::Manifest {
        cell: CELL.into(),
        session: "junk".into(),
    }
    .to_string();
    publish_bytes(&bad, &mkey, b"not a manifest".to_vec())
        .await
        .unwrap();
    // Features of a session that never gets a manifest.
    send(
        &bad,
        &feature_key("ghost", 0, 0),
        &features("ghost", 0, vec![1.0; 8]),
    )
    .await;
    // A decision for a session nobody announced.
    send(&bad, &decision_key("ghost2"), &decision("ghost2", &[0], 1)).await;

    // A session with an object out of the arm's reach (and whose features never come). Its
    // timeout error can come while the real sessions still run: listen for it from the start.
    let reach_key = Key::SessionError {
        cell: CELL.into(),
        session: "reach".into(),
    }
    .to_string();
    let errs = bad.declare_subscriber(&reach_key).await.unwrap();
    let reach = manifest(
        "reach",
        &[pose(0.4, 0.0), pose(0.5, 0.1), pose(2.0, 0.0)],
        1,
        1,
    );
    send(&bad, &manifest_key("reach"), &reach).await;
    // A session whose decision names an object that does not exist.
    let phantom = manifest("phantom", &[pose(0.4, 0.0), pose(0.5, 0.0)], 1, 1);
    send(&bad, &manifest_key("phantom"), &phantom).await;
    // A session fed a feature vector of the wrong size between two good ones.
    let dims = manifest("dims", &[pose(0.4, 0.0), pose(0.5, 0.0)], 1, 1);
    send(&bad, &manifest_key("dims"), &dims).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    send(
        &bad,
        &decision_key("reach"),
        &decision("reach", &[0, 1, 2], 1),
    )
    .await;
    send(
        &bad,
        &decision_key("phantom"),
        &decision("phantom", &[0, 7], 1),
    )
    .await;
    send(
        &bad,
        &feature_key("dims", 0, 0),
        &features("dims", 0, vec![1.0; 8]),
    )
    .await;
    send(
        &bad,
        &feature_key("dims", 1, 0),
        &features("dims", 1, vec![1.0; 9]),
    )
    .await;
    send(
        &bad,
        &feature_key("dims", 1, 0),
        &features("dims", 1, vec![2.0; 8]),
    )
    .await;
    accept(&bad, "dims", 0, 0).await;
    accept(&bad, "dims", 1, 0).await;

    // Meanwhile the real sessions run.
    let camera = local.peer().await.unwrap();
    let cam_counters = Counters::default();
    urs_camera_edge::run_session(&camera, &corrupt, &corrupt_args, &cam_counters)
        .await
        .unwrap();
    urs_camera_edge::run_session(&camera, &main, &main_args, &cam_counters)
        .await
        .unwrap();

    let seen_main = finish(obs_main).await;
    let (_, main_decision) = seen_main
        .decision
        .clone()
        .unwrap_or_else(|| panic!("main not decided: {:?}", seen_main.error));
    assert_eq!(
        seen_main.done.len(),
        28,
        "every object of the real session picked"
    );
    let labels: Vec<String> = main
        .manifest
        .objects
        .iter()
        .map(|o| o.label.clone().unwrap())
        .collect();
    let mut names = labels.clone();
    names.sort();
    names.dedup();
    let truth: Vec<usize> = labels
        .iter()
        .map(|l| names.iter().position(|n| n == l).unwrap())
        .collect();
    let pred: Vec<usize> = main_decision
        .assignments
        .iter()
        .map(|a| a.bin as usize)
        .collect();
    let nmi = urs_cluster::nmi(&truth, &pred).unwrap();
    assert!(nmi >= 0.85, "NMI {nmi}");

    let seen_corrupt = finish(obs_corrupt).await;
    let (_, d) = seen_corrupt
        .decision
        .expect("decided without the corrupt view");
    assert_eq!(d.features_used, 7);
    assert_eq!(seen_corrupt.done.len(), 4);

    let seen_reach = finish(obs_reach).await;
    assert_eq!(seen_reach.done.len(), 2);
    assert!(
        seen_reach.rejected.contains(&2),
        "the far object is refused"
    );

    let seen_phantom = finish(obs_phantom).await;
    let err = seen_phantom.error.expect("phantom decision refused");
    assert_eq!(err.code, ErrorCode::ArmFailed);
    assert!(err.reason.contains("object 7"), "{}", err.reason);
    assert!(seen_phantom.commands.is_empty(), "the arm did not move");

    let seen_dims = finish(obs_dims).await;
    assert!(
        seen_dims.decision.is_some(),
        "decided from the two good vectors"
    );

    // Replays of finished work change nothing.
    send(&bad, &decision_key("main"), &main_decision).await;
    let f = features("main", 0, vec![1.0; 1280]);
    send(&bad, &feature_key("main", 0, 0), &f).await;

    // The reach session's features never come: consensus gives up on it with a recorded error.
    // (The arm-bridge's refusal of the far pick travels on the same key.)
    let timeout = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            let s = errs.recv_async().await.unwrap();
            let e: urs_protocol::SessionError =
                urs_protocol::decode(&s.payload().to_bytes()).unwrap();
            if e.code == ErrorCode::Timeout {
                break e;
            }
        }
    })
    .await
    .expect("a Timeout error for the reach session");
    assert_eq!(timeout.missing.len(), 3);

    tokio::time::sleep(Duration::from_millis(1500)).await;
    let c = local.counter_snapshot();
    let get = |node: &str, name: &str| c.get(node).and_then(|m| m.get(name)).copied().unwrap_or(0);
    assert_eq!(get("worker-0", "frames_malformed"), 1);
    assert_eq!(get("worker-0", "frames_rejected"), 1, "the truncated JPEG");
    assert_eq!(cam_counters.get("frames_rejected_by_worker"), 1);
    assert!(get("consensus", "messages_malformed") >= 5, "{c:?}");
    assert_eq!(get("consensus", "features_wrong_dim"), 1);
    assert_eq!(get("consensus", "features_unknown_session"), 1);
    assert!(get("consensus", "messages_after_decision") >= 1);
    assert_eq!(get("arm-bridge", "decisions_unknown_session"), 1);
    assert_eq!(get("arm-bridge", "decisions_invalid"), 1);
    assert_eq!(get("arm-bridge", "commands_rejected"), 1);
    assert_eq!(get("arm-bridge", "decisions_duplicate"), 1);
    assert!(get("arm-bridge", "messages_malformed") >= 1);
    // Exactly once: main 28, corrupt 4, reach 2 (of 3), dims 2; the duplicate decision moved nothing.
    assert_eq!(get("arm-bridge", "commands_executed"), 36);
    local.stop().await.unwrap();
}

/// A frame that reaches its worker damaged is asked for again from camera-edge's buffer of the
/// running session, and the session completes from the good copy: no rejection, no lost view.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_frame_damaged_on_the_way_is_sent_again_from_the_buffer() {
    const CELL: &str = "refetch";
    // A synthetic worker that takes 250 ms a frame and 2 frames at a time keeps the session open
    // for a few seconds, so the damaged copy is handled while camera-edge still runs the session.
    let model = urs::cell::ModelOptions {
        extra: [
            "--backend",
            "synthetic",
            "--hold-ms",
            "250",
            "--synthetic-dim",
            "16",
            "--capacity",
            "2",
        ]
        .map(String::from)
        .to_vec(),
        ..Default::default()
    };
    let workers = load_workers(CELL, 1, &model).unwrap();
    let local = LocalCell::start(
        CellOptions {
            cell: CELL.into(),
            ..CellOptions::default()
        },
        workers,
    )
    .await
    .unwrap();
    let source = sample_dir().display().to_string();
    let args = args_from::<CameraArgs>(&[
        "--cell",
        CELL,
        "--session",
        "damaged",
        "--source",
        &source,
        "--views",
        "1",
        "--bins",
        "2",
        "--require",
        "consensus,arm-bridge,observer",
    ])
    .unwrap()
    .into_config()
    .unwrap();
    let clock: Arc<dyn Clock> = Arc::new(SystemClock);
    let mut prepared = urs_camera_edge::prepare_from_config(&args, &clock).unwrap();
    prepared.manifest.objects.truncate(8);
    prepared.frames.retain(|v, _| v.object < 8);
    let last = *prepared.frames.keys().last().unwrap();

    let bad = local.peer().await.unwrap();
    let frames = bad
        .declare_subscriber(format!("urs/{CELL}/session/damaged/frame/*/*/*"))
        .await
        .unwrap();
    let observer = Observer::start(local.peer().await.unwrap(), CELL, "damaged", false, 0)
        .await
        .unwrap();
    let camera = local.peer().await.unwrap();
    let counters = Counters::default();
    let run = {
        let counters = counters.clone();
        tokio::spawn(async move {
            urs_camera_edge::run_session(&camera, &prepared, &args, &counters).await
        })
    };
    // As soon as the first frame is out, the worker receives a damaged copy of the last one.
    let first = tokio::time::timeout(Duration::from_secs(30), frames.recv_async())
        .await
        .unwrap()
        .unwrap();
    let first = Key::parse(first.key_expr().as_str()).unwrap();
    let Key::Frame { worker, .. } = first else {
        panic!("not a frame key: {first:?}")
    };
    let damaged_key = Key::Frame {
        cell: CELL.into(),
        session: "damaged".into(),
        worker,
        object: last.object,
        view: last.view,
    };
    publish_bytes(
        &bad,
        &damaged_key.to_string(),
        b"URS\x02\x03\x00\x01".to_vec(),
    )
    .await
    .unwrap();

    let report = tokio::time::timeout(Duration::from_secs(60), run)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let seen = finish(observer).await;
    let Some((_, decision)) = seen.decision else {
        panic!("not decided: {report:?}")
    };
    assert_eq!(decision.features_used, 8, "no view lost");
    assert!(report.rejected.is_empty(), "{report:?}");
    assert_eq!(report.frames_resent, 1, "{report:?}");
    assert_eq!(counters.get("frames_resent_on_request"), 1);
    assert_eq!(counters.get("frames_rejected_by_worker"), 0);
    let c = local.counter_snapshot();
    let get = |name: &str| {
        c.get("worker-0")
            .and_then(|m| m.get(name))
            .copied()
            .unwrap_or(0)
    };
    assert_eq!(get("frames_malformed"), 1, "{c:?}");
    assert_eq!(get("frames_refetched"), 1, "{c:?}");
    assert_eq!(get("frames_rejected"), 0, "{c:?}");
    local.stop().await.unwrap();
}
