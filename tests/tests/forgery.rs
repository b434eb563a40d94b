//! A peer with a legitimate certificate tries to misdirect the arm or stall consensus (issue 14),
//! in a real multi-process cell under TLS and the generated ACL ([`urs_tests::tls`]): consensus
//! and the arm-bridge are `urs node` processes; the legitimate camera, the legitimate worker and
//! the attacker are sessions of this test, each with its role's certificate of the cell.
//!
//! - A forged second manifest (camera certificate) under an open session's id: the session fails
//!   loudly in consensus and in the arm-bridge (a `conflicting_manifest` error from each), and
//!   no command moves the arm, at the attacker's pose or anywhere.
//! - A decision with bins = 2^32-1 and one with 200 bins for a 2-bin manifest (consensus
//!   certificate, the only one that may decide): refused, the bridge stays up with flat memory
//!   and executes the real decision that follows.
//! - An 8-dim vector sent first (worker certificate): the real 1280-dim features still decide
//!   the session.
//! - A worker certificate answers first for every view of a session it was never sent, rejects
//!   one, and tries the same under another worker's name: the router refuses the other name,
//!   consensus waits for camera-edge's acceptances (played by the camera certificate) and decides
//!   from the real worker's features, every view in. On the main of 97a7777 the first answer of a
//!   view was the one used, whoever sent it, and any rejection ended a view.
//! - An orphan-feature flood (worker certificate): features of sessions without a manifest;
//!   consensus's resident memory stays under its `--max-orphan-bytes` plus a fixed ceiling, and a
//!   real session is still decided.
//!
//! On the main of 5c031d2 each fails: there was no `conflicting_manifest` code and the bridge
//! kept the last manifest silently; bins = 2^32-1 aborted the bridge; the first vector's
//! dimension became the session's; orphan features were bounded by count only (4096 per session
//! x 256 sessions).
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::time::{Duration, Instant};

use urs_bus::zenoh::Session;
use urs_pki::Role;
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, encode, Decision, ErrorCode, Features, Inbound, Key, Pose, SessionError,
    SessionManifest,
};
use urs_tests::messages::{self, table_pose};
use urs_tests::tls::{standard_site, TlsRouter};

const CELL: &str = "sec";
/// The dimension of the real features (EfficientNet-Lite's).
const DIM: usize = 1280;

fn manifest(session: &str, x: f64) -> SessionManifest {
    let poses: Vec<Pose> = (0..4)
        .map(|i| table_pose(x, -0.2 + 0.1 * f64::from(i)))
        .collect();
    messages::manifest(CELL, session, "forgery test", &poses, 1, 2)
}

fn features(session: &str, object: u32, dim: usize, worker: &str) -> Features {
    let mut values = vec![0.01f32; dim];
    // Two kinds: objects 0, 2 and objects 1, 3.
    values[(object % 2) as usize] = 1.0;
    Features {
        session: session.into(),
        object,
        view: 0,
        model_id: "efficientnet_lite2+flip+sqrt+l2".into(),
        model_sha256: "ab".into(),
        dim: dim as u32,
        values,
        worker: worker.into(),
        capture_ns: 0,
        compute_us: 1,
    }
}

fn decision(m: &SessionManifest, bins: u32) -> Decision {
    messages::decision_of(m, bins, "ab", |o| o % 2)
}

async fn put(session: &Session, key: &Key, bytes: Vec<u8>) {
    session
        .put(key.to_string(), bytes)
        // Every message arrives (Zenoh's default drops under load): the flood is real.
        .congestion_control(urs_bus::zenoh::qos::CongestionControl::Block)
        .await
        .expect("a put the ACL lets through");
}

async fn put_manifest(session: &Session, m: &SessionManifest) {
    let key = Key::Manifest {
        cell: CELL.into(),
        session: m.session.clone(),
    };
    put(session, &key, encode(m).unwrap()).await;
}

