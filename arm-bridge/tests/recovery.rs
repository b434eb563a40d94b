//! The arm-bridge recovers what it missed, on a real Zenoh session (loopback): sessions decided
//! while it was down, a manifest it never heard, a decision it never heard; exactly once across a
//! restart; and the session's end on the status queryable. A stand-in queryable answers as
//! consensus does (`urs/<cell>/session/*/**`, the items whose keys the query selects).
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::sync::{Arc, Mutex};
use std::time::Duration;

use urs_arm_bridge::{counters, sim_arm, ArmConfig};
use urs_bus::zenoh::key_expr::KeyExpr;
use urs_bus::zenoh::query::Queryable;
use urs_bus::zenoh::Session;
use urs_bus::{publish, BusConfig, Counters, SharedClock, SystemClock};
use urs_protocol::{
    decode_keyed, ArmCommand, ArmState, ArmStatus, Assignment, ClusteringSpec, Decision, ErrorCode,
    Inbound, Key, Message, Method, ObjectSpec, Pose, SessionError, SessionManifest,
};

const CELL: &str = "recovertest";

fn manifest(session: &str, n: u32) -> SessionManifest {
    SessionManifest {
        session: session.into(),
        cell: CELL.into(),
        created_ns: 1,
        source: "test".into(),
        bins: 2,
        seed: 3,
        clustering: ClusteringSpec::default(),
        objects: (0..n)
            .map(|i| ObjectSpec {
                id: i,
                views: 1,
                pose: Pose {
                    x_m: 0.4 + 0.05 * f64::from(i),
                    y_m: -0.1,
                    z_m: 0.0,
                    yaw_rad: 0.0,
                },
                label: None,
            })
            .collect(),
        feature_space: None,
    }
}

fn decision(session: &str, n: u32) -> Decision {
    Decision {
        memory: None,
        session: session.into(),
        cell: CELL.into(),
        method: Method::SingleView,
        clustering: ClusteringSpec::default(),
        bins: 2,
        seed: 3,
        model_sha256: "00".into(),
        features_used: n,
        assignments: (0..n)
            .map(|object| Assignment {
                object,
                bin: object % 2,
                confidence: 1.0,
            })
            .collect(),
    }
}

fn manifest_key(s: &str) -> Key {
    Key::Manifest {
        cell: CELL.into(),
        session: s.into(),
    }
}

fn decision_key(s: &str) -> Key {
    Key::Decision {
        cell: CELL.into(),
        session: s.into(),
    }
}

fn config() -> ArmConfig {
    ArmConfig {
        cell: CELL.into(),
        ..ArmConfig::default()
    }
}

fn wall() -> SharedClock {
    SystemClock::shared()
}

/// What the bridge published.
#[derive(Default, Debug)]
struct Seen {
    commands: Vec<ArmCommand>,
    status: Vec<ArmStatus>,
    errors: Vec<SessionError>,
}

impl Seen {
    fn complete(&self, sid: &str) -> bool {
        self.status
            .iter()
            .any(|s| s.session == sid && s.state == ArmState::SessionComplete)
    }

    fn commands_of(&self, sid: &str) -> usize {
        self.commands.iter().filter(|c| c.session == sid).count()
    }
}

async fn watch_arm(session: &Session) -> Arc<Mutex<Seen>> {
    let seen = Arc::new(Mutex::new(Seen::default()));
    let sub = session
        .declare_subscriber(format!("urs/{CELL}/**"))
        .await
        .unwrap();
    let s2 = seen.clone();
    tokio::spawn(async move {
        while let Ok(s) = sub.recv_async().await {
            let mut g = s2.lock().unwrap();
            match decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes()) {
                Ok((_, Inbound::ArmCommand(c))) => g.commands.push(c),
                Ok((_, Inbound::ArmStatus(st))) => g.status.push(st),
                Ok((_, Inbound::SessionError(e))) => g.errors.push(e),
                _ => {}
            }
        }
    });
    seen
}

