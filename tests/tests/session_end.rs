//! A session has one end, known to everyone (issue 13): camera-edge reports `executed` only after
//! the arm-bridge's `session_complete`, `failed` with the reason on a session error, ignores
//! samples that do not decode, asks the cell for an end it may have missed, and a camera-edge
//! killed mid-session (kill -9, a real process) is restarted on its state folder and fails the
//! session it left open loudly, or reports it executed when the cell finished it meanwhile.
//!
//! Real Zenoh on loopback; a stand-in worker (features for every frame), and the test plays
//! consensus and the arm-bridge by publishing (or serving) their messages.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use urs_bus::zenoh::Session;
use urs_bus::{BusConfig, Clock, Counters, SystemClock};
use urs_camera_edge::{CameraConfig, DispatchReport, Failure, Outcome, PreparedSession};
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, ArmState, ArmStatus, Assignment, ClusteringSpec, Decision, ErrorCode, Features,
    Inbound, Key, Method, SessionError,
};
use urs_tests::{router_hub, sample_dir, spawn_logged, urs_bin, Proc};

/// A worker that answers every frame it is given with a small feature vector.
async fn stand_in_worker(session: Session, cell: &str) -> tokio::task::JoinHandle<()> {
    let token_key = Key::Worker {
        cell: cell.into(),
        worker: "w1".into(),
        capacity: 16,
    }
    .to_string();
    let frames = session
        .declare_subscriber(select::frames_for_worker(cell, "w1"))
        .await
        .unwrap();
    let cell = cell.to_string();
    tokio::spawn(async move {
        let _token = session
            .liveliness()
            .declare_token(&token_key)
            .await
            .unwrap();
        while let Ok(s) = frames.recv_async().await {
            let Ok((_, Inbound::Frame(f))) =
                decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
            else {
                continue;
            };
            let key = Key::Features {
                cell: cell.clone(),
                session: f.session.clone(),
                worker: Some("w1".into()),
                object: f.object,
                view: f.view,
            };
            let features = Features {
                session: f.session,
                object: f.object,
                view: f.view,
                model_id: "test".into(),
                model_sha256: "00".into(),
                dim: 4,
                values: vec![f.object as f32, 1.0, 0.0, 0.5],
                worker: "w1".into(),
                capture_ns: 0,
                compute_us: 1,
            };
            urs_bus::publish(&session, &key, &features).await.unwrap();
        }
    })
}

fn decision(cell: &str, sid: &str, objects: u32) -> Decision {
    Decision {
        memory: None,
        session: sid.into(),
        cell: cell.into(),
        method: Method::SingleView,
        clustering: ClusteringSpec::default(),
        bins: 2,
        seed: 0,
        model_sha256: "00".into(),
        features_used: objects,
        assignments: (0..objects)
            .map(|object| Assignment {
                object,
                bin: object % 2,
                confidence: 1.0,
            })
            .collect(),
    }
}

fn status(sid: &str, state: ArmState, detail: &str) -> ArmStatus {
    ArmStatus {
        session: sid.into(),
        arm: "arm0".into(),
        seq: 0,
        object: 0,
        state,
        sim_time_ms: 0,
        detail: detail.into(),
        joints: [0.0; 6],
    }
}

async fn publish_decision(s: &Session, cell: &str, sid: &str, objects: u32) {
    let key = Key::Decision {
        cell: cell.into(),
        session: sid.into(),
    };
    urs_bus::publish(s, &key, &decision(cell, sid, objects))
        .await
        .unwrap();
}

async fn publish_status(s: &Session, cell: &str, st: &ArmStatus) {
    let key = Key::ArmStatus {
        cell: cell.into(),
        arm: st.arm.clone(),
    };
    urs_bus::publish(s, &key, st).await.unwrap();
}