async fn put_features(session: &Session, f: &Features) {
    let key = Key::Features {
        cell: CELL.into(),
        session: f.session.clone(),
        worker: Some(f.worker.clone()),
        object: f.object,
        view: f.view,
    };
    put(session, &key, encode(f).unwrap()).await;
}

/// Camera-edge's word that it took `worker`'s answer for view `object`/0 (these tests play
/// camera-edge with the camera certificate).
async fn put_accepted(camera: &Session, session: &str, object: u32, worker: &str) {
    let key = Key::Accepted {
        cell: CELL.into(),
        session: session.into(),
        object,
        view: 0,
    };
    let a = messages::accepted(session, object, 0, worker);
    put(camera, &key, encode(&a).unwrap()).await;
}

/// The real worker's features for every object of `session`, each taken by camera-edge (played
/// by the camera's certificate) as the answer of the view it sent worker-1.
async fn answer_all(worker: &Session, camera: &Session, session: &str) {
    for o in 0..4 {
        put_features(worker, &features(session, o, DIM, "worker-1")).await;
        put_accepted(camera, session, o, "worker-1").await;
    }
}

/// Waits for the decision of `session` the observer hears.
async fn decision_of(heard: &std::sync::Mutex<Heard>, session: &str) -> Decision {
    let found = || {
        heard
            .lock()
            .unwrap()
            .decisions
            .iter()
            .find(|d| d.session == session)
            .cloned()
    };
    wait_until(
        &format!("the decision of {session}"),
        Duration::from_secs(40),
        || found().is_some(),
    )
    .await;
    found().unwrap()
}

/// What the observer heard so far, decoded.
#[derive(Default)]
struct Heard {
    errors: Vec<SessionError>,
    decisions: Vec<Decision>,
    commands: Vec<urs_protocol::ArmCommand>,
}

async fn listen(
    observer: &Session,
) -> (
    std::sync::Arc<std::sync::Mutex<Heard>>,
    Vec<urs_bus::zenoh::pubsub::Subscriber<()>>,
) {
    let heard = std::sync::Arc::new(std::sync::Mutex::new(Heard::default()));
    let mut subs = Vec::new();
    for key in [
        select::session_errors(CELL),
        select::decisions(CELL),
        format!("urs/{CELL}/arm/*/command"),
    ] {
        let heard = heard.clone();
        let sub = observer
            .declare_subscriber(&key)
            .callback(move |s| {
                let Ok((_, m)) = decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
                else {
                    return;
                };
                let mut h = heard.lock().unwrap();
                match m {
                    Inbound::SessionError(e) => h.errors.push(e),
                    Inbound::Decision(d) => h.decisions.push(d),
                    Inbound::ArmCommand(c) => h.commands.push(c),
                    _ => {}
                }
            })
            .await
            .unwrap();
        subs.push(sub);
    }
    (heard, subs)
}

