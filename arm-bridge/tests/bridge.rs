//! The arm-bridge on a real Zenoh session (loopback): a full session through the UR driver
//! against an in-process fake UR controller speaking URScript and RTDE bytes over TCP, the
//! emergency stop, and a restart that resumes without repeating finished picks.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpListener;
use urs_arm_bridge::drivers::rtde::{self, DataType, Origin, Package};
use urs_arm_bridge::drivers::ur::{RobotState, UrArm, UrConfig, OUTPUTS};
use urs_arm_bridge::kinematics::{position_error, top_down};
use urs_arm_bridge::{
    counters, sim_arm, Arm, ArmConfig, Driver, Joints, Limits, Planner, Segment, SimArm,
};
use urs_bus::zenoh::Session;
use urs_bus::{publish, BusConfig, Counters, SharedClock, SystemClock};
use urs_protocol::{
    decode_keyed, ArmCommand, ArmState, ArmStatus, Assignment, ClusteringSpec, Decision, EStop,
    Inbound, Key, Method, ObjectSpec, Pose, SessionError, SessionManifest,
};

const CELL: &str = "armtest";

fn pose(x: f64, y: f64, yaw: f64) -> Pose {
    Pose {
        x_m: x,
        y_m: y,
        z_m: 0.0,
        yaw_rad: yaw,
    }
}

fn manifest(session: &str, poses: &[Pose], bins: u32) -> SessionManifest {
    SessionManifest {
        session: session.into(),
        cell: CELL.into(),
        created_ns: 1,
        source: "test".into(),
        bins,
        seed: 3,
        clustering: ClusteringSpec::default(),
        objects: poses
            .iter()
            .enumerate()
            .map(|(i, p)| ObjectSpec {
                id: i as u32,
                views: 1,
                pose: *p,
                label: None,
            })
            .collect(),
        feature_space: None,
    }
}

fn decision(session: &str, n: u32, bins: u32) -> Decision {
    Decision {
        memory: None,
        session: session.into(),
        cell: CELL.into(),
        method: Method::SingleView,
        clustering: ClusteringSpec::default(),
        bins,
        seed: 3,
        model_sha256: "00".into(),
        features_used: n,
        assignments: (0..n)
            .map(|object| Assignment {
                object,
                bin: object % bins,
                confidence: 1.0,
            })
            .collect(),
    }
}

/// The bridge's configuration in the test cell (the defaults of `urs node arm-bridge` otherwise).
fn config() -> ArmConfig {
    ArmConfig {
        cell: CELL.into(),
        ..ArmConfig::default()
    }
}

fn wall() -> SharedClock {
    SystemClock::shared()
}