/// Serves, as the arm-bridge does, `urs/<cell>/arm/*/status?session=<sid>`: `sid`'s latest
/// status is `session_complete` (its live status was lost). Other sessions: nothing.
async fn arm_status_queryable(hub: &Session, cell: &str, sid: &str) -> tokio::task::JoinHandle<()> {
    let q = hub
        .declare_queryable(select::arm_status(cell))
        .await
        .unwrap();
    let (cell, sid) = (cell.to_string(), sid.to_string());
    tokio::spawn(async move {
        while let Ok(query) = q.recv_async().await {
            if query.parameters().get("session") != Some(sid.as_str()) {
                continue;
            }
            let st = status(&sid, ArmState::SessionComplete, "");
            let key = format!("urs/{cell}/arm/{}/status", st.arm);
            query
                .reply(key, urs_protocol::encode(&st).unwrap())
                .await
                .unwrap();
        }
    })
}

/// Serves, as consensus does for decided sessions, `sid`'s decision (its live one was lost).
async fn decision_queryable(
    hub: &Session,
    cell: &str,
    sid: &str,
    objects: Arc<std::sync::Mutex<u32>>,
) -> tokio::task::JoinHandle<()> {
    let q = hub
        .declare_queryable(format!("urs/{cell}/session/{sid}/decision"))
        .await
        .unwrap();
    let (cell, sid) = (cell.to_string(), sid.to_string());
    tokio::spawn(async move {
        while let Ok(query) = q.recv_async().await {
            let d = decision(&cell, &sid, *objects.lock().unwrap());
            let key = format!("urs/{cell}/session/{sid}/decision");
            query
                .reply(key, urs_protocol::encode(&d).unwrap())
                .await
                .unwrap();
        }
    })
}

/// A cell on loopback: a router, an observer token (the role camera-edge requires), a worker.
struct Cell {
    cell: String,
    port: u16,
    hub: Session,
    _observer: urs_bus::zenoh::liveliness::LivelinessToken,
    _worker: tokio::task::JoinHandle<()>,
}

async fn cell(name: &str) -> Cell {
    let (port, hub) = router_hub().await;
    let observer = urs_bus::announce(&hub, name, "observer", "t")
        .await
        .unwrap();
    let worker = stand_in_worker(
        urs_bus::open(&BusConfig::loopback_peer(port))
            .await
            .unwrap(),
        name,
    )
    .await;
    Cell {
        cell: name.into(),
        port,
        hub,
        _observer: observer,
        _worker: worker,
    }
}

fn config(cell: &str, sid: &str) -> CameraConfig {
    CameraConfig {
        cell: cell.into(),
        session: Some(sid.into()),
        source: Some(sample_dir()),
        views: Some(1),
        require: vec!["observer".into()],
        query_interval_ms: 200,
        ..CameraConfig::default()
    }
}

/// Starts camera-edge's session in this process; returns it running, and the number of objects.
async fn start(
    c: &Cell,
    config: CameraConfig,
) -> (
    tokio::task::JoinHandle<DispatchReport>,
    Arc<PreparedSession>,
) {
    let clock: Arc<dyn Clock> = Arc::new(SystemClock);
    let prepared = Arc::new(urs_camera_edge::prepare_from_config(&config, &clock).unwrap());
    let camera = urs_bus::open(&BusConfig::loopback_peer(c.port))
        .await
        .unwrap();
    let p = prepared.clone();
    let run = tokio::spawn(async move {
        urs_camera_edge::run_session(&camera, &p, &config, &Counters::default())
            .await
            .unwrap()
    });
    (run, prepared)
}