async fn wait_for(seen: &Arc<Mutex<Seen>>, what: &str, secs: u64, f: impl Fn(&Seen) -> bool) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(secs);
    while !f(&seen.lock().unwrap()) {
        assert!(
            tokio::time::Instant::now() < deadline,
            "timed out waiting for {what}: {:#?}",
            seen.lock().unwrap()
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

async fn wait_until(what: &str, secs: u64, f: impl Fn() -> bool) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(secs);
    while !f() {
        assert!(
            tokio::time::Instant::now() < deadline,
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

async fn open_session() -> Session {
    let port = urs_bus::free_loopback_port().unwrap();
    urs_bus::open(&BusConfig::loopback_hub(port)).await.unwrap()
}

/// Encoded (key, bytes) of a message, as consensus keeps them.
fn item<M: Message>(key: &Key, m: &M) -> (String, Vec<u8>) {
    (key.to_string(), urs_protocol::encode(m).unwrap())
}

/// A stand-in for consensus's decided-sessions queryable: answers every query on
/// `urs/<cell>/session/*/**` with the items whose keys it selects.
async fn serve(session: &Session, items: Vec<(String, Vec<u8>)>) -> Queryable<()> {
    session
        .declare_queryable(format!("urs/{CELL}/session/*/**"))
        .callback(move |query| {
            let asked = query.key_expr().clone();
            for (key, bytes) in &items {
                let k = KeyExpr::try_from(key.as_str()).unwrap();
                if asked.intersects(&k) {
                    urs_bus::zenoh::Wait::wait(query.reply(k, bytes.clone())).unwrap();
                }
            }
        })
        .await
        .unwrap()
}

/// The status queryable's replies for one session, decoded.
async fn status_of(session: &Session, sid: &str) -> Vec<ArmStatus> {
    let replies = session
        .get(format!("urs/{CELL}/arm/arm0/status?session={sid}"))
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let sample = reply.result().unwrap();
        match decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes()) {
            Ok((_, Inbound::ArmStatus(s))) => out.push(s),
            other => panic!("not a status: {other:?}"),
        }
    }
    out
}

type Running = tokio::task::JoinHandle<Result<(), urs_arm_bridge::BridgeError>>;

fn start(
    session: &Session,
    a: &ArmConfig,
    clock: SharedClock,
    c: &Counters,
) -> (urs_bus::ShutdownTrigger, Running) {
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let task = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(a).unwrap()),
        clock,
        c.clone(),
        shutdown,
    ));
    (trigger, task)
}

