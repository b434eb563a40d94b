//! The consensus node on a real (in-process, loopback) Zenoh bus: a heavy decision runs beside
//! the event loop, decided sessions are served, a stop is prompt, a reused session id is refused
//! at once (and still after a restart on the same state), a session over the limits up front,
//! and the bin memory forgets what the arm did not place.

use std::time::{Duration, Instant};

use urs_bus::zenoh::query::{ConsolidationMode, QueryTarget};
use urs_bus::{publish, BusConfig, Counters};
use urs_consensus::{counters, ConsensusConfig};
use urs_decide::refused_reuse;
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, ArmState, ArmStatus, ClusteringSpec, Features, Inbound, Key, MemoryCause, Method,
    ObjectSpec, Pose, SessionManifest, ABANDONED_PREFIX,
};

const CELL: &str = "node-test";

fn manifest(session: &str, objects: u32, views: u32, partitions: u32) -> SessionManifest {
    SessionManifest {
        session: session.into(),
        cell: CELL.into(),
        created_ns: 1,
        source: "test".into(),
        bins: 2,
        seed: 1,
        clustering: ClusteringSpec {
            method: if views > 1 {
                Method::Mvec
            } else {
                Method::SingleView
            },
            partitions,
            ..ClusteringSpec::default()
        },
        objects: (0..objects)
            .map(|id| ObjectSpec {
                id,
                views,
                pose: Pose::default(),
                label: None,
            })
            .collect(),
        feature_space: None,
    }
}