/// Waits until every feature of `sid` went out (the session is featured): asks camera-edge's
/// state queryable for the acknowledgements it holds, so a feature published before this call
/// counts too (a subscription declared now could miss it).
async fn featured(c: &Cell, sid: &str, frames: usize) {
    let selector = format!("urs/{}/session/{sid}/features/*/*/*", c.cell);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(90);
    loop {
        let mut keys = std::collections::BTreeSet::new();
        if let Ok(replies) = c.hub.get(&selector).timeout(Duration::from_secs(2)).await {
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result() {
                    keys.insert(sample.key_expr().to_string());
                }
            }
        }
        if keys.len() >= frames {
            break;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "features in time: {} of {frames}",
            keys.len()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Let camera-edge take the last acknowledgement.
    tokio::time::sleep(Duration::from_millis(300)).await;
}

/// Whether camera-edge still serves `sid`'s state (its manifest).
async fn serves_state(c: &Cell, sid: &str) -> bool {
    let replies = c
        .hub
        .get(format!("urs/{}/session/{sid}/manifest", c.cell))
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let mut n = 0;
    while let Ok(r) = replies.recv_async().await {
        if r.result().is_ok() {
            n += 1;
        }
    }
    n > 0
}

async fn still_running(run: &tokio::task::JoinHandle<DispatchReport>, for_ms: u64) -> bool {
    tokio::time::sleep(Duration::from_millis(for_ms)).await;
    !run.is_finished()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn garbage_on_decision_and_error_does_not_end_the_session() {
    let c = cell("garbage").await;
    let sid = "g1";
    let (run, prepared) = start(&c, config(&c.cell, sid)).await;
    featured(&c, sid, prepared.frames.len()).await;
    let [decision_key, error_key] = select::session_outcome(&c.cell, sid);
    c.hub
        .put(&decision_key, b"not a decision".to_vec())
        .await
        .unwrap();
    c.hub.put(&error_key, vec![0xff, 0x00, 0x13]).await.unwrap();
    // A body that decodes but names another session than its key.
    let other = urs_protocol::encode(&decision(&c.cell, "someone-else", 3)).unwrap();
    c.hub.put(&decision_key, other).await.unwrap();
    assert!(
        still_running(&run, 800).await,
        "an undecodable decision/error sample ended the session"
    );
    assert!(
        serves_state(&c, sid).await,
        "the open session is still served"
    );
    let objects = prepared.manifest.objects.len() as u32;
    publish_decision(&c.hub, &c.cell, sid, objects).await;
    publish_status(&c.hub, &c.cell, &status(sid, ArmState::SessionComplete, "")).await;
    let report = tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.outcome, Outcome::Executed, "{report:?}");
    assert!(report.decided && report.executed);
    assert_eq!(urs_camera_edge::exit_code(&report), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_session_ends_executed_only_after_session_complete() {
    let c = cell("complete").await;
    let sid = "e1";
    let (run, prepared) = start(&c, config(&c.cell, sid)).await;
    featured(&c, sid, prepared.frames.len()).await;
    let objects = prepared.manifest.objects.len() as u32;
    publish_decision(&c.hub, &c.cell, sid, objects).await;
    assert!(
        still_running(&run, 800).await,
        "a decision is not an execution"
    );
    // Decided, still served until executed (a consensus restarted now can still recover it).
    assert!(
        serves_state(&c, sid).await,
        "a decided session is still served"
    );
    publish_status(&c.hub, &c.cell, &status(sid, ArmState::Done, "bin 0")).await;
    // Another session's completion is not this one's.
    publish_status(
        &c.hub,
        &c.cell,
        &status("other", ArmState::SessionComplete, ""),
    )
    .await;
    assert!(still_running(&run, 500).await, "not complete yet");
    publish_status(&c.hub, &c.cell, &status(sid, ArmState::SessionComplete, "")).await;
    let report = tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.outcome, Outcome::Executed, "{report:?}");
    assert!(report.reason.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_session_error_or_an_arm_rejection_fails_it_with_the_reason() {
    let c = cell("errors").await;
    let (run, prepared) = start(&c, config(&c.cell, "f1")).await;
    featured(&c, "f1", prepared.frames.len()).await;
    let key = Key::SessionError {
        cell: c.cell.clone(),
        session: "f1".into(),
    };
    let error = SessionError {
        session: "f1".into(),
        cell: c.cell.clone(),
        stage: "consensus".into(),
        code: ErrorCode::ClusteringFailed,
        reason: "the linkage exploded".into(),
        missing: vec![],
    };
    urs_bus::publish(&c.hub, &key, &error).await.unwrap();
    let report = tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.outcome, Outcome::Failed);
    assert_eq!(report.failure, Some(Failure::SessionError));
    assert!(report.reason.contains("the linkage exploded"), "{report:?}");
    assert_eq!(urs_camera_edge::exit_code(&report), 2);

    let (run, prepared) = start(&c, config(&c.cell, "f2")).await;
    featured(&c, "f2", prepared.frames.len()).await;
    publish_decision(
        &c.hub,
        &c.cell,
        "f2",
        prepared.manifest.objects.len() as u32,
    )
    .await;
    publish_status(
        &c.hub,
        &c.cell,
        &status("f2", ArmState::Rejected, "pose out of reach"),
    )
    .await;
    // A per-command rejection is not the end: the arm goes on with the next object.
    assert!(
        still_running(&run, 800).await,
        "a rejected command is not the session's end"
    );
    let n = prepared.manifest.objects.len();
    publish_status(
        &c.hub,
        &c.cell,
        &status("f2", ArmState::SessionComplete, &format!("{n} commands")),
    )
    .await;
    let report = tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.outcome, Outcome::Failed, "{report:?}");
    assert_eq!(report.failure, Some(Failure::ArmRejected), "{report:?}");
    assert!(
        report
            .reason
            .starts_with(&format!("1 of {n} objects not placed")),
        "{report:?}"
    );
    assert!(report.reason.contains("pose out of reach"));
    assert!(report.decided);

    // A decision refused as a whole is final at once.
    let (run, prepared) = start(&c, config(&c.cell, "f3")).await;
    featured(&c, "f3", prepared.frames.len()).await;
    publish_status(
        &c.hub,
        &c.cell,
        &status("f3", ArmState::Rejected, "refused: the arm is stopped"),
    )
    .await;
    let report = tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.failure, Some(Failure::ArmRejected), "{report:?}");
    assert!(report.reason.contains("the arm is stopped"), "{report:?}");
}

/// Consensus refused a later manifest under this session's id (another `created_ns`): the
/// session stands and ends executed.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_reuse_refusal_of_another_manifest_does_not_fail_the_session() {
    let c = cell("reuse").await;
    let sid = "r1";
    let (run, prepared) = start(&c, config(&c.cell, sid)).await;
    featured(&c, sid, prepared.frames.len()).await;
    let created = prepared.manifest.created_ns;
    let error = SessionError {
        session: sid.into(),
        cell: c.cell.clone(),
        stage: "consensus".into(),
        code: ErrorCode::InvalidInput,
        reason: format!(
            "{}{} (source other): session {sid} was already decided",
            urs_protocol::REUSED_ID_PREFIX,
            created + 1
        ),
        missing: vec![],
    };
    let key = Key::SessionError {
        cell: c.cell.clone(),
        session: sid.into(),
    };
    urs_bus::publish(&c.hub, &key, &error).await.unwrap();
    assert!(
        still_running(&run, 800).await,
        "a reuse refusal of another manifest does not end this session"
    );
    publish_decision(&c.hub, &c.cell, sid, prepared.manifest.objects.len() as u32).await;
    publish_status(&c.hub, &c.cell, &status(sid, ArmState::SessionComplete, "")).await;
    let report = tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.outcome, Outcome::Executed, "{report:?}");
}