/// Everything the bridge published.
#[derive(Default, Debug)]
struct Seen {
    commands: Vec<ArmCommand>,
    status: Vec<ArmStatus>,
    errors: Vec<SessionError>,
    configs: Vec<urs_protocol::NodeConfig>,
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
                Ok((_, Inbound::NodeConfig(c))) => g.configs.push(c),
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
            seen.lock().unwrap().status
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

async fn put<M: urs_protocol::Message>(session: &Session, key: Key, m: &M) {
    publish(session, &key, m).await.unwrap();
}

async fn start_session(session: &Session, sid: &str, poses: &[Pose], bins: u32) {
    put(
        session,
        Key::Manifest {
            cell: CELL.into(),
            session: sid.into(),
        },
        &manifest(sid, poses, bins),
    )
    .await;
    send_decision(session, sid, poses.len() as u32, bins).await;
}

async fn send_decision(session: &Session, sid: &str, n: u32, bins: u32) {
    put(
        session,
        Key::Decision {
            cell: CELL.into(),
            session: sid.into(),
        },
        &decision(sid, n, bins),
    )
    .await;
}

async fn estop(session: &Session, engaged: bool, reason: &str) {
    put(
        session,
        Key::EStop {
            cell: CELL.into(),
            arm: "arm0".into(),
        },
        &EStop {
            arm: "arm0".into(),
            engaged,
            reason: reason.into(),
            sent_ns: 0,
        },
    )
    .await;
}

fn done_objects(seen: &Seen, sid: &str) -> Vec<u32> {
    seen.status
        .iter()
        .filter(|s| s.session == sid && s.state == ArmState::Done)
        .map(|s| s.object)
        .collect()
}

fn complete(seen: &Seen, sid: &str) -> bool {
    seen.status
        .iter()
        .any(|s| s.session == sid && s.state == ArmState::SessionComplete)
}

// ---------------------------------------------------------------------------------------------
// The fake UR controller.

#[derive(Debug, Clone, PartialEq)]
enum Action {
    Move { target: Joints, a: f64, v: f64 },
    Digital { output: u8, on: bool },
    Sleep(f64),
    Stop,
}

/// What the fake controller received, and its simulated robot.
#[derive(Default)]
struct FakeState {
    programs: Vec<String>,
    moves: Vec<Joints>,
    grips: Vec<bool>,
    stops: usize,
    errors: Vec<String>,
    robot: RobotState,
    queue: VecDeque<Action>,
    current: Option<(Segment, f64)>,
    sleep_until: Option<f64>,
}

fn parse_program(text: &str) -> Result<Vec<Action>, String> {
    let mut out = Vec::new();
    for line in text.lines().map(str::trim) {
        if line.starts_with("def ") || line == "end" || line.is_empty() {
            continue;
        }
        if let Some(rest) = line.strip_prefix("movej(") {
            let open = rest.find('[').ok_or("movej without a joint list")?;
            let close = rest.find(']').ok_or("movej without a joint list")?;
            let q: Vec<f64> = rest[open + 1..close]
                .split(',')
                .map(|v| v.trim().parse::<f64>().map_err(|e| e.to_string()))
                .collect::<Result<_, _>>()?;
            let q: Joints = q.try_into().map_err(|_| "not 6 joints".to_string())?;
            let arg = |name: &str| -> Result<f64, String> {
                let i = rest[close..]
                    .find(&format!("{name}="))
                    .ok_or(format!("movej without {name}"))?;
                let tail = &rest[close + i + name.len() + 1..];
                let end = tail.find([',', ')']).ok_or("unterminated")?;
                tail[..end].trim().parse::<f64>().map_err(|e| e.to_string())
            };
            out.push(Action::Move {
                target: q,
                a: arg("a")?,
                v: arg("v")?,
            });
        } else if let Some(rest) = line.strip_prefix("set_standard_digital_out(") {
            let (n, v) = rest
                .trim_end_matches(')')
                .split_once(',')
                .ok_or("bad args")?;
            out.push(Action::Digital {
                output: n.trim().parse().map_err(|_| "bad output")?,
                on: v.trim() == "True",
            });
        } else if let Some(rest) = line.strip_prefix("sleep(") {
            out.push(Action::Sleep(
                rest.trim_end_matches(')')
                    .parse()
                    .map_err(|_| "bad sleep")?,
            ));
        } else if line.starts_with("stopj(") {
            out.push(Action::Stop);
        } else {
            return Err(format!("unknown URScript line {line:?}"));
        }
    }
    Ok(out)
}

/// Advances the simulated robot by `dt` seconds of controller time.
fn step(st: &mut FakeState, dt: f64) {
    st.robot.timestamp += dt;
    let now = st.robot.timestamp;
    loop {
        if let Some((seg, t0)) = &st.current {
            let (q, qd, _) = seg.sample(now - t0);
            st.robot.q = q;
            st.robot.qd = qd;
            if now - t0 >= seg.duration_s() {
                st.robot.qd = [0.0; 6];
                st.current = None;
            } else {
                return;
            }
        }
        if let Some(until) = st.sleep_until {
            if now < until {
                return;
            }
            st.sleep_until = None;
        }
        let Some(action) = st.queue.pop_front() else {
            st.robot.runtime_state = 1;
            return;
        };
        st.robot.runtime_state = 2;
        match action {
            Action::Move { target, a, v } => {
                st.moves.push(target);
                let seg = Segment::new("fake", st.robot.q, target, &Limits::uniform(v, a));
                st.current = Some((seg, now));
            }
            Action::Digital { output, on } => {
                st.grips.push(on);
                if on {
                    st.robot.digital_out |= 1 << output;
                } else {
                    st.robot.digital_out &= !(1 << output);
                }
            }
            Action::Sleep(s) => st.sleep_until = Some(now + s),
            Action::Stop => {
                st.stops += 1;
                st.robot.qd = [0.0; 6];
            }
        }
    }
}

struct FakeController {
    state: Arc<Mutex<FakeState>>,
    script_port: u16,
    rtde_port: u16,
}

/// Starts the fake controller on two ephemeral loopback ports; controller time runs `speedup`
/// times faster than the wall clock.
async fn fake_controller(home: Joints, speedup: f64) -> FakeController {
    let state = Arc::new(Mutex::new(FakeState {
        robot: RobotState {
            timestamp: 1000.0,
            q: home,
            runtime_state: 1,
            ..RobotState::default()
        },
        ..FakeState::default()
    }));
    let script = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let rtde_l = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let (script_port, rtde_port) = (
        script.local_addr().unwrap().port(),
        rtde_l.local_addr().unwrap().port(),
    );
    // The robot's clock.
    let st = state.clone();
    tokio::spawn(async move {
        let tick = Duration::from_millis(2);
        loop {
            tokio::time::sleep(tick).await;
            step(&mut st.lock().unwrap(), tick.as_secs_f64() * speedup);
        }
    });
    // The secondary interface: each `def ... end` program replaces the running one.
    let st = state.clone();
    tokio::spawn(async move {
        while let Ok((sock, _)) = script.accept().await {
            let st = st.clone();
            tokio::spawn(async move {
                let mut lines = BufReader::new(sock).lines();
                let mut program = String::new();
                while let Ok(Some(line)) = lines.next_line().await {
                    program.push_str(&line);
                    program.push('\n');
                    if line.trim() == "end" {
                        let mut g = st.lock().unwrap();
                        g.programs.push(program.clone());
                        match parse_program(&program) {
                            Ok(actions) => {
                                g.queue = actions.into();
                                g.current = None;
                                g.sleep_until = None;
                                g.robot.qd = [0.0; 6];
                            }
                            Err(e) => g.errors.push(e),
                        }
                        program.clear();
                    }
                }
            });
        }
    });
    // RTDE: the handshake, then data packages at 500 Hz (wall clock).
    let st = state.clone();
    tokio::spawn(async move {
        while let Ok((sock, _)) = rtde_l.accept().await {
            let st = st.clone();
            tokio::spawn(async move {
                let (mut rd, mut wr) = sock.into_split();
                let types: Vec<DataType> = OUTPUTS.iter().map(|(_, t)| *t).collect();
                loop {
                    let pkg = match rtde::read_package(&mut rd, Origin::Client).await {
                        Ok(p) => p,
                        Err(_) => return,
                    };
                    let reply = match pkg {
                        Package::RequestProtocolVersion(v) => {
                            Package::ProtocolVersionAccepted(v == 2)
                        }
                        Package::GetControllerVersion => Package::ControllerVersion {
                            major: 5,
                            minor: 11,
                            bugfix: 0,
                            build: 108,
                        },
                        Package::SetupOutputs { variables, .. } => {
                            let types: Vec<String> = variables
                                .iter()
                                .map(|v| {
                                    OUTPUTS
                                        .iter()
                                        .find(|(n, _)| n == v)
                                        .map_or("NOT_FOUND", |(_, t)| t.name())
                                        .to_string()
                                })
                                .collect();
                            let ok = types.iter().all(|t| t != "NOT_FOUND");
                            Package::OutputsSetup {
                                recipe: u8::from(ok),
                                types,
                            }
                        }
                        Package::Start => {
                            wr.write_all(&Package::Started(true).encode().unwrap())
                                .await
                                .unwrap();
                            loop {
                                tokio::time::sleep(Duration::from_millis(2)).await;
                                let robot = st.lock().unwrap().robot;
                                let payload =
                                    rtde::encode_values(&types, &robot.to_values()).unwrap();
                                let bytes = Package::Data { recipe: 1, payload }.encode().unwrap();
                                if wr.write_all(&bytes).await.is_err() {
                                    return;
                                }
                            }
                        }
                        other => {
                            st.lock()
                                .unwrap()
                                .errors
                                .push(format!("unexpected {other:?}"));
                            return;
                        }
                    };
                    wr.write_all(&reply.encode().unwrap()).await.unwrap();
                }
            });
        }
    });
    FakeController {
        state,
        script_port,
        rtde_port,
    }
}

// ---------------------------------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_session_runs_through_the_ur_driver_against_a_fake_controller() {
    let home = Planner::default().home();
    let fake = fake_controller(home, 20.0).await;
    let arm = UrArm::connect(&UrConfig::new(
        "127.0.0.1",
        fake.script_port,
        fake.rtde_port,
    ))
    .await
    .unwrap();
    assert_eq!(arm.joints(), home);
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let c = Counters::default();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let bridge = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        ArmConfig {
            driver: Driver::Ur,
            ..config()
        },
        Box::new(arm),
        wall(),
        c.clone(),
        shutdown,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    let poses = [
        pose(0.4, -0.2, 0.3),
        pose(0.55, 0.1, -0.8),
        pose(0.35, 0.25, 1.2),
    ];
    start_session(&session, "ur1", &poses, 2).await;
    wait_for(&seen, "the session to complete", 60, |s| complete(s, "ur1")).await;
    trigger.trigger();
    bridge.await.unwrap().unwrap();