/// The bridge was down while the manifest and the decision were published: started afterwards,
/// it asks, executes the session once, reports its end on the status queryable; a session served
/// with an error is not executed; and a restart on the same journal executes nothing again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bridge_down_between_manifest_and_decision_executes_the_session_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let error = SessionError {
        session: "failed".into(),
        cell: CELL.into(),
        stage: "camera-edge".into(),
        code: ErrorCode::ArmFailed,
        reason: "given up".into(),
        missing: Vec::new(),
    };
    // Published while no bridge ran (so nobody heard them), and served as consensus serves them.
    let _served = serve(
        &session,
        vec![
            item(&manifest_key("missed"), &manifest("missed", 3)),
            item(&decision_key("missed"), &decision("missed", 3)),
            item(&manifest_key("failed"), &manifest("failed", 2)),
            item(&decision_key("failed"), &decision("failed", 2)),
            item(
                &Key::SessionError {
                    cell: CELL.into(),
                    session: "failed".into(),
                },
                &error,
            ),
        ],
    )
    .await;
    publish(&session, &manifest_key("missed"), &manifest("missed", 3))
        .await
        .unwrap();
    publish(&session, &decision_key("missed"), &decision("missed", 3))
        .await
        .unwrap();
    let a = ArmConfig {
        journal: Some(dir.path().join("arm.journal")),
        ..config()
    };
    let c1 = Counters::default();
    let (t1, first) = start(&session, &a, wall(), &c1);
    wait_for(&seen, "the missed session", 30, |s| s.complete("missed")).await;
    assert_eq!(seen.lock().unwrap().commands_of("missed"), 3);
    assert_eq!(c1.get(counters::RECOVERED), 1);
    assert_eq!(c1.get(counters::RECOVERED_FAILED), 1);
    let st = status_of(&session, "missed").await;
    assert_eq!(st.len(), 1, "{st:?}");
    assert_eq!(st[0].state, ArmState::SessionComplete);
    assert_eq!(
        (st[0].session.as_str(), st[0].arm.as_str()),
        ("missed", "arm0")
    );
    t1.trigger();
    first.await.unwrap().unwrap();
    // Restarted on the same journal, with the same sessions still served: nothing moves again.
    let c2 = Counters::default();
    let (t2, second) = start(&session, &a, wall(), &c2);
    wait_until("the start-up query", 10, || {
        c2.get(counters::RECOVERY_QUERIES) >= 1
    })
    .await;
    // The reply of a local queryable is in at once; a live session after it marks the time.
    tokio::time::sleep(Duration::from_millis(500)).await;
    publish(&session, &manifest_key("marker"), &manifest("marker", 2))
        .await
        .unwrap();
    publish(&session, &decision_key("marker"), &decision("marker", 2))
        .await
        .unwrap();
    wait_for(&seen, "the marker session", 30, |s| s.complete("marker")).await;
    // The end survives the restart: from the journal.
    let st = status_of(&session, "missed").await;
    assert_eq!(st.len(), 1, "{st:?}");
    assert_eq!(st[0].state, ArmState::SessionComplete);
    t2.trigger();
    second.await.unwrap().unwrap();
    let g = seen.lock().unwrap();
    assert_eq!(g.commands_of("missed"), 3, "executed exactly once");
    assert_eq!(
        g.commands_of("failed"),
        0,
        "a session with an error is not executed"
    );
    assert_eq!(c2.get(counters::RECOVERED), 0);
    assert_eq!(c2.get(counters::EXECUTED), 2, "only the marker");
}

/// A decision comes before its manifest, and the manifest is never published live: the bridge
/// asks for it and executes the session; the status queryable says so, and says nothing of a
/// session it does not know.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_decision_before_its_manifest_is_executed_with_the_manifest_asked_for() {
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let c = Counters::default();
    let a = config();
    let (t, bridge) = start(&session, &a, wall(), &c);
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(
        status_of(&session, "early").await.is_empty(),
        "nothing of an unknown session"
    );
    let _served = serve(
        &session,
        vec![item(&manifest_key("early"), &manifest("early", 2))],
    )
    .await;
    publish(&session, &decision_key("early"), &decision("early", 2))
        .await
        .unwrap();
    wait_for(&seen, "the early session", 4, |s| s.complete("early")).await;
    assert!(seen.lock().unwrap().errors.is_empty());
    assert_eq!(c.get(counters::UNKNOWN_SESSION), 0);
    let st = status_of(&session, "early").await;
    assert_eq!(st.len(), 1, "{st:?}");
    assert_eq!(st[0].state, ArmState::SessionComplete);
    assert!(status_of(&session, "nope").await.is_empty());
    // A decision that does not fit its manifest is refused as a whole: said on query too.
    publish(&session, &manifest_key("bad"), &manifest("bad", 2))
        .await
        .unwrap();
    publish(&session, &decision_key("bad"), &decision("bad", 3))
        .await
        .unwrap();
    wait_for(&seen, "the refusal", 10, |s| {
        s.errors.iter().any(|e| e.session == "bad")
    })
    .await;
    let st = status_of(&session, "bad").await;
    assert_eq!(st.len(), 1, "{st:?}");
    assert_eq!((st[0].state, st[0].seq), (ArmState::Rejected, 0));
    assert!(st[0].detail.starts_with("refused: "), "{}", st[0].detail);
    t.trigger();
    bridge.await.unwrap().unwrap();
    assert_eq!(seen.lock().unwrap().commands_of("early"), 2);
}