/// An emergency stop mid-session (a failed command, then `emergency_stop`) is not the end: the
/// arm resumes after a reset, and the session ends executed at `session_complete`.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_estop_mid_session_then_a_reset_ends_executed() {
    let c = cell("estop").await;
    let sid = "x1";
    let (run, prepared) = start(&c, config(&c.cell, sid)).await;
    featured(&c, sid, prepared.frames.len()).await;
    publish_decision(&c.hub, &c.cell, sid, prepared.manifest.objects.len() as u32).await;
    publish_status(&c.hub, &c.cell, &status(sid, ArmState::Done, "bin 0")).await;
    publish_status(
        &c.hub,
        &c.cell,
        &status(sid, ArmState::Failed, "emergency stop: operator"),
    )
    .await;
    publish_status(
        &c.hub,
        &c.cell,
        &status(sid, ArmState::EmergencyStop, "operator"),
    )
    .await;
    assert!(
        still_running(&run, 800).await,
        "an emergency stop is not the session's end"
    );
    publish_status(&c.hub, &c.cell, &status(sid, ArmState::Reset, "")).await;
    publish_status(&c.hub, &c.cell, &status(sid, ArmState::Done, "bin 1")).await;
    publish_status(&c.hub, &c.cell, &status(sid, ArmState::SessionComplete, "")).await;
    let report = tokio::time::timeout(Duration::from_secs(10), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.outcome, Outcome::Executed, "{report:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_end_published_while_unheard_is_asked_for_and_a_deadline_fails_loudly() {
    let c = cell("asked").await;
    let objects = Arc::new(std::sync::Mutex::new(0u32));
    // Stand-ins of consensus's decided sessions and the arm-bridge's status queryable, answering
    // for session a1 only: the live messages were lost.
    let _consensus = decision_queryable(&c.hub, &c.cell, "a1", objects.clone()).await;
    let _arm = arm_status_queryable(&c.hub, &c.cell, "a1").await;
    let (run, prepared) = start(&c, config(&c.cell, "a1")).await;
    *objects.lock().unwrap() = prepared.manifest.objects.len() as u32;
    let report = tokio::time::timeout(Duration::from_secs(60), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.outcome, Outcome::Executed, "{report:?}");
    assert!(report.decided);

    // Nobody answers for a2: it times out at camera-edge's deadline, and says so to the cell.
    let errors = c
        .hub
        .declare_subscriber(select::session_errors(&c.cell))
        .await
        .unwrap();
    let (run, _) = start(
        &c,
        CameraConfig {
            decision_wait_ms: 1_000,
            ..config(&c.cell, "a2")
        },
    )
    .await;
    let report = tokio::time::timeout(Duration::from_secs(60), run)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(report.failure, Some(Failure::Timeout), "{report:?}");
    assert_eq!(urs_camera_edge::exit_code(&report), 3);
    let s = tokio::time::timeout(Duration::from_secs(5), errors.recv_async())
        .await
        .unwrap()
        .unwrap();
    let Ok((_, Inbound::SessionError(e))) =
        decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
    else {
        panic!("not a session error")
    };
    assert_eq!(
        (e.session.as_str(), e.stage.as_str()),
        ("a2", "camera-edge")
    );
}