async fn publish_session(hub: &urs_bus::zenoh::Session, m: &SessionManifest) {
    let key = Key::Manifest {
        cell: CELL.into(),
        session: m.session.clone(),
    };
    publish(hub, &key, m).await.expect("manifest published");
    for o in &m.objects {
        for view in 0..o.views {
            let x = (o.id % 2) as f32 * 10.0 + (o.id as f32 * 0.37 + view as f32 * 0.11).sin();
            let f = Features {
                session: m.session.clone(),
                object: o.id,
                view,
                model_id: "m".into(),
                model_sha256: "ab".into(),
                dim: 4,
                values: vec![x, x.cos(), (o.id as f32).sin(), view as f32],
                worker: "w0".into(),
                capture_ns: 0,
                compute_us: 0,
            };
            let key = Key::Features {
                cell: CELL.into(),
                session: m.session.clone(),
                worker: Some(f.worker.clone()),
                object: o.id,
                view,
            };
            publish(hub, &key, &f).await.expect("features published");
            // Camera-edge's acceptance of w0's answer: what makes consensus use it.
            let key = Key::Accepted {
                cell: CELL.into(),
                session: m.session.clone(),
                object: o.id,
                view,
            };
            let a = urs_protocol::ViewAccepted {
                session: m.session.clone(),
                object: o.id,
                view,
                worker: f.worker.clone(),
                rejected: false,
            };
            publish(hub, &key, &a).await.expect("acceptance published");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_heavy_session_does_not_hold_up_a_light_one_and_a_stop_is_prompt() {
    let port = urs_bus::free_loopback_port().unwrap();
    let hub = urs_bus::open(&BusConfig::loopback_hub(port)).await.unwrap();
    let node = urs_bus::open(&BusConfig::loopback_peer(port))
        .await
        .unwrap();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let counters = Counters::default();
    let config = ConsensusConfig {
        cell: CELL.into(),
        requery_ms: 0,
        // The heavy session is over the default work limit on purpose.
        max_mvec_pairs: u64::MAX,
        ..ConsensusConfig::default()
    };
    let task = tokio::spawn(urs_consensus::run(node, config, counters.clone(), shutdown));
    urs_bus::wait_for_roles(
        &hub,
        CELL,
        &["consensus".to_string()],
        Duration::from_secs(20),
    )
    .await
    .unwrap();
    let decisions = hub
        .declare_subscriber(select::decisions(CELL))
        .await
        .unwrap();

    // Many seconds of MVEC, then two sessions of four objects. One publisher's messages arrive in
    // order, so when the first light session is decided the heavy one is complete and deciding.
    publish_session(&hub, &manifest("heavy", 400, 2, 30_000)).await;
    for light in ["light", "light2"] {
        publish_session(&hub, &manifest(light, 4, 1, 1)).await;
        let sample = tokio::time::timeout(Duration::from_secs(20), decisions.recv_async())
            .await
            .expect("a light session is decided while the heavy one runs")
            .unwrap();
        let (_, message) =
            decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes()).unwrap();
        let Inbound::Decision(decision) = message else {
            panic!("a decision: {message:?}");
        };
        assert_eq!(decision.session, light);
    }
    assert_eq!(counters.get(counters::DECIDED), 2);
    assert_eq!(counters.get(counters::FAILED), 0);
    assert_eq!(counters.get(counters::MALFORMED), 0);

    // The decided session is served: manifest and decision, on a get of its keys.
    let replies = hub
        .get(select::session_state(CELL, "light"))
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let mut kinds = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let sample = reply.result().unwrap();
        let (_, message) =
            decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes()).unwrap();
        kinds.push(message.kind());
    }
    kinds.sort();
    let mut want = vec![
        urs_protocol::MessageKind::Decision,
        urs_protocol::MessageKind::Manifest,
    ];
    want.sort();
    assert_eq!(kinds, want);

    // An error published for a decided session afterwards (camera-edge gave up on it) is served
    // with it from then on; a reuse refusal (it fails nothing) is not.
    let error = |sid: &str, reason: String| urs_protocol::SessionError {
        session: sid.into(),
        cell: CELL.into(),
        stage: if reason.starts_with(urs_protocol::REUSED_ID_PREFIX) {
            "consensus".into()
        } else {
            "camera-edge".into()
        },
        code: if reason.starts_with(urs_protocol::REUSED_ID_PREFIX) {
            urs_protocol::ErrorCode::InvalidInput
        } else {
            urs_protocol::ErrorCode::Timeout
        },
        reason,
        missing: Vec::new(),
    };
    for (sid, reason) in [
        (
            "light2",
            format!("{}7 (source x): taken", urs_protocol::REUSED_ID_PREFIX),
        ),
        (
            "light",
            "no progress from the arm-bridge within 10 ms".to_string(),
        ),
    ] {
        let key = urs_protocol::Key::SessionError {
            cell: CELL.into(),
            session: sid.into(),
        };
        urs_bus::publish(&hub, &key, &error(sid, reason))
            .await
            .unwrap();
    }
    let served_errors = |sid: &'static str| {
        let hub = hub.clone();
        async move {
            let replies = hub
                .get(select::session_state(CELL, sid))
                .target(QueryTarget::All)
                .consolidation(ConsolidationMode::None)
                .timeout(Duration::from_secs(2))
                .await
                .unwrap();
            let mut errors = Vec::new();
            while let Ok(reply) = replies.recv_async().await {
                let sample = reply.result().unwrap();
                if let (_, Inbound::SessionError(e)) =
                    decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes()).unwrap()
                {
                    errors.push(e);
                }
            }
            errors
        }
    };
    let deadline = Instant::now() + Duration::from_secs(10);
    while counters.get(counters::ERRORS_SERVED) < 1 {
        assert!(Instant::now() < deadline, "the error was not kept");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let served = served_errors("light").await;
    assert_eq!(served.len(), 1, "{served:?}");
    assert!(served[0].reason.contains("no progress"));
    assert!(served_errors("light2").await.is_empty());
    assert_eq!(counters.get(counters::ERRORS_SERVED), 1);

    let asked = Instant::now();
    trigger.trigger();
    tokio::time::timeout(Duration::from_secs(5), task)
        .await
        .expect("consensus stops while the heavy decision runs")
        .unwrap()
        .unwrap();
    assert!(asked.elapsed() < Duration::from_secs(5));
    assert_eq!(
        counters.get(counters::DECIDED),
        2,
        "the heavy one was cancelled"
    );
}