/// A manifest heard live, its decision missed (published only while the bridge could not hear
/// it): once the manifest has been known for a while on the bridge's clock, the bridge asks for
/// the decision and executes the session.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_manifest_without_its_decision_asks_for_the_decision_on_the_injected_clock() {
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let clock = Arc::new(urs_core::ManualClock::new(1_000));
    let c = Counters::default();
    let a = config();
    let (t, bridge) = start(&session, &a, clock.clone(), &c);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let _served = serve(
        &session,
        vec![item(&decision_key("quiet"), &decision("quiet", 2))],
    )
    .await;
    publish(&session, &manifest_key("quiet"), &manifest("quiet", 2))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(
        c.get(counters::RECOVERY_QUERIES),
        0,
        "not asked before its time"
    );
    assert_eq!(seen.lock().unwrap().commands_of("quiet"), 0);
    clock.advance(Duration::from_millis(
        ArmConfig::default().await_first_ms + 1,
    ));
    wait_for(&seen, "the quiet session", 10, |s| s.complete("quiet")).await;
    assert_eq!(c.get(counters::RECOVERED), 1);
    t.trigger();
    bridge.await.unwrap().unwrap();
    assert_eq!(seen.lock().unwrap().commands_of("quiet"), 2);
}

fn error_key(s: &str) -> Key {
    Key::SessionError {
        cell: CELL.into(),
        session: s.into(),
    }
}

/// A session error heard live before the decision fails the session for the bridge: its
/// decision is never executed (counted). A reuse refusal (consensus refused a later manifest
/// under a decided session's id), served or heard, stops nothing: the original session is
/// executed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_session_is_never_executed_and_a_reuse_refusal_stops_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let reuse = |sid: &str| SessionError {
        session: sid.into(),
        cell: CELL.into(),
        stage: "consensus".into(),
        code: ErrorCode::InvalidInput,
        reason: format!(
            "{}99 (source other): session {sid} was already decided",
            urs_protocol::REUSED_ID_PREFIX
        ),
        missing: Vec::new(),
    };
    // Decided while the bridge was down; a later manifest under its id was refused.
    let _served = serve(
        &session,
        vec![
            item(&manifest_key("orig"), &manifest("orig", 3)),
            item(&decision_key("orig"), &decision("orig", 3)),
            item(&error_key("orig"), &reuse("orig")),
        ],
    )
    .await;
    let a = ArmConfig {
        journal: Some(dir.path().join("arm.journal")),
        ..config()
    };
    let c = Counters::default();
    let (t, task) = start(&session, &a, wall(), &c);
    wait_for(&seen, "the original session", 30, |s| s.complete("orig")).await;
    assert_eq!(c.get(counters::RECOVERED_FAILED), 0);

    // Live: a reuse refusal before the decision stops nothing.
    publish(&session, &manifest_key("live"), &manifest("live", 2))
        .await
        .unwrap();
    publish(&session, &error_key("live"), &reuse("live"))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    publish(&session, &decision_key("live"), &decision("live", 2))
        .await
        .unwrap();
    wait_for(&seen, "the live session", 30, |s| s.complete("live")).await;

    // Live: camera-edge failed the session (restart or timeout) before the decision came.
    publish(&session, &manifest_key("dead"), &manifest("dead", 2))
        .await
        .unwrap();
    let error = SessionError {
        session: "dead".into(),
        cell: CELL.into(),
        stage: "camera-edge".into(),
        code: ErrorCode::Timeout,
        reason: "camera-edge restarted; the session failed".into(),
        missing: Vec::new(),
    };
    publish(&session, &error_key("dead"), &error).await.unwrap();
    wait_until("the error heard", 10, || {
        c.get(counters::SESSION_ERRORS) >= 1
    })
    .await;
    publish(&session, &decision_key("dead"), &decision("dead", 2))
        .await
        .unwrap();
    wait_until("the decision refused", 10, || {
        c.get(counters::REFUSED_FAILED) >= 1
    })
    .await;
    // A session after it still runs.
    publish(&session, &manifest_key("after"), &manifest("after", 2))
        .await
        .unwrap();
    publish(&session, &decision_key("after"), &decision("after", 2))
        .await
        .unwrap();
    wait_for(&seen, "the session after", 30, |s| s.complete("after")).await;
    t.trigger();
    task.await.unwrap().unwrap();
    let g = seen.lock().unwrap();
    assert_eq!(g.commands_of("orig"), 3);
    assert_eq!(g.commands_of("live"), 2);
    assert_eq!(
        g.commands_of("dead"),
        0,
        "a failed session is never executed"
    );
    assert!(!g.complete("dead"));
    assert_eq!(c.get(counters::REFUSED_FAILED), 1);
}