fn camera_edge(c: &Cell, sid: &str, state: &Path, log: &Path) -> Proc {
    let args: Vec<String> = [
        "node",
        "camera-edge",
        "--connect",
        &format!("tcp/127.0.0.1:{}", c.port),
        "--cell",
        &c.cell,
        "--session",
        sid,
        "--source",
        &sample_dir().display().to_string(),
        "--views",
        "1",
        "--require",
        "observer",
        "--state-dir",
        &state.display().to_string(),
        "--query-interval-ms",
        "300",
        "--decision-wait-ms",
        "5000",
    ]
    .map(String::from)
    .to_vec();
    spawn_logged(&urs_bin(), &args, log, "info,zenoh=warn")
}

/// Runs camera-edge as a process until its manifest is out, then kills it with SIGKILL.
async fn start_and_kill(c: &Cell, sid: &str, state: &Path, log: &Path) {
    let manifests = c
        .hub
        .declare_subscriber(format!("urs/{}/session/{sid}/manifest", c.cell))
        .await
        .unwrap();
    let mut p = camera_edge(c, sid, state, log);
    tokio::time::timeout(Duration::from_secs(60), manifests.recv_async())
        .await
        .expect("the manifest in time")
        .unwrap();
    p.child.kill().unwrap(); // SIGKILL
    p.child.wait().unwrap();
    assert!(
        state.join(&c.cell).join(format!("{sid}.open")).is_file(),
        "the open session is recorded"
    );
}