async fn publish_manifest(hub: &urs_bus::zenoh::Session, m: &SessionManifest) {
    let key = Key::Manifest {
        cell: CELL.into(),
        session: m.session.clone(),
    };
    publish(hub, &key, m).await.expect("manifest published");
}

/// The next session error on `errors` within `wait`, decoded.
async fn next_error(
    errors: &urs_bus::zenoh::pubsub::Subscriber<
        urs_bus::zenoh::handlers::FifoChannelHandler<urs_bus::zenoh::sample::Sample>,
    >,
    wait: Duration,
) -> Option<urs_protocol::SessionError> {
    let sample = tokio::time::timeout(wait, errors.recv_async())
        .await
        .ok()?
        .ok()?;
    let (_, message) = decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes())
        .expect("a session error decodes");
    let Inbound::SessionError(error) = message else {
        panic!("a session error: {message:?}");
    };
    Some(error)
}

/// The test cell's consensus, its state saved in `dir`.
fn saving_to(dir: &std::path::Path) -> ConsensusConfig {
    ConsensusConfig {
        cell: CELL.into(),
        requery_ms: 0,
        state_dir: Some(dir.to_path_buf()),
        ..ConsensusConfig::default()
    }
}

/// A consensus node on the loopback bus of `port`, running `config`; returns once the hub sees it.
async fn start(
    hub: &urs_bus::zenoh::Session,
    port: u16,
    config: ConsensusConfig,
) -> (
    urs_bus::ShutdownTrigger,
    tokio::task::JoinHandle<Result<(), urs_consensus::ConsensusError>>,
    Counters,
) {
    let node = urs_bus::open(&BusConfig::loopback_peer(port))
        .await
        .expect("the node's session");
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let counters = Counters::default();
    let task = tokio::spawn(urs_consensus::run(node, config, counters.clone(), shutdown));
    urs_bus::wait_for_roles(
        hub,
        CELL,
        &["consensus".to_string()],
        Duration::from_secs(20),
    )
    .await
    .expect("consensus announced");
    (trigger, task, counters)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reused_id_is_refused_at_once_on_the_bus_and_still_after_a_restart() {
    let port = urs_bus::free_loopback_port().unwrap();
    let hub = urs_bus::open(&BusConfig::loopback_hub(port)).await.unwrap();
    let state = tempfile::tempdir().unwrap();
    let config = saving_to(state.path());
    let decisions = hub
        .declare_subscriber(select::decisions(CELL))
        .await
        .unwrap();
    let errors = hub
        .declare_subscriber(select::session_errors(CELL))
        .await
        .unwrap();

    let (trigger, task, counters) = start(&hub, port, config.clone()).await;
    let first = manifest("batch", 4, 1, 1);
    publish_session(&hub, &first).await;
    let sample = tokio::time::timeout(Duration::from_secs(20), decisions.recv_async())
        .await
        .expect("the first session is decided")
        .unwrap();
    assert!(sample.key_expr().as_str().contains("/batch/"));

    // Its manifest again (camera-edge re-announcing it): a harmless duplicate.
    publish_manifest(&hub, &first).await;
    assert_eq!(next_error(&errors, Duration::from_millis(800)).await, None);

    // Another batch under the same id: refused at once, loudly, on the id's error key.
    let mut second = manifest("batch", 6, 1, 1);
    second.created_ns = 2;
    publish_manifest(&hub, &second).await;
    let error = next_error(&errors, Duration::from_secs(5))
        .await
        .expect("a reused id is refused at once");
    assert_eq!(
        (error.session.as_str(), error.stage.as_str(), error.code),
        ("batch", "consensus", urs_protocol::ErrorCode::InvalidInput)
    );
    assert!(
        error.reason.contains("already decided at"),
        "{}",
        error.reason
    );
    assert_eq!(
        refused_reuse(&error),
        Some(2),
        "it names the refused manifest"
    );
    assert_eq!(counters.get(counters::REUSED_ID), 1);
    assert_eq!(counters.get(counters::DECIDED), 1);
    assert_eq!(
        counters.get(counters::FAILED),
        0,
        "the first session stands"
    );
    assert!(
        decisions.try_recv().unwrap().is_none(),
        "nothing decided again"
    );
    trigger.trigger();
    task.await.unwrap().unwrap();

    // A new run on the same state: the id is still taken.
    let node = urs_bus::open(&BusConfig::loopback_peer(port))
        .await
        .unwrap();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let counters = Counters::default();
    let task = tokio::spawn(urs_consensus::run(node, config, counters.clone(), shutdown));
    let mut third = manifest("batch", 5, 1, 1);
    third.created_ns = 3;
    // Until the new node listens, a manifest finds nobody: send it again until refused.
    let error = loop {
        publish_manifest(&hub, &third).await;
        if let Some(e) = next_error(&errors, Duration::from_millis(500)).await {
            break e;
        }
        assert!(counters.get(counters::DECIDED) == 0);
    };
    assert_eq!(refused_reuse(&error), Some(3));
    assert!(error.reason.contains("created_ns 1,"), "{}", error.reason);
    // The first session's own manifest is still no error.
    publish_manifest(&hub, &first).await;
    assert_eq!(next_error(&errors, Duration::from_millis(800)).await, None);
    assert_eq!(counters.get(counters::FAILED), 0);
    trigger.trigger();
    task.await.unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_over_the_limits_is_refused_up_front_with_the_numbers() {
    let port = urs_bus::free_loopback_port().unwrap();
    let hub = urs_bus::open(&BusConfig::loopback_hub(port)).await.unwrap();
    let node = urs_bus::open(&BusConfig::loopback_peer(port))
        .await
        .unwrap();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let counters = Counters::default();
    let config = ConsensusConfig {
        cell: CELL.into(),
        requery_ms: 0,
        ..ConsensusConfig::default()
    };
    let task = tokio::spawn(urs_consensus::run(node, config, counters.clone(), shutdown));
    urs_bus::wait_for_roles(
        &hub,
        CELL,
        &["consensus".to_string()],
        Duration::from_secs(20),
    )
    .await
    .unwrap();
    let errors = hub
        .declare_subscriber(select::session_errors(CELL))
        .await
        .unwrap();
    let decisions = hub
        .declare_subscriber(select::decisions(CELL))
        .await
        .unwrap();
    // The heavy session: refused on its manifest, before any frame.
    publish_manifest(&hub, &manifest("heavy", 2000, 2, 100_000)).await;
    let error = next_error(&errors, Duration::from_secs(5))
        .await
        .expect("refused up front");
    assert_eq!(error.session, "heavy");
    assert_eq!(error.code, urs_protocol::ErrorCode::InvalidInput);
    assert!(
        error
            .reason
            .contains("2000 objects x 100000 partitions = 2.0e8 object-partitions"),
        "{}",
        error.reason
    );
    assert!(
        error.reason.contains("--max-mvec-pairs"),
        "{}",
        error.reason
    );
    assert_eq!(counters.get(counters::OVER_LIMITS), 1);
    // A light session beside it is decided as usual.
    publish_session(&hub, &manifest("light", 4, 1, 1)).await;
    let sample = tokio::time::timeout(Duration::from_secs(20), decisions.recv_async())
        .await
        .expect("the light session is decided")
        .unwrap();
    assert!(sample.key_expr().as_str().contains("/light/"));
    trigger.trigger();
    task.await.unwrap().unwrap();
}

/// The next memory version published, within `secs` seconds.
async fn next_memory(
    sub: &urs_bus::zenoh::pubsub::Subscriber<
        urs_bus::zenoh::handlers::FifoChannelHandler<urs_bus::zenoh::sample::Sample>,
    >,
    secs: u64,
) -> Option<urs_protocol::BinMemoryState> {
    let sample = tokio::time::timeout(Duration::from_secs(secs), sub.recv_async())
        .await
        .ok()?
        .ok()?;
    match decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes()) {
        Ok((_, Inbound::BinMemory(state))) => Some(state),
        other => panic!("a memory version: {other:?}"),
    }
}

async fn arm_says(hub: &urs_bus::zenoh::Session, session: &str, object: u32, state: ArmState) {
    let key = Key::ArmStatus {
        cell: CELL.into(),
        arm: "arm0".into(),
    };
    let detail = match state {
        ArmState::Failed => format!("{ABANDONED_PREFIX}camera-edge gave up"),
        _ => String::new(),
    };
    let status = ArmStatus {
        session: session.into(),
        arm: "arm0".into(),
        seq: object,
        object,
        state,
        sim_time_ms: 0,
        detail,
        joints: [0.0; 6],
    };
    publish(hub, &key, &status).await.expect("status published");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn objects_the_arm_did_not_place_leave_the_bin_memory() {
    let port = urs_bus::free_loopback_port().unwrap();
    let hub = urs_bus::open(&BusConfig::loopback_hub(port)).await.unwrap();
    let state = tempfile::tempdir().unwrap();
    let config = saving_to(state.path());
    let memory = hub
        .declare_subscriber(select::bin_memory(CELL))
        .await
        .unwrap();
    let (trigger, task, counters) = start(&hub, port, config).await;
    let placed = |s: &urs_protocol::BinMemoryState| s.bins.iter().map(|b| b.placed).sum::<u64>();

    // s1: 4 objects remembered; the arm places 0 and 2, rejects 1, never reaches 3, completes.
    publish_session(&hub, &manifest("s1", 4, 1, 1)).await;
    let v1 = next_memory(&memory, 20).await.expect("s1 remembered");
    assert_eq!((v1.version, placed(&v1)), (1, 4));
    // A status of a session this node never decided changes nothing.
    arm_says(&hub, "elsewhere", 0, ArmState::SessionComplete).await;
    arm_says(&hub, "s1", 0, ArmState::Done).await;
    arm_says(&hub, "s1", 1, ArmState::Rejected).await;
    arm_says(&hub, "s1", 2, ArmState::Done).await;
    arm_says(&hub, "s1", 2, ArmState::SessionComplete).await;
    let v2 = next_memory(&memory, 10)
        .await
        .expect("the unplaced forgotten");
    assert_eq!(v2.version, 2);
    assert_eq!(
        v2.cause,
        MemoryCause::Unplaced {
            session: "s1".into(),
            objects: vec![1, 3],
        }
    );
    assert_eq!(placed(&v2), 2, "{v2:?}");
    // Heard again: applied once.
    arm_says(&hub, "s1", 2, ArmState::SessionComplete).await;

    // s2: the arm places object 0, then gives the session up.
    publish_session(&hub, &manifest("s2", 4, 1, 1)).await;
    let v3 = next_memory(&memory, 20).await.expect("s2 remembered");
    assert_eq!((v3.version, placed(&v3)), (3, 6), "{v3:?}");
    arm_says(&hub, "s2", 0, ArmState::Done).await;
    arm_says(&hub, "s2", 1, ArmState::Failed).await;
    let v4 = next_memory(&memory, 10)
        .await
        .expect("the abandoned rest forgotten");
    assert_eq!(
        (v4.version, &v4.cause),
        (
            4,
            &MemoryCause::Unplaced {
                session: "s2".into(),
                objects: vec![1, 2, 3],
            }
        )
    );
    assert_eq!(placed(&v4), 3);
    assert!(
        next_memory(&memory, 1).await.is_none(),
        "nothing more: the repeated completion of s1 was applied once"
    );
    assert_eq!(counters.get(counters::MALFORMED), 0);
    trigger.trigger();
    task.await.unwrap().unwrap();

    // The memory file holds version 4.
    let saved = std::fs::read(state.path().join("bin-memory.bin")).unwrap();
    let shift = urs_decide::shift::Shift::from_bytes(&saved).unwrap();
    assert_eq!(shift.memory.version, 4);
}