async fn wait_until(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !ok() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// Waits until consensus and the arm-bridge are on the bus (their presence tokens).
async fn wait_for_nodes(observer: &Session, roles: &[&str]) {
    let roles: Vec<String> = roles.iter().map(|s| s.to_string()).collect();
    urs_bus::wait_for_roles(observer, CELL, &roles, Duration::from_secs(60))
        .await
        .expect("the nodes come up");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_certificate_holder_cannot_move_the_arm_with_forged_manifests_decisions_or_features() {
    let tls = TlsRouter::start("forgery-authority", standard_site(&[CELL]));
    tls.spawn_node(
        "consensus",
        "consensus",
        CELL,
        Role::Consensus,
        "consensus",
        &["--requery-ms", "0"],
    );
    tls.spawn_node(
        "arm-bridge",
        "arm-bridge",
        CELL,
        Role::Arm,
        "arm0",
        &["--arm", "arm0"],
    );
    let observer = tls.client(CELL, Role::Observer, "obs0").await;
    let (heard, _subs) = listen(&observer).await;
    wait_for_nodes(
        &observer,
        &[urs_bus::roles::CONSENSUS, urs_bus::roles::ARM_BRIDGE],
    )
    .await;
    let camera = tls.client(CELL, Role::Camera, "cam0").await;
    let worker = tls.client(CELL, Role::Worker, "worker-1").await;
    let attacker_cam = tls.client(CELL, Role::Camera, "cam0").await;
    let attacker_worker = tls.client(CELL, Role::Worker, "worker-2").await;
    let attacker_consensus = tls.client(CELL, Role::Consensus, "consensus").await;
    // Time for the router to learn the new clients' routes (a loaded CI machine needs more than
    // a quiet one: a put before that reaches no subscriber).
    tokio::time::sleep(Duration::from_millis(1500)).await;

    // 1. A forged manifest right after the real one: every pick at the attacker's pose (x 0.55).
    let real = manifest("forged", 0.45);
    put_manifest(&camera, &real).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut forged = manifest("forged", 0.55);
    forged.created_ns = 2;
    put_manifest(&attacker_cam, &forged).await;
    // The real worker's features come; the session must not be decided, nor executed.
    for o in 0..4 {
        put_features(&worker, &features("forged", o, DIM, "worker-1")).await;
    }
    wait_until(
        "the conflicting-manifest alarms",
        Duration::from_secs(30),
        || {
            let h = heard.lock().unwrap();
            let stages: Vec<&str> = h
                .errors
                .iter()
                .filter(|e| e.session == "forged" && e.code == ErrorCode::ConflictingManifest)
                .map(|e| e.stage.as_str())
                .collect();
            stages.contains(&"consensus") && stages.contains(&"arm-bridge")
        },
    )
    .await;

    // 2. The 8-dim vector first, then the real features: decided.
    let m8 = manifest("dim8", 0.45);
    put_manifest(&camera, &m8).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    put_features(&attacker_worker, &features("dim8", 0, 8, "worker-2")).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    answer_all(&worker, &camera, "dim8").await;
    decision_of(&heard, "dim8").await;
    wait_until("the picks of dim8", Duration::from_secs(40), || {
        heard
            .lock()
            .unwrap()
            .commands
            .iter()
            .filter(|c| c.session == "dim8")
            .count()
            == 4
    })
    .await;

    // 3. Decisions with absurd bins for a session the bridge knows (2 bins): refused, the bridge
    // stays up, memory flat, and the real decision that follows is executed.
    let bridge_pid = tls.take("arm-bridge");
    let pid = bridge_pid.child.id();
    let before = rss_kib(pid);
    let mb = manifest("bins", 0.45);
    put_manifest(&camera, &mb).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let key = Key::Decision {
        cell: CELL.into(),
        session: "bins".into(),
    };
    // bins = 250 encodes as the one byte 250 right after the clustering's partitions
    // (1000 = fb e8 03); rewritten as 2^32-1 (fc ff ff ff ff), which `encode` would refuse.
    let bytes = encode(&decision(&mb, 250)).unwrap();
    let at = bytes
        .windows(4)
        .position(|w| w == [0xfb, 0xe8, 0x03, 250])
        .expect("the bins byte");
    let mut huge = bytes[..at + 3].to_vec();
    huge.extend_from_slice(&[0xfc, 0xff, 0xff, 0xff, 0xff]);
    huge.extend_from_slice(&bytes[at + 4..]);
    put(&attacker_consensus, &key, huge).await;
    put(
        &attacker_consensus,
        &key,
        encode(&decision(&mb, 200)).unwrap(),
    )
    .await;
    wait_until(
        "the bridge's refusal of 200 bins",
        Duration::from_secs(40),
        || {
            heard.lock().unwrap().errors.iter().any(|e| {
                e.session == "bins" && e.stage == "arm-bridge" && e.reason.contains("200 bins")
            })
        },
    )
    .await;
    let mut bridge = bridge_pid;
    assert!(
        bridge.child.try_wait().unwrap().is_none(),
        "the bridge is still up"
    );
    let after = rss_kib(pid);
    assert!(
        after < before + 64 * 1024,
        "the bridge's memory stays flat: {before} KiB, then {after} KiB"
    );
    // The bridge still executes a real decision.
    let mr = manifest("after", 0.45);
    put_manifest(&camera, &mr).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    put(
        &attacker_consensus,
        &Key::Decision {
            cell: CELL.into(),
            session: "after".into(),
        },
        encode(&decision(&mr, 2)).unwrap(),
    )
    .await;
    wait_until(
        "the picks of a real decision",
        Duration::from_secs(40),
        || {
            heard
                .lock()
                .unwrap()
                .commands
                .iter()
                .filter(|c| c.session == "after")
                .count()
                == 4
        },
    )
    .await;

    {
        let h = heard.lock().unwrap();
        assert!(
            !h.decisions.iter().any(|d| d.session == "forged"),
            "a session with two manifests is never decided"
        );
        assert!(
            !h.commands
                .iter()
                .any(|c| c.session == "forged" || c.session == "bins"),
            "no command for the forged sessions"
        );
        assert!(
            !h.commands.iter().any(|c| (c.pick.x_m - 0.55).abs() < 1e-9),
            "no pick at the attacker's pose"
        );
    }

    // Both nodes stop on SIGINT within a second.
    let t = Instant::now();
    assert!(
        bridge.interrupt(Duration::from_secs(1)).is_some(),
        "the arm-bridge stops on SIGINT within a second"
    );
    let mut consensus = tls.take("consensus");
    assert!(
        consensus.interrupt(Duration::from_secs(1)).is_some(),
        "consensus stops on SIGINT within a second"
    );
    eprintln!("both nodes stopped in {:?}", t.elapsed());
}

/// The documented ceiling of consensus's resident memory under an orphan-feature flood: its
/// `--max-orphan-bytes` (16 MiB here) plus 96 MiB for the process itself, Zenoh and TLS.
const FLOOD_CEILING_KIB: u64 = (16 + 96) * 1024;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_orphan_feature_flood_keeps_consensus_under_its_memory_ceiling() {
    let tls = TlsRouter::start("forgery-flood", standard_site(&[CELL]));
    tls.spawn_node(
        "consensus",
        "consensus",
        CELL,
        Role::Consensus,
        "consensus",
        &["--requery-ms", "0", "--max-orphan-bytes", "16777216"],
    );
    let observer = tls.client(CELL, Role::Observer, "obs0").await;
    let (heard, _subs) = listen(&observer).await;
    wait_for_nodes(&observer, &[urs_bus::roles::CONSENSUS]).await;
    let consensus = tls.take("consensus");
    let pid = consensus.child.id();
    let attacker = tls.client(CELL, Role::Worker, "worker-2").await;
    // 3000 vectors of 16384 floats (64 KiB each, 192 MiB in all) for 30 sessions that never come.
    let started = Instant::now();
    let mut peak = 0;
    for i in 0..3000u32 {
        let session = format!("orphan{}", i % 30);
        let f = features(&session, i / 30, 16384, "worker-2");
        put_features(&attacker, &f).await;
        if i % 200 == 0 {
            peak = peak.max(rss_kib(pid));
        }
    }
    tokio::time::sleep(Duration::from_secs(2)).await;
    peak = peak.max(rss_kib(pid));
    eprintln!(
        "flood of 192 MiB sent in {:?}; consensus peak RSS {peak} KiB",
        started.elapsed()
    );
    assert!(
        peak < FLOOD_CEILING_KIB,
        "consensus RSS {peak} KiB over the ceiling {FLOOD_CEILING_KIB} KiB"
    );
    let log = tls.log("consensus");
    let shed = log
        .lines()
        .filter(|l| l.contains("orphan features over the byte bound"))
        .count();
    eprintln!("consensus shed {shed} orphan sessions");
    assert!(shed > 0, "the flood reached consensus and was shed");
    // A real session is still decided.
    let camera = tls.client(CELL, Role::Camera, "cam0").await;
    let worker = tls.client(CELL, Role::Worker, "worker-1").await;
    let m = manifest("real", 0.45);
    put_manifest(&camera, &m).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    answer_all(&worker, &camera, "real").await;
    decision_of(&heard, "real").await;
    drop(consensus);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_certificate_cannot_answer_for_views_it_was_not_sent() {
    let tls = TlsRouter::start("forgery-answers", standard_site(&[CELL]));
    tls.spawn_node(
        "consensus",
        "consensus",
        CELL,
        Role::Consensus,
        "consensus",
        &["--requery-ms", "0"],
    );
    let observer = tls.client(CELL, Role::Observer, "obs0").await;
    let (heard, _subs) = listen(&observer).await;
    // Every vector the router forwards under worker-1's name.
    let under_worker_1 = std::sync::Arc::new(std::sync::Mutex::new(Vec::<Features>::new()));
    let sink = under_worker_1.clone();
    let _named = observer
        .declare_subscriber(format!("urs/{CELL}/session/*/features/worker-1/*/*"))
        .callback(move |s| {
            if let Ok((_, Inbound::Features(f))) =
                decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
            {
                sink.lock().unwrap().push(f);
            }
        })
        .await
        .unwrap();
    wait_for_nodes(&observer, &[urs_bus::roles::CONSENSUS]).await;
    let camera = tls.client(CELL, Role::Camera, "cam0").await;
    let worker = tls.client(CELL, Role::Worker, "worker-1").await;
    let attacker = tls.client(CELL, Role::Worker, "worker-2").await;
    tokio::time::sleep(Duration::from_millis(1500)).await;

    let m = manifest("stolen", 0.45);
    put_manifest(&camera, &m).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    // The attacker answers first for every view (all sent to worker-1), with vectors that pair
    // objects 0 and 1, 2 and 3 (the real ones pair 0 and 2, 1 and 3); it rejects view 3/0; and
    // it tries the same under worker-1's name, which its certificate may not use.
    for o in 0..4u32 {
        let mut forged = features("stolen", o, DIM, "worker-2");
        forged.values = vec![0.01; DIM];
        forged.values[(o / 2) as usize] = 1.0;
        put_features(&attacker, &forged).await;
        let mut impersonated = forged.clone();
        impersonated.worker = "worker-1".into();
        impersonated.values[7] = 9.0;
        put_features(&attacker, &impersonated).await;
    }
    let rejection = urs_protocol::FrameRejected {
        session: "stolen".into(),
        object: 3,
        view: 0,
        worker: "worker-2".into(),
        reason: "forged".into(),
    };
    let key = Key::FrameRejected {
        cell: CELL.into(),
        session: "stolen".into(),
        worker: Some("worker-2".into()),
        object: 3,
        view: 0,
    };
    put(&attacker, &key, encode(&rejection).unwrap()).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(
        heard.lock().unwrap().decisions.is_empty(),
        "decided on the attacker's word alone"
    );
    // Then the real worker's, each accepted.
    answer_all(&worker, &camera, "stolen").await;
    let d = decision_of(&heard, "stolen").await;
    assert_eq!(d.features_used, 4, "the forged rejection ended no view");
    let bin = |o: u32| d.assignments.iter().find(|a| a.object == o).unwrap().bin;
    assert_eq!(bin(0), bin(2), "{d:?}");
    assert_eq!(bin(1), bin(3), "{d:?}");
    assert_ne!(bin(0), bin(1), "the real pairs, not the attacker's: {d:?}");
    let named = under_worker_1.lock().unwrap();
    assert!(
        named.iter().all(|f| f.values[7] != 9.0),
        "the router forwarded a vector the attacker put under worker-1's name"
    );
    assert_eq!(named.len(), 4, "worker-1's own vectors, forwarded");
}