fn report_of(p: &mut Proc) -> serde_json::Value {
    use std::io::Read;
    let mut out = String::new();
    p.child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let line = out
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("no report ({e}): {out:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_killed_camera_edge_fails_its_open_session_loudly_on_restart() {
    let c = cell("killed").await;
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    // Killed as soon as its manifest is out: mid-session.
    let errors = c
        .hub
        .declare_subscriber(select::session_errors(&c.cell))
        .await
        .unwrap();
    // An operator following k1 (`urs watch`) sees its real end.
    let watch_args: Vec<String> = [
        "watch",
        "--connect",
        &format!("tcp/127.0.0.1:{}", c.port),
        "--cell",
        &c.cell,
        "--session",
        "k1-held",
        "--json",
        "--timeout-s",
        "90",
    ]
    .map(String::from)
    .to_vec();
    let mut watch = spawn_logged(
        &urs_bin(),
        &watch_args,
        &dir.path().join("watch.log"),
        "warn",
    );
    start_and_kill(&c, "k1-held", &state, &dir.path().join("k1.log")).await;

    // Restarted on the same state folder for the next batch, k2: the cell is asked about k1,
    // knows nothing, and k1 is failed loudly; k2 runs (and is completed by the stand-ins).
    let mut p = camera_edge(&c, "k2", &state, &dir.path().join("k2.log"));
    let s = tokio::time::timeout(Duration::from_secs(60), errors.recv_async())
        .await
        .expect("a session error for the session left open")
        .unwrap();
    let Ok((_, Inbound::SessionError(e))) =
        decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
    else {
        panic!("not a session error")
    };
    assert_eq!(e.session, "k1-held");
    assert_eq!(e.stage, "camera-edge");
    assert!(
        e.reason.contains(urs_camera_edge::session::RESTARTED),
        "{e:?}"
    );
    let exit = watch
        .wait_exit(Duration::from_secs(10))
        .expect("urs watch ends with the session");
    assert_eq!(exit.code(), Some(2), "urs watch: a failed session");
    let mut out = String::new();
    std::io::Read::read_to_string(&mut watch.child.stdout.take().unwrap(), &mut out).unwrap();
    let end: serde_json::Value = out
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v["event"] == "end")
        .unwrap_or_else(|| panic!("no end line: {out}"));
    assert_eq!(end["outcome"], "failed", "{end}");
    assert!(
        end["reason"]
            .as_str()
            .unwrap()
            .contains("restarted mid-session"),
        "{end}"
    );
    let features = c
        .hub
        .declare_subscriber(format!("urs/{}/session/k2/features/*/*/*", c.cell))
        .await
        .unwrap();
    tokio::time::timeout(Duration::from_secs(60), features.recv_async())
        .await
        .unwrap()
        .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    publish_decision(&c.hub, &c.cell, "k2", 28).await;
    publish_status(
        &c.hub,
        &c.cell,
        &status("k2", ArmState::SessionComplete, ""),
    )
    .await;
    let exit = p
        .wait_exit(Duration::from_secs(30))
        .expect("k2's camera-edge exits");
    let report = report_of(&mut p);
    assert_eq!(exit.code(), Some(0), "{report}");
    assert_eq!(report["outcome"], "executed", "{report}");
    assert_eq!(report["recovered"][0]["session"], "k1-held", "{report}");
    assert_eq!(report["recovered"][0]["outcome"], "failed", "{report}");
    assert_eq!(report["recovered"][0]["error_published"], true, "{report}");
    let log = std::fs::read_to_string(dir.path().join("k2.log")).unwrap();
    assert!(log.contains("restarted mid-session"), "{log}");
    assert!(!state.join(&c.cell).join("k1-held.open").exists());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_session_executed_while_camera_edge_was_down_is_reported_executed() {
    let c = cell("killed-done").await;
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    start_and_kill(&c, "x1", &state, &dir.path().join("x1.log")).await;
    // The arm-bridge completed x1 meanwhile (its status queryable says so).
    let _arm = arm_status_queryable(&c.hub, &c.cell, "x1").await;
    let errors = c
        .hub
        .declare_subscriber(select::session_errors(&c.cell))
        .await
        .unwrap();
    // The next batch's camera-edge: no decision comes for x2, so it times out (exit 3) — but x1
    // is reported executed, with no error.
    let mut p = camera_edge(&c, "x2", &state, &dir.path().join("x2.log"));
    let exit = p
        .wait_exit(Duration::from_secs(60))
        .expect("x2's camera-edge exits");
    let report = report_of(&mut p);
    assert_eq!(exit.code(), Some(3), "{report}");
    assert_eq!(report["recovered"][0]["session"], "x1", "{report}");
    assert_eq!(report["recovered"][0]["outcome"], "executed", "{report}");
    while let Ok(Some(s)) = errors.try_recv() {
        let Ok((_, Inbound::SessionError(e))) =
            decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
        else {
            continue;
        };
        assert_ne!(e.session, "x1", "an executed session was failed: {e:?}");
    }
}

/// The arm-bridge as a `urs node` process on cell `cell` (simulated arm at a tenth of real time,
/// so a session of a few picks takes seconds), on journal `journal`.
fn arm_bridge(port: u16, cell: &str, journal: &Path, log: &Path) -> Proc {
    let args: Vec<String> = [
        "node",
        "arm-bridge",
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "--cell",
        cell,
        "--journal",
        &journal.display().to_string(),
        "--time-scale",
        "0.1",
    ]
    .map(String::from)
    .to_vec();
    spawn_logged(&urs_bin(), &args, log, "info,zenoh=warn")
}

/// The arm-bridge's answer to `urs/<cell>/arm/*/status?session=<sid>`, if any.
async fn queried_status(hub: &Session, cell: &str, sid: &str) -> Option<ArmStatus> {
    let replies = hub
        .get(format!("{}?session={sid}", select::arm_status(cell)))
        .timeout(Duration::from_secs(3))
        .await
        .unwrap();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            if let Ok((_, Inbound::ArmStatus(st))) =
                decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
            {
                return Some(st);
            }
        }
    }
    None
}