/// Killed mid-session, the bridge restarts on its journal; meanwhile camera-edge gave up on the
/// session (its error went out while the bridge was down, and consensus serves it with the
/// decided session). The restarted bridge asks the cell before it moves: the session is given
/// up (journalled failed, a final `failed` status that camera-edge reads as the end), not
/// resumed, and a restart after that does not resume it either.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_failed_while_the_bridge_was_down_is_given_up_not_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let a = ArmConfig {
        journal: Some(dir.path().join("arm.journal")),
        time_scale: 0.2,
        ..config()
    };
    let n = 6;
    let c1 = Counters::default();
    let (_t1, first) = start(&session, &a, wall(), &c1);
    wait_until("the first bridge ready", 10, || {
        c1.get(counters::RECOVERY_QUERIES) >= 1
    })
    .await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    publish(&session, &manifest_key("cr1"), &manifest("cr1", n))
        .await
        .unwrap();
    publish(&session, &decision_key("cr1"), &decision("cr1", n))
        .await
        .unwrap();
    wait_for(&seen, "two picks", 60, |s| {
        s.status
            .iter()
            .filter(|x| x.session == "cr1" && x.state == ArmState::Done)
            .count()
            >= 2
    })
    .await;
    // kill -9: the task is dropped where it is, mid-motion or between two commands.
    first.abort();
    let _ = first.await;
    let before = seen.lock().unwrap().commands_of("cr1");
    assert!(before < n as usize, "killed before the end");
    let error = SessionError {
        session: "cr1".into(),
        cell: CELL.into(),
        stage: "camera-edge".into(),
        code: ErrorCode::Timeout,
        reason: "no progress from the arm-bridge within 5000 ms".into(),
        missing: Vec::new(),
    };
    // Out while the bridge is down: nobody hears it live.
    publish(&session, &error_key("cr1"), &error).await.unwrap();
    let _served = serve(
        &session,
        vec![
            item(&manifest_key("cr1"), &manifest("cr1", n)),
            item(&decision_key("cr1"), &decision("cr1", n)),
            item(&error_key("cr1"), &error),
        ],
    )
    .await;
    let c2 = Counters::default();
    let (t2, second) = start(&session, &a, wall(), &c2);
    wait_for(&seen, "the session given up", 20, |s| {
        s.status.iter().any(|x| x.session == "cr1" && x.abandoned())
    })
    .await;
    // Give a wrongly resumed session the time to move.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    t2.trigger();
    second.await.unwrap().unwrap();
    {
        let g = seen.lock().unwrap();
        assert_eq!(
            g.commands_of("cr1"),
            before,
            "nothing moved after the restart"
        );
        assert!(!g.complete("cr1"));
        let gave_up = g
            .status
            .iter()
            .find(|x| x.session == "cr1" && x.abandoned())
            .unwrap();
        assert!(gave_up.detail.contains("no progress from the arm-bridge"));
    }
    assert_eq!(c2.get(counters::RESUMED), 0);
    assert_eq!(c2.get(counters::ABANDONED), 1);
    // The status queryable says the same, and a third start resumes nothing.
    let c3 = Counters::default();
    let (t3, third) = start(&session, &a, wall(), &c3);
    wait_until("the third bridge ready", 10, || {
        c3.get(counters::RECOVERY_QUERIES) >= 1
    })
    .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let status = status_of(&session, "cr1").await;
    assert!(
        status.iter().all(ArmStatus::abandoned) && !status.is_empty(),
        "{status:?}"
    );
    t3.trigger();
    third.await.unwrap().unwrap();
    assert_eq!(c3.get(counters::RESUMED), 0);
    assert_eq!(seen.lock().unwrap().commands_of("cr1"), before);
}