    let seen = seen.lock().unwrap();
    assert_eq!(done_objects(&seen, "ur1"), vec![0, 1, 2]);
    assert_eq!(c.get(counters::EXECUTED), 3);
    let fake = fake.state.lock().unwrap();
    assert!(fake.errors.is_empty(), "{:?}", fake.errors);
    // Every joint target the bridge published is exactly what the controller was told to reach.
    let published: Vec<Joints> = seen
        .commands
        .iter()
        .flat_map(|c| c.joints.clone())
        .collect();
    assert_eq!(published.len(), 15);
    assert_eq!(fake.moves.len(), 15);
    for (a, b) in published.iter().zip(fake.moves.iter()) {
        for j in 0..6 {
            assert!((a[j] - b[j]).abs() < 1e-6, "{a:?} vs {b:?}");
        }
    }
    assert_eq!(fake.grips, vec![true, false, true, false, true, false]);
    // The controller's arm really went there: its joints at each pick put the tool on the object.
    let planner = Planner::default();
    let bins = config().bin_poses(2).unwrap();
    for (i, cmd) in seen.commands.iter().enumerate() {
        let at_pick = planner.kinematics.forward(&cmd.joints[1]);
        assert!(position_error(&at_pick, &top_down(&poses[i])) < 1e-4);
        let at_bin = planner.kinematics.forward(&cmd.joints[3]);
        assert!(position_error(&at_bin, &top_down(&bins[cmd.bin as usize])) < 1e-4);
    }
    let last = seen.commands.last().unwrap().joints[4];
    for (q, t) in fake.robot.q.iter().zip(last.iter()) {
        assert!((q - t).abs() < 1e-3);
    }
    // The bridge reports the controller's clock: the planned motion, near enough.
    let planned: u64 = seen.commands.iter().map(|c| c.motion_ms).sum();
    let reported = seen.status.last().unwrap().sim_time_ms;
    assert!(
        reported as f64 >= planned as f64 * 0.95
            && (reported as f64) < planned as f64 * 1.5 + 500.0,
        "controller time {reported} ms, planned {planned} ms"
    );
    eprintln!(
        "ur session: {} programs, planned {planned} ms, controller time {reported} ms",
        fake.programs.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_emergency_stop_halts_at_once_and_refuses_work_until_reset() {
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let c = Counters::default();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    // Real time: one simulated second per 0.2 s, so the stop lands mid-motion.
    let a = ArmConfig {
        time_scale: 0.2,
        ..config()
    };
    let arm = Box::new(sim_arm(&a).unwrap());
    let bridge = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a,
        arm,
        wall(),
        c.clone(),
        shutdown,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    let poses = [
        pose(0.4, -0.2, 0.0),
        pose(0.5, 0.1, 0.0),
        pose(0.6, -0.3, 0.0),
    ];
    start_session(&session, "es1", &poses, 2).await;
    wait_for(&seen, "the first pick", 30, |s| {
        done_objects(s, "es1") == [0]
    })
    .await;
    wait_for(&seen, "the second command to start", 30, |s| {
        s.status
            .iter()
            .any(|x| x.object == 1 && x.state == ArmState::Started)
    })
    .await;
    let pressed = tokio::time::Instant::now();
    estop(&session, true, "operator pressed the button").await;
    wait_for(&seen, "the halt", 5, |s| {
        s.status
            .iter()
            .any(|x| x.state == ArmState::Failed && x.detail.contains("emergency stop"))
    })
    .await;
    let reaction = pressed.elapsed();
    assert!(
        reaction < Duration::from_millis(500),
        "halted after {reaction:?}"
    );
    wait_for(&seen, "the e-stop status", 5, |s| {
        s.status.iter().any(|x| x.state == ArmState::EmergencyStop)
    })
    .await;
    {
        let g = seen.lock().unwrap();
        let halted = g
            .status
            .iter()
            .find(|x| x.state == ArmState::Failed)
            .unwrap();
        let cmd = &g.commands[1];
        // Stopped part way: neither where it started nor at the end of the move.
        assert_ne!(Some(&halted.joints), cmd.joints.last());
        assert!(g
            .errors
            .iter()
            .any(|e| e.reason.contains("halted at command 1")));
    }
    // Nothing moves while stopped, and a decision is refused with a reason.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let before = seen.lock().unwrap().status.len();
    send_decision(&session, "es1", 3, 2).await;
    wait_for(&seen, "the refusal", 5, |s| {
        s.errors
            .iter()
            .any(|e| e.reason.contains("emergency-stopped"))
    })
    .await;
    assert_eq!(
        seen.lock().unwrap().status.len(),
        before,
        "no motion while stopped"
    );
    assert_eq!(c.get(counters::REFUSED_STOPPED), 1);
    // Reset, send again: the session resumes at the interrupted command, and no pick repeats.
    estop(&session, false, "").await;
    wait_for(&seen, "the reset", 5, |s| {
        s.status.iter().any(|x| x.state == ArmState::Reset)
    })
    .await;
    send_decision(&session, "es1", 3, 2).await;
    wait_for(&seen, "completion", 60, |s| complete(s, "es1")).await;
    trigger.trigger();
    bridge.await.unwrap().unwrap();
    assert_eq!(done_objects(&seen.lock().unwrap(), "es1"), vec![0, 1, 2]);
    assert_eq!(c.get(counters::ESTOPS), 1);
    assert_eq!(c.get(counters::HALTED), 1);
    assert_eq!(c.get(counters::EXECUTED), 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_bridge_resumes_without_repeating_finished_picks() {
    let dir = tempfile::tempdir().unwrap();
    let journal = dir.path().join("arm.journal");
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let poses = [
        pose(0.4, -0.2, 0.0),
        pose(0.5, 0.1, 0.0),
        pose(0.6, -0.3, 0.0),
        pose(0.45, 0.3, 0.0),
    ];
    // First bridge: killed (its task aborted, as by a crash) after two picks.
    let a = ArmConfig {
        time_scale: 0.1,
        journal: Some(journal.clone()),
        ..config()
    };
    let (_t1, sd1) = urs_bus::shutdown_pair();
    let first = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        Counters::default(),
        sd1,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    start_session(&session, "rs1", &poses, 2).await;
    wait_for(&seen, "two picks", 30, |s| {
        done_objects(s, "rs1").len() == 2
    })
    .await;
    first.abort();
    let _ = first.await;
    let after_crash = done_objects(&seen.lock().unwrap(), "rs1");
    assert_eq!(after_crash, vec![0, 1]);
    // Second bridge on the same journal: it resumes the session from the journal by itself.
    let c = Counters::default();
    let (t2, sd2) = urs_bus::shutdown_pair();
    let second = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(SimArm::new(Planner::default().home(), 0.1)),
        wall(),
        c.clone(),
        sd2,
    ));
    wait_for(&seen, "completion", 60, |s| complete(s, "rs1")).await;
    assert_eq!(c.get(counters::RESUMED), 1);
    // And another copy of the decision (with its manifest) moves nothing.
    start_session(&session, "rs1", &poses, 2).await;
    send_decision(&session, "rs1", 4, 2).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    t2.trigger();
    second.await.unwrap().unwrap();
    let g = seen.lock().unwrap();
    let mut done = done_objects(&g, "rs1");
    // Object 2 may have been mid-motion at the crash: it is done once, after the restart.
    done.sort_unstable();
    assert_eq!(
        done,
        vec![0, 1, 2, 3],
        "each pick exactly once: {:#?}",
        g.status
            .iter()
            .filter(|s| s.state != ArmState::Started)
            .map(|s| (s.object, s.state, &s.detail))
            .collect::<Vec<_>>()
    );
    assert_eq!(
        c.get(counters::EXECUTED),
        2,
        "the restarted bridge did only the rest"
    );
    assert_eq!(c.get(counters::DUPLICATE), 2, "both copies ignored");
    let per_object: BTreeMap<u32, usize> =
        g.commands
            .iter()
            .filter(|c| c.session == "rs1")
            .fold(BTreeMap::new(), |mut m, c| {
                *m.entry(c.object).or_default() += 1;
                m
            });
    assert_eq!(per_object[&0], 1);
    assert_eq!(per_object[&1], 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_reach_targets_are_rejected_and_reported() {
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let c = Counters::default();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let a = config();
    let bridge = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        c.clone(),
        shutdown,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    // Far away, inside the base's keep-out, and fine.
    let poses = [
        pose(2.0, 0.0, 0.0),
        pose(0.05, 0.0, 0.0),
        pose(0.4, 0.0, 0.0),
    ];
    start_session(&session, "reach", &poses, 1).await;
    wait_for(&seen, "completion", 30, |s| complete(s, "reach")).await;
    trigger.trigger();
    bridge.await.unwrap().unwrap();
    let g = seen.lock().unwrap();
    let rejected: Vec<&ArmStatus> = g
        .status
        .iter()
        .filter(|s| s.state == ArmState::Rejected)
        .collect();
    assert_eq!(rejected.len(), 2);
    assert!(rejected
        .iter()
        .all(|s| s.detail.contains("outside the workspace")));
    assert_eq!(
        g.commands.len(),
        1,
        "only the reachable object was commanded"
    );
    assert_eq!(c.get(counters::REJECTED), 2);
}

fn estops(seen: &Seen) -> usize {
    seen.status
        .iter()
        .filter(|s| s.state == ArmState::EmergencyStop)
        .count()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crash_does_not_clear_the_emergency_stop() {
    let dir = tempfile::tempdir().unwrap();
    let journal = dir.path().join("arm.journal");
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let poses = [
        pose(0.4, -0.2, 0.0),
        pose(0.5, 0.1, 0.0),
        pose(0.6, -0.3, 0.0),
        pose(0.45, 0.3, 0.0),
        pose(0.35, -0.1, 0.0),
    ];
    let a = ArmConfig {
        time_scale: 0.1,
        journal: Some(journal.clone()),
        ..config()
    };
    // First bridge: stopped after two picks, then killed (its task aborted: no clean shutdown).
    let (_t1, sd1) = urs_bus::shutdown_pair();
    let first = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        Counters::default(),
        sd1,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    start_session(&session, "ec1", &poses, 2).await;
    wait_for(&seen, "two picks", 30, |s| {
        done_objects(s, "ec1").len() >= 2
    })
    .await;
    estop(&session, true, "operator pressed the button").await;
    // The acknowledgement comes once the stop is journalled.
    wait_for(&seen, "the e-stop status", 5, |s| estops(s) == 1).await;
    first.abort();
    let _ = first.await;
    let (done_before, halted_at) = {
        let g = seen.lock().unwrap();
        let at = g
            .status
            .iter()
            .rev()
            .find(|x| x.state == ArmState::EmergencyStop)
            .unwrap()
            .joints;
        (done_objects(&g, "ec1"), at)
    };
    assert!(done_before.len() < poses.len(), "{done_before:?}");
    // Second bridge on the same journal, on the arm where the first one left it.
    let c = Counters::default();
    let (t2, sd2) = urs_bus::shutdown_pair();
    let second = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(SimArm::new(Planner::default().home(), 0.1).at(halted_at)),
        wall(),
        c.clone(),
        sd2,
    ));
    // It comes up stopped and says so.
    wait_for(&seen, "the restarted bridge's e-stop status", 10, |s| {
        estops(s) == 2
    })
    .await;
    // A decision is refused; by then the bridge is past its start-up (which resumes a session
    // it is allowed to) and nothing moved.
    let before = seen.lock().unwrap().commands.len();
    send_decision(&session, "ec1", poses.len() as u32, 2).await;
    wait_for(&seen, "the refusal", 10, |s| {
        s.errors
            .iter()
            .any(|e| e.session == "ec1" && e.reason.contains("emergency-stopped"))
    })
    .await;
    {
        let g = seen.lock().unwrap();
        assert_eq!(g.commands.len(), before, "no motion before the reset");
        assert_eq!(done_objects(&g, "ec1"), done_before);
    }
    assert_eq!(c.get(counters::RESUMED), 0, "held, not resumed");
    assert_eq!(c.get(counters::REFUSED_STOPPED), 1);
    // The reset (journalled too) resumes the session from the journal, from where the arm is.
    estop(&session, false, "").await;
    wait_for(&seen, "completion", 60, |s| complete(s, "ec1")).await;
    assert_eq!(c.get(counters::RESUMED), 1);
    t2.trigger();
    second.await.unwrap().unwrap();
    let g = seen.lock().unwrap();
    assert!(g.status.iter().any(|x| x.state == ArmState::Reset));
    let mut done = done_objects(&g, "ec1");
    done.sort_unstable();
    assert_eq!(
        done,
        vec![0, 1, 2, 3, 4],
        "every object placed exactly once"
    );
    // The first command after the restart was planned from the arm's real joints.
    let planner = Planner::default();
    let resumed = &g.commands[before];
    let from_halt = planner
        .plan(&resumed.pick, &resumed.place, &halted_at)
        .unwrap();
    assert_eq!(resumed.joints, from_halt.joint_targets());
    assert_eq!(resumed.motion_ms, from_halt.duration_ms());
    // And the journal, reopened, says the arm is free.
    drop(g);
    assert_eq!(
        urs_arm_bridge::Journal::open(&journal).unwrap().estop(),
        None
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_while_idle_and_stopped_stays_stopped_until_reset() {
    let dir = tempfile::tempdir().unwrap();
    let journal = dir.path().join("arm.journal");
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let a = ArmConfig {
        journal: Some(journal.clone()),
        ..config()
    };
    let (_t1, sd1) = urs_bus::shutdown_pair();
    let first = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        Counters::default(),
        sd1,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    estop(&session, true, "maintenance").await;
    wait_for(&seen, "the e-stop status", 5, |s| estops(s) == 1).await;
    first.abort();
    let _ = first.await;
    let c = Counters::default();
    let (t2, sd2) = urs_bus::shutdown_pair();
    let second = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        c.clone(),
        sd2,
    ));
    wait_for(&seen, "the restarted bridge's e-stop status", 10, |s| {
        estops(s) == 2
            && s.status
                .last()
                .is_some_and(|x| x.detail.contains("maintenance"))
    })
    .await;
    start_session(&session, "idle1", &[pose(0.4, 0.0, 0.0)], 1).await;
    wait_for(&seen, "the refusal", 10, |s| {
        s.errors
            .iter()
            .any(|e| e.reason.contains("emergency-stopped"))
    })
    .await;
    assert!(seen.lock().unwrap().commands.is_empty());
    estop(&session, false, "").await;
    wait_for(&seen, "the reset", 5, |s| {
        s.status.iter().any(|x| x.state == ArmState::Reset)
    })
    .await;
    // The refusal failed idle1 for every node (its SessionError): sent again, it is refused;
    // the batch runs again under a new id.
    send_decision(&session, "idle1", 1, 1).await;
    wait_until("the failed session's decision refused", 10, || {
        c.get(counters::REFUSED_FAILED) >= 1
    })
    .await;
    start_session(&session, "idle2", &[pose(0.4, 0.0, 0.0)], 1).await;
    send_decision(&session, "idle2", 1, 1).await;
    wait_for(&seen, "completion", 30, |s| complete(s, "idle2")).await;
    assert!(!complete(&seen.lock().unwrap(), "idle1"));
    t2.trigger();
    second.await.unwrap().unwrap();
    assert_eq!(
        c.get(counters::ESTOPS),
        0,
        "the stop was the first bridge's"
    );
    assert_eq!(c.get(counters::EXECUTED), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_decision_waits_for_its_manifest_on_the_injected_clock() {
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let clock = Arc::new(urs_core::ManualClock::new(1_000));
    let c = Counters::default();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let a = config();
    let bridge = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        clock.clone(),
        c.clone(),
        shutdown,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    // A decision whose manifest has not come: it waits (5 s on the bridge's clock), and the
    // bridge asks for the manifest (nobody serves it here).
    send_decision(&session, "late", 1, 1).await;
    wait_until("the manifest asked for", 10, || {
        c.get(counters::RECOVERY_QUERIES) == 1
    })
    .await;
    clock.advance(Duration::from_millis(4_900));
    // Another session runs meanwhile (the bridge's loop turns, its ticks read the clock).
    start_session(&session, "other", &[pose(0.4, 0.0, 0.0)], 1).await;
    wait_for(&seen, "the other session", 10, |s| complete(s, "other")).await;
    assert!(
        seen.lock().unwrap().errors.is_empty(),
        "not given up before its time"
    );
    // Past the wait on the bridge's clock (not on the wall): given up at once.
    clock.advance(Duration::from_millis(200));
    wait_for(&seen, "the unknown-manifest error", 2, |s| {
        s.errors
            .iter()
            .any(|e| e.session == "late" && e.reason.contains("manifest is unknown"))
    })
    .await;
    assert_eq!(c.get(counters::UNKNOWN_SESSION), 1);
    // A manifest after that moves nothing.
    put(
        &session,
        Key::Manifest {
            cell: CELL.into(),
            session: "late".into(),
        },
        &manifest("late", &[pose(0.4, 0.0, 0.0)], 1),
    )
    .await;
    start_session(&session, "marker", &[pose(0.4, 0.0, 0.0)], 1).await;
    wait_for(&seen, "the marker session", 10, |s| complete(s, "marker")).await;
    trigger.trigger();
    bridge.await.unwrap().unwrap();
    assert!(seen
        .lock()
        .unwrap()
        .commands
        .iter()
        .all(|c| c.session != "late"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bridge_publishes_its_configuration_with_the_bins_it_read() {
    let dir = tempfile::tempdir().unwrap();
    let bins_file = dir.path().join("bins.json");
    let bins = vec![pose(0.25, 0.4, 0.0), pose(0.5, 0.4, 0.0)];
    std::fs::write(&bins_file, serde_json::to_string(&bins).unwrap()).unwrap();
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let a = ArmConfig {
        bins_file: Some(bins_file.clone()),
        tool_m: 0.2,
        ..config()
    };
    let bridge = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        Counters::default(),
        shutdown,
    ));
    wait_for(&seen, "the configuration", 10, |s| !s.configs.is_empty()).await;
    trigger.trigger();
    bridge.await.unwrap().unwrap();
    let g = seen.lock().unwrap();
    let nc = &g.configs[0];
    assert_eq!((nc.role.as_str(), nc.id.as_str()), ("arm-bridge", "arm0"));
    let published: ArmConfig = serde_json::from_str(&nc.config_json).unwrap();
    assert_eq!(published.bins.as_deref(), Some(&bins[..]));
    assert_eq!(published.tool_m, 0.2);
    // What `urs verify` needs: the published value re-plans without the file.
    std::fs::remove_file(&bins_file).unwrap();
    assert_eq!(published.bin_poses(2).unwrap(), bins);
}

async fn publish_error(session: &Session, sid: &str, stage: &str, reason: &str) {
    put(
        session,
        Key::SessionError {
            cell: CELL.into(),
            session: sid.into(),
        },
        &SessionError {
            session: sid.into(),
            cell: CELL.into(),
            stage: stage.into(),
            code: urs_protocol::ErrorCode::Timeout,
            reason: reason.into(),
            missing: Vec::new(),
        },
    )
    .await;
}

fn failed_status(seen: &Seen, sid: &str) -> Option<ArmStatus> {
    seen.status
        .iter()
        .find(|s| s.session == sid && s.state == ArmState::Failed)
        .cloned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_error_mid_execution_stops_before_the_next_pick_and_is_never_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let journal = dir.path().join("arm.journal");
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let poses: Vec<Pose> = (0..6)
        .map(|i| {
            pose(
                0.4 + 0.05 * f64::from(i % 3),
                -0.2 + 0.1 * f64::from(i),
                0.0,
            )
        })
        .collect();
    let a = ArmConfig {
        time_scale: 0.1,
        journal: Some(journal.clone()),
        ..config()
    };
    let c = Counters::default();
    let (t1, sd1) = urs_bus::shutdown_pair();
    let first = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        c.clone(),
        sd1,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    start_session(&session, "mid", &poses, 2).await;
    wait_for(&seen, "two picks", 30, |s| {
        done_objects(s, "mid").len() == 2
    })
    .await;
    // The bridge's own error (a halt it reports) does not stop it; another node's does.
    publish_error(&session, "other", "arm-bridge", "unrelated").await;
    publish_error(
        &session,
        "mid",
        "camera-edge",
        "the operator gave the batch up",
    )
    .await;
    wait_for(&seen, "the session failed", 30, |s| {
        failed_status(s, "mid").is_some()
    })
    .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (picked, failed) = {
        let g = seen.lock().unwrap();
        assert!(!complete(&g, "mid"), "the session was finished");
        (done_objects(&g, "mid"), failed_status(&g, "mid").unwrap())
    };
    assert!((2..6).contains(&picked.len()), "{picked:?}");
    assert!(
        failed.detail.starts_with(
            "session failed: camera-edge (Timeout): the operator gave the batch up; stopped before command"
        ),
        "{failed:?}"
    );
    assert!(
        failed
            .detail
            .contains(&format!("{} of 6 commands finished", picked.len())),
        "{failed:?}"
    );
    assert_eq!(c.get(counters::ABANDONED), 1);
    assert_eq!(c.get(counters::EXECUTED), picked.len() as u64);
    t1.trigger();
    first.await.unwrap().unwrap();
    // Journalled failed: a restart does not resume it, and a decision for it again moves nothing.
    let j = urs_arm_bridge::Journal::open(&journal).unwrap();
    assert!(j.unfinished().is_empty());
    assert_eq!(j.failed("mid"), Some(failed.detail.as_str()));
    drop(j);
    let commands_before = seen.lock().unwrap().commands.len();
    let c2 = Counters::default();
    let (t2, sd2) = urs_bus::shutdown_pair();
    let second = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        c2.clone(),
        sd2,
    ));
    tokio::time::sleep(Duration::from_millis(300)).await;
    start_session(&session, "mid", &poses, 2).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    t2.trigger();
    second.await.unwrap().unwrap();
    assert_eq!(c2.get(counters::RESUMED), 0);
    assert_eq!(c2.get(counters::EXECUTED), 0);
    assert_eq!(seen.lock().unwrap().commands.len(), commands_before);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rejected_command_is_journalled_neither_retried_nor_forgotten_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let journal = dir.path().join("arm.journal");
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    // Object 1 is out of reach.
    let poses = [
        pose(0.4, -0.2, 0.0),
        pose(2.0, 0.0, 0.0),
        pose(0.5, 0.1, 0.0),
        pose(0.6, -0.3, 0.0),
        pose(0.45, 0.3, 0.0),
    ];
    let a = ArmConfig {
        time_scale: 0.1,
        journal: Some(journal.clone()),
        ..config()
    };
    let (_t1, sd1) = urs_bus::shutdown_pair();
    let first = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        Counters::default(),
        sd1,
    ));
    tokio::time::sleep(Duration::from_millis(200)).await;
    start_session(&session, "rej", &poses, 2).await;
    wait_for(&seen, "the rejection and a pick after it", 30, |s| {
        s.status
            .iter()
            .any(|st| st.session == "rej" && st.state == ArmState::Rejected)
            && done_objects(s, "rej").len() >= 2
    })
    .await;
    first.abort();
    let _ = first.await;
    let j = urs_arm_bridge::Journal::open(&journal).unwrap();
    let rejected: Vec<(u32, String)> = j
        .rejected("rej")
        .map(|(seq, r)| (seq, r.to_string()))
        .collect();
    assert_eq!(rejected.len(), 1, "{rejected:?}");
    assert!(
        rejected[0].1.contains("outside the workspace"),
        "{rejected:?}"
    );
    drop(j);
    let c = Counters::default();
    let (t2, sd2) = urs_bus::shutdown_pair();
    let second = tokio::spawn(urs_arm_bridge::run(
        session.clone(),
        a.clone(),
        Box::new(sim_arm(&a).unwrap()),
        wall(),
        c.clone(),
        sd2,
    ));
    wait_for(&seen, "completion", 60, |s| complete(s, "rej")).await;
    t2.trigger();
    second.await.unwrap().unwrap();
    assert_eq!(
        c.get(counters::REJECTED),
        0,
        "the rejected command was not retried"
    );
    let g = seen.lock().unwrap();
    let end = g
        .status
        .iter()
        .find(|s| s.session == "rej" && s.state == ArmState::SessionComplete)
        .unwrap();
    assert_eq!(end.detail, "5 commands, 1 rejected", "not forgotten");
    assert_eq!(
        g.commands.iter().filter(|c| c.object == 1).count(),
        0,
        "the unreachable object was never commanded"
    );
    drop(g);
    // After the restart the journal still counts it.
    assert_eq!(
        urs_arm_bridge::Journal::open(&journal)
            .unwrap()
            .rejected_count("rej"),
        1
    );
}

async fn empty_bin(session: &Session, bin: Option<u32>, event: &str) {
    put(
        session,
        Key::BinsEmptied {
            cell: CELL.into(),
            bin,
        },
        &urs_protocol::BinsEmptied {
            cell: CELL.into(),
            bin,
            event: event.into(),
            operator: "op".into(),
            created_ns: 1,
        },
    )
    .await;
}

fn bin_full_objects(seen: &Seen, sid: &str) -> Vec<u32> {
    seen.status
        .iter()
        .filter(|s| s.session == sid && s.bin_full())
        .map(|s| s.object)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_bin_takes_nothing_until_it_is_emptied_and_its_count_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let session = open_session().await;
    let seen = watch_arm(&session).await;
    let a = ArmConfig {
        journal: Some(dir.path().join("arm.journal")),
        bin_capacity: Some(2),
        ..config()
    };
    let start = |c: &Counters| {
        let (trigger, shutdown) = urs_bus::shutdown_pair();
        let bridge = tokio::spawn(urs_arm_bridge::run(
            session.clone(),
            a.clone(),
            Box::new(sim_arm(&a).unwrap()),
            wall(),
            c.clone(),
            shutdown,
        ));
        (trigger, bridge)
    };
    let c = Counters::default();
    let (trigger, bridge) = start(&c);
    tokio::time::sleep(Duration::from_millis(200)).await;
    // 5 objects into 2 bins (object % 2): bin 0 gets 0, 2, 4 and bin 1 gets 1, 3.
    let poses: Vec<Pose> = (0..5)
        .map(|i| pose(0.3 + 0.04 * i as f64, -0.2, 0.0))
        .collect();
    start_session(&session, "f1", &poses, 2).await;
    wait_for(&seen, "f1 complete", 30, |s| complete(s, "f1")).await;
    {
        let g = seen.lock().unwrap();
        assert_eq!(done_objects(&g, "f1"), vec![0, 1, 2, 3]);
        assert_eq!(bin_full_objects(&g, "f1"), vec![4], "bin 0 was full");
        let why = g.status.iter().find(|s| s.bin_full()).unwrap();
        assert!(
            why.detail.contains("bin 0 holds 2 objects"),
            "{}",
            why.detail
        );
    }
    assert_eq!(c.get(counters::BIN_FULL), 1);
    // The bridge restarts: the counts are the journal's.
    trigger.trigger();
    bridge.await.unwrap().unwrap();
    let c = Counters::default();
    let (trigger, bridge) = start(&c);
    tokio::time::sleep(Duration::from_millis(300)).await;
    start_session(&session, "f2", &poses[..2], 2).await;
    wait_for(&seen, "f2 complete", 30, |s| complete(s, "f2")).await;
    assert_eq!(
        bin_full_objects(&seen.lock().unwrap(), "f2"),
        vec![0, 1],
        "both bins still full after the restart"
    );
    // The operator empties bin 0 (the event heard twice counts once), then every bin.
    empty_bin(&session, Some(0), "e1").await;
    empty_bin(&session, Some(0), "e1").await;
    wait_until("the emptied event", 10, || {
        c.get(counters::BINS_EMPTIED) == 1
    })
    .await;
    start_session(&session, "f3", &poses[..4], 2).await;
    wait_for(&seen, "f3 complete", 30, |s| complete(s, "f3")).await;
    {
        let g = seen.lock().unwrap();
        assert_eq!(done_objects(&g, "f3"), vec![0, 2], "bin 0 takes 2 again");
        assert_eq!(
            bin_full_objects(&g, "f3"),
            vec![1, 3],
            "bin 1 is still full"
        );
    }
    empty_bin(&session, None, "e2").await;
    wait_until("the second event", 10, || {
        c.get(counters::BINS_EMPTIED) == 2
    })
    .await;
    start_session(&session, "f4", &poses[..2], 2).await;
    wait_for(&seen, "f4 complete", 30, |s| complete(s, "f4")).await;
    assert_eq!(done_objects(&seen.lock().unwrap(), "f4"), vec![0, 1]);
    trigger.trigger();
    bridge.await.unwrap().unwrap();
}