/// A session error published by consensus while the arm-bridge (a real process, simulated arm)
/// executes the session stops the arm before its next pick: the picks done before it stay done
/// (each commanded once), the rest are never commanded, the bridge reports the session `failed`
/// with the reason (published, and answered by its status queryable), and a bridge killed -9 and
/// restarted on the same journal does not resume it and still answers `failed`. On the main
/// before this test, the bridge finished the session (8 picks, `session_complete`).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_session_error_mid_execution_stops_the_arm_with_the_rest_not_picked() {
    let started = std::time::Instant::now();
    let cell = "midfail";
    let sid = "mf1";
    let (port, hub) = router_hub().await;
    let dir = tempfile::tempdir().unwrap();
    let journal = dir.path().join("arm.journal");
    let statuses = hub
        .declare_subscriber(format!("urs/{cell}/arm/arm0/status"))
        .await
        .unwrap();
    let commands = hub
        .declare_subscriber(format!("urs/{cell}/arm/arm0/command"))
        .await
        .unwrap();
    let roles = [urs_bus::roles::ARM_BRIDGE.to_string()];
    let mut bridge = arm_bridge(port, cell, &journal, &dir.path().join("arm1.log"));
    urs_bus::wait_for_roles(&hub, cell, &roles, Duration::from_secs(30))
        .await
        .unwrap();
    // Eight reachable objects, two bins: consensus's decision is played by the test.
    let objects: Vec<urs_protocol::ObjectSpec> = (0..8u32)
        .map(|id| urs_protocol::ObjectSpec {
            id,
            views: 1,
            pose: urs_protocol::Pose {
                x_m: 0.4 + 0.1 * f64::from(id % 2),
                y_m: -0.2 + 0.1 * f64::from(id / 2),
                z_m: 0.0,
                yaw_rad: 0.0,
            },
            label: None,
        })
        .collect();
    let manifest = urs_protocol::SessionManifest {
        session: sid.into(),
        cell: cell.into(),
        created_ns: 1,
        source: "test".into(),
        bins: 2,
        seed: 0,
        clustering: ClusteringSpec::default(),
        objects,
        feature_space: None,
    };
    let mkey = Key::Manifest {
        cell: cell.into(),
        session: sid.into(),
    };
    urs_bus::publish(&hub, &mkey, &manifest).await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    publish_decision(&hub, cell, sid, 8).await;
    // Two picks done, then the session fails elsewhere (consensus gives it up, say).
    let mut seen: Vec<ArmStatus> = Vec::new();
    let next = |seen: &mut Vec<ArmStatus>, s: urs_bus::zenoh::sample::Sample| {
        if let Ok((_, Inbound::ArmStatus(st))) =
            decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
        {
            seen.push(st);
        }
    };
    let done = |seen: &[ArmStatus]| {
        seen.iter()
            .filter(|s| s.session == sid && s.state == ArmState::Done)
            .count()
    };
    while done(&seen) < 2 {
        let s = tokio::time::timeout(Duration::from_secs(30), statuses.recv_async())
            .await
            .expect("two picks in time")
            .unwrap();
        next(&mut seen, s);
    }
    let error = SessionError {
        session: sid.into(),
        cell: cell.into(),
        stage: "consensus".into(),
        code: ErrorCode::Timeout,
        reason: "the batch was given up by the operator".into(),
        missing: Vec::new(),
    };
    let ekey = Key::SessionError {
        cell: cell.into(),
        session: sid.into(),
    };
    urs_bus::publish(&hub, &ekey, &error).await.unwrap();
    let failed = loop {
        let s = tokio::time::timeout(Duration::from_secs(15), statuses.recv_async())
            .await
            .expect("the session reported failed")
            .unwrap();
        next(&mut seen, s);
        let last = seen.last().unwrap();
        assert_ne!(
            last.state,
            ArmState::SessionComplete,
            "the session was finished: {seen:#?}"
        );
        if last.state == ArmState::Failed {
            break last.clone();
        }
    };
    assert!(
        failed
            .detail
            .starts_with("session failed: consensus (Timeout): the batch was given up"),
        "{failed:?}"
    );
    // Nothing moves after it.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    while let Ok(Some(s)) = statuses.try_recv() {
        next(&mut seen, s);
    }
    let picked: Vec<u32> = seen
        .iter()
        .filter(|s| s.state == ArmState::Done)
        .map(|s| s.object)
        .collect();
    let mut commanded = Vec::new();
    while let Ok(Some(s)) = commands.try_recv() {
        if let Ok((_, Inbound::ArmCommand(c))) =
            decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
        {
            commanded.push(c.object);
        }
    }
    assert!(
        (2..8).contains(&picked.len()),
        "some picks done, not all: {picked:?}"
    );
    assert_eq!(
        commanded, picked,
        "each pick commanded once, the rest never"
    );
    assert_eq!(
        seen.iter()
            .filter(|s| s.state != ArmState::Started && s.state != ArmState::Picked)
            .count(),
        picked.len() + 1,
        "nothing after the failure: {seen:#?}"
    );
    assert!(
        !picked.contains(&failed.object),
        "stopped before the next pick: {failed:?}"
    );
    let answered = queried_status(&hub, cell, sid)
        .await
        .expect("a status answer");
    assert_eq!(
        (answered.state, &answered.detail),
        (ArmState::Failed, &failed.detail)
    );

    // A crash and a restart on the same journal: the session is not resumed.
    bridge.child.kill().unwrap();
    bridge.child.wait().unwrap();
    let _bridge = arm_bridge(port, cell, &journal, &dir.path().join("arm2.log"));
    urs_bus::wait_for_roles(&hub, cell, &roles, Duration::from_secs(30))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert!(
        matches!(commands.try_recv(), Ok(None)),
        "a restarted bridge moved the arm"
    );
    let answered = queried_status(&hub, cell, sid)
        .await
        .expect("a status answer");
    assert_eq!(
        (answered.state, &answered.detail),
        (ArmState::Failed, &failed.detail)
    );
    let log = std::fs::read_to_string(dir.path().join("arm2.log")).unwrap();
    assert!(!log.contains("resuming"), "{log}");
    eprintln!("wall time {:?}", started.elapsed());
}
