//! arm-bridge: turns each decision into pick-and-place motions and executes them on an arm,
//! exactly once per session, also across its own restarts (an append-only journal).
//!
//! In: `urs/<cell>/session/*/manifest` (pick poses) and `urs/<cell>/session/*/decision`.
//! Out: every command sent to the arm on `urs/<cell>/arm/<arm>/command` ([`urs_protocol::ArmCommand`]),
//! progress on `urs/<cell>/arm/<arm>/status` ([`urs_protocol::ArmStatus`]), and a
//! [`urs_protocol::SessionError`] for a decision that cannot be executed.

pub mod journal;
pub mod kinematics;
pub mod motion;
pub mod rtde;
pub mod sim;
pub mod trajectory;
pub mod ur;

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::time::Duration;

use tokio::sync::watch;
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{publish, BusError, Counters, Shutdown};
use urs_protocol::keys::select;
use urs_protocol::{
    decode, ArmCommand, ArmState, ArmStatus, Decision, EStop, ErrorCode, Key, Pose, SessionError,
    SessionManifest, ViewReply, ViewRequest,
};

pub use journal::Journal;
pub use kinematics::{Joints, UrKinematics};
pub use motion::{Motion, Planner, Step, HOME_POSE, HOME_SEED};
pub use sim::{Arm, ArmError, ArmFuture, SimArm, Workspace};
pub use trajectory::{Limits, Segment};

/// Errors of the arm-bridge node.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The journal cannot be read or written: refusing to move rather than risk a repeat.
    #[error("journal {path}: {reason}")]
    Journal { path: PathBuf, reason: String },
    /// The options are inconsistent.
    #[error("configuration: {0}")]
    Config(String),
}

/// Options of the arm-bridge.
#[derive(Debug, Clone, clap::Args)]
pub struct ArmArgs {
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// Arm id.
    #[arg(long, default_value = "arm0")]
    pub arm: String,
    /// Journal of executed commands (default: none, so exactly-once holds only within the process).
    #[arg(long)]
    pub journal: Option<PathBuf>,
    /// Bins: a JSON file with a list of poses (default: a row of bins at y = bin-row-y).
    #[arg(long)]
    pub bins_file: Option<PathBuf>,
    /// y of the default row of bins, metres.
    #[arg(long, default_value_t = 0.45)]
    pub bin_row_y_m: f64,
    /// x of the first and last default bins, metres.
    #[arg(long, default_value_t = 0.20)]
    pub bin_row_x0_m: f64,
    /// x of the last default bin, metres.
    #[arg(long, default_value_t = 0.60)]
    pub bin_row_x1_m: f64,
    /// Height of the release above a bin, metres.
    #[arg(long, default_value_t = 0.10)]
    pub release_height_m: f64,
    /// Length of the tool (gripper) along the flange axis, metres.
    #[arg(long, default_value_t = 0.15)]
    pub tool_m: f64,
    /// Height of the approach above a pick and of the retreat above a bin, metres.
    #[arg(long, default_value_t = 0.10)]
    pub approach_m: f64,
    /// Joint speed limit, rad/s (URScript's movej default).
    #[arg(long, default_value_t = 1.05)]
    pub joint_speed: f64,
    /// Joint acceleration limit, rad/s².
    #[arg(long, default_value_t = 1.4)]
    pub joint_accel: f64,
    /// The arm: the simulator, or a Universal Robots controller at --ur-host.
    #[arg(long, value_enum, default_value_t = Driver::Sim)]
    pub driver: Driver,
    /// Address of the UR controller (with --driver ur).
    #[arg(long, default_value = "127.0.0.1")]
    pub ur_host: String,
    /// The controller's secondary interface (URScript) port.
    #[arg(long, default_value_t = ur::SECONDARY_PORT)]
    pub ur_script_port: u16,
    /// The controller's RTDE port.
    #[arg(long, default_value_t = rtde::PORT)]
    pub ur_rtde_port: u16,
    /// Real seconds per simulated second of the simulator (0 = do not wait, only account
    /// simulated time).
    #[arg(long, default_value_t = 0.0)]
    pub time_scale: f64,
    /// Wait this long for the manifest of a decision's session, milliseconds.
    #[arg(long, default_value_t = 5_000)]
    pub manifest_wait_ms: u64,
}

/// Which arm the bridge drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Driver {
    /// The simulated arm.
    Sim,
    /// A Universal Robots controller (URScript on the secondary interface, state over RTDE).
    Ur,
}

impl ArmArgs {
    /// The motion planner these options describe.
    pub fn planner(&self) -> Result<Planner, BridgeError> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !(ok(self.joint_speed) && ok(self.joint_accel)) {
            return Err(BridgeError::Config(
                "joint speed and acceleration must be positive".into(),
            ));
        }
        if !(self.tool_m.is_finite() && self.approach_m.is_finite() && self.approach_m >= 0.0) {
            return Err(BridgeError::Config(
                "tool and approach lengths must be finite".into(),
            ));
        }
        Ok(Planner {
            kinematics: UrKinematics::ur5e(self.tool_m),
            limits: Limits::uniform(self.joint_speed, self.joint_accel),
            approach_m: self.approach_m,
            ..Planner::default()
        })
    }

    /// The simulated arm, at home.
    pub fn sim_arm(&self) -> Result<SimArm, BridgeError> {
        Ok(SimArm::new(self.planner()?.home(), self.time_scale))
    }

    /// The pose above bin `b` of `k`.
    pub fn bin_poses(&self, k: u32) -> Result<Vec<Pose>, BridgeError> {
        if let Some(path) = &self.bins_file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| BridgeError::Config(format!("{}: {e}", path.display())))?;
            let poses: Vec<Pose> = serde_json::from_str(&text)
                .map_err(|e| BridgeError::Config(format!("{}: {e}", path.display())))?;
            if poses.len() < k as usize {
                return Err(BridgeError::Config(format!(
                    "{} lists {} bins, the decision needs {k}",
                    path.display(),
                    poses.len()
                )));
            }
            return Ok(poses);
        }
        Ok((0..k)
            .map(|b| {
                let t = if k > 1 {
                    f64::from(b) / f64::from(k - 1)
                } else {
                    0.5
                };
                Pose {
                    x_m: self.bin_row_x0_m + t * (self.bin_row_x1_m - self.bin_row_x0_m),
                    y_m: self.bin_row_y_m,
                    z_m: self.release_height_m,
                    yaw_rad: 0.0,
                }
            })
            .collect())
    }
}

/// Counter names of the arm-bridge.
pub mod counters {
    /// Commands executed.
    pub const EXECUTED: &str = "commands_executed";
    /// Commands refused (target out of reach, ...).
    pub const REJECTED: &str = "commands_rejected";
    /// Decisions for sessions already executed (or in progress): ignored.
    pub const DUPLICATE: &str = "decisions_duplicate";
    /// Decisions whose session's manifest never came.
    pub const UNKNOWN_SESSION: &str = "decisions_unknown_session";
    /// Decisions that do not fit their manifest (unknown objects, missing objects).
    pub const INVALID: &str = "decisions_invalid";
    /// Messages that could not be decoded.
    pub const MALFORMED: &str = "messages_malformed";
    /// Sessions executed to the end.
    pub const SESSIONS: &str = "sessions_completed";
    /// Emergency stops engaged.
    pub const ESTOPS: &str = "estops";
    /// Commands interrupted by an emergency stop.
    pub const HALTED: &str = "commands_halted";
    /// Decisions refused because the emergency stop was engaged.
    pub const REFUSED_STOPPED: &str = "decisions_refused_estop";
    /// Commands the arm failed during motion.
    pub const FAILED: &str = "commands_failed";
    /// Sessions resumed from the journal after a restart.
    pub const RESUMED: &str = "sessions_resumed";
    /// Viewpoints reached for an arm-mounted camera.
    pub const VIEWS: &str = "viewpoints_reached";
    /// Viewpoint requests refused (out of reach, emergency stop, malformed, another arm's).
    pub const VIEWS_REFUSED: &str = "viewpoints_refused";
}

/// Plans the commands of a decision, ordered by object id. Refuses a decision that names an
/// object the manifest does not list or leaves one out.
pub fn plan(
    decision: &Decision,
    manifest: &SessionManifest,
    arm: &str,
    bins: &[Pose],
) -> Result<Vec<ArmCommand>, String> {
    if decision.assignments.len() != manifest.objects.len() {
        return Err(format!(
            "decision assigns {} objects, the manifest lists {}",
            decision.assignments.len(),
            manifest.objects.len()
        ));
    }
    let mut assignments = decision.assignments.clone();
    assignments.sort_by_key(|a| a.object);
    assignments
        .iter()
        .enumerate()
        .map(|(seq, a)| {
            let object = manifest.object(a.object).ok_or_else(|| {
                format!(
                    "decision names object {} which is not in the manifest",
                    a.object
                )
            })?;
            let place = *bins.get(a.bin as usize).ok_or_else(|| {
                format!(
                    "object {} goes to bin {} but the cell has {} bins",
                    a.object,
                    a.bin,
                    bins.len()
                )
            })?;
            Ok(ArmCommand {
                session: decision.session.clone(),
                arm: arm.to_string(),
                seq: seq as u32,
                object: a.object,
                bin: a.bin,
                pick: object.pose,
                place,
                joints: Vec::new(),
                motion_ms: 0,
            })
        })
        .collect()
}

/// The commands the bridge sends for `decision` on an arm that starts at `start` and is not
/// interrupted: each planned from where the previous one ended, with its joint targets and
/// duration; a command the planner refuses is left out (the bridge reports it and sends nothing).
/// Returns the commands and the joints the arm ends at. `urs verify` checks recordings with it.
pub fn expected_commands(
    planner: &Planner,
    decision: &Decision,
    manifest: &SessionManifest,
    arm: &str,
    bins: &[Pose],
    start: Joints,
) -> Result<(Vec<ArmCommand>, Joints), String> {
    let mut current = start;
    let mut sent = Vec::new();
    for cmd in plan(decision, manifest, arm, bins)? {
        if let Ok(motion) = planner.plan(&cmd.pick, &cmd.place, &current) {
            current = motion.final_joints().unwrap_or(current);
            sent.push(ArmCommand {
                joints: motion.joint_targets(),
                motion_ms: motion.duration_ms(),
                ..cmd
            });
        }
    }
    Ok((sent, current))
}

struct Pending {
    decision: Decision,
    since: tokio::time::Instant,
}

/// The emergency-stop state: `Some(reason)` while engaged.
type StopState = watch::Receiver<Option<String>>;

/// Resolves once the emergency stop is engaged (at once if it already is), with its reason.
async fn engaged(stop: &mut StopState) -> String {
    let state = stop
        .wait_for(|s| s.is_some())
        .await
        .map(|s| s.clone().unwrap_or_default());
    match state {
        Ok(s) => s,
        // The listener is gone only when the bus is closing; never a reason to halt by itself.
        Err(_) => std::future::pending().await,
    }
}

/// Listens to the arm's emergency-stop key and keeps the latest state in `tx`.
async fn listen_estop(
    sub: urs_bus::zenoh::pubsub::Subscriber<
        urs_bus::zenoh::handlers::FifoChannelHandler<urs_bus::zenoh::sample::Sample>,
    >,
    arm: String,
    tx: watch::Sender<Option<String>>,
    counters: Counters,
) {
    while let Ok(s) = sub.recv_async().await {
        match decode::<EStop>(&s.payload().to_bytes()) {
            Ok(e) if e.arm == arm => {
                let state = e.engaged.then(|| {
                    if e.reason.is_empty() {
                        "no reason given".to_string()
                    } else {
                        e.reason.clone()
                    }
                });
                tx.send_replace(state);
            }
            Ok(_) => counters.incr(counters::INVALID),
            Err(e) => {
                counters.incr(counters::MALFORMED);
                warn!("malformed emergency stop on {}: {e}", s.key_expr());
            }
        }
    }
}

/// Runs the arm-bridge until `shutdown`.
pub async fn run(
    session: Session,
    args: ArmArgs,
    mut arm: Box<dyn Arm>,
    counters: Counters,
    mut shutdown: Shutdown,
) -> Result<(), BridgeError> {
    let zerr = |op: &'static str, key: String| {
        move |e: urs_bus::zenoh::Error| {
            BridgeError::Bus(BusError::Zenoh {
                op,
                key,
                reason: e.to_string(),
            })
        }
    };
    let planner = args.planner()?;
    let mut journal = match &args.journal {
        Some(path) => Journal::open(path)?,
        None => Journal::in_memory(),
    };
    let cell = args.cell.clone();
    let (mk, dk) = (select::manifests(&cell), select::decisions(&cell));
    let ek = select::estop(&cell, &args.arm);
    let manifests = session
        .declare_subscriber(&mk)
        .await
        .map_err(zerr("subscribe", mk.clone()))?;
    let decisions = session
        .declare_subscriber(&dk)
        .await
        .map_err(zerr("subscribe", dk.clone()))?;
    let estop_sub = session
        .declare_subscriber(&ek)
        .await
        .map_err(zerr("subscribe", ek.clone()))?;
    let vk = select::arm_view(&cell, &args.arm);
    let views = session
        .declare_queryable(&vk)
        .await
        .map_err(zerr("declare queryable", vk.clone()))?;
    let (stop_tx, mut stop) = watch::channel(None);
    let _listener = AbortOnDrop(tokio::spawn(listen_estop(
        estop_sub,
        args.arm.clone(),
        stop_tx,
        counters.clone(),
    )));
    let _presence =
        urs_bus::announce(&session, &cell, urs_bus::roles::ARM_BRIDGE, &args.arm).await?;
    let mut known: BTreeMap<String, SessionManifest> = BTreeMap::new();
    let mut known_order: VecDeque<String> = VecDeque::new();
    let mut waiting: Vec<Pending> = Vec::new();
    let manifest_wait = Duration::from_millis(args.manifest_wait_ms);
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut last_session = String::from("idle");
    let mut stopped = false;
    info!(cell, arm = args.arm, "arm-bridge ready");
    let ctx = Exec {
        session: &session,
        args: &args,
        planner: &planner,
        counters: &counters,
    };
    // Sessions a previous run accepted and did not finish: resumed now, from the journal, without
    // waiting for their decision again (consensus decides once).
    for (manifest, decision) in journal.unfinished() {
        info!(
            session = decision.session,
            done = journal.done_count(&decision.session),
            "resuming a session accepted before a restart"
        );
        counters.incr(counters::RESUMED);
        last_session = decision.session.clone();
        execute(
            &ctx,
            arm.as_mut(),
            &mut journal,
            &mut stop,
            &decision,
            &manifest,
        )
        .await?;
        known.insert(decision.session.clone(), manifest);
        known_order.push_back(decision.session.clone());
    }
    loop {
        let mut ready: Vec<Decision> = Vec::new();
        tokio::select! {
            _ = shutdown.wait() => break,
            changed = stop.changed() => {
                if changed.is_err() { break; }
                let state = stop.borrow_and_update().clone();
                on_estop(&session, &args, arm.as_mut(), &counters, &last_session, &mut stopped, state).await?;
            }
            q = views.recv_async() => {
                let Ok(q) = q else { break };
                let reply = go_to_view(&ctx, arm.as_mut(), &mut stop, &q).await;
                let bytes = match urs_protocol::encode(&reply) {
                    Ok(b) => b,
                    Err(e) => { warn!("view reply not encodable: {e}"); continue; }
                };
                if let Err(e) = q.reply(&vk, bytes).await {
                    warn!("answering a view request: {e}");
                }
                // An emergency stop seen during the move was consumed there; record it here.
                let state = stop.borrow().clone();
                on_estop(&session, &args, arm.as_mut(), &counters, &last_session, &mut stopped, state).await?;
            }
            s = manifests.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<SessionManifest>(&s.payload().to_bytes()) {
                    Ok(m) => {
                        let id = m.session.clone();
                        if known.insert(id.clone(), m).is_none() {
                            known_order.push_back(id);
                        }
                        while known_order.len() > 1024 {
                            if let Some(old) = known_order.pop_front() { known.remove(&old); }
                        }
                        let (now_ready, still): (Vec<Pending>, Vec<Pending>) =
                            waiting.drain(..).partition(|p| known.contains_key(&p.decision.session));
                        waiting = still;
                        ready.extend(now_ready.into_iter().map(|p| p.decision));
                    }
                    Err(e) => { counters.incr(counters::MALFORMED); warn!("malformed manifest on {}: {e}", s.key_expr()); }
                }
            }
            s = decisions.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<Decision>(&s.payload().to_bytes()) {
                    Ok(d) if d.cell == cell => {
                        if known.contains_key(&d.session) {
                            ready.push(d);
                        } else if waiting.len() < 64 {
                            waiting.push(Pending { decision: d, since: tokio::time::Instant::now() });
                        } else {
                            counters.incr(counters::UNKNOWN_SESSION);
                        }
                    }
                    Ok(_) => counters.incr(counters::INVALID),
                    Err(e) => { counters.incr(counters::MALFORMED); warn!("malformed decision on {}: {e}", s.key_expr()); }
                }
            }
            _ = tick.tick() => {
                let now = tokio::time::Instant::now();
                let (expired, still): (Vec<Pending>, Vec<Pending>) =
                    waiting.drain(..).partition(|p| now.duration_since(p.since) > manifest_wait);
                waiting = still;
                for p in expired {
                    counters.incr(counters::UNKNOWN_SESSION);
                    let reason = format!("decision for session {} whose manifest is unknown; not executed", p.decision.session);
                    warn!("{reason}");
                    report_error(&session, &cell, &p.decision.session, reason).await?;
                }
            }
        }
        for decision in ready {
            let Some(manifest) = known.get(&decision.session) else {
                continue;
            };
            last_session = decision.session.clone();
            execute(
                &ctx,
                arm.as_mut(),
                &mut journal,
                &mut stop,
                &decision,
                manifest,
            )
            .await?;
            // An emergency stop seen mid-motion was consumed there; record the event here too.
            let state = stop.borrow().clone();
            on_estop(
                &session,
                &args,
                arm.as_mut(),
                &counters,
                &last_session,
                &mut stopped,
                state,
            )
            .await?;
        }
    }
    info!(arm = args.arm, "arm-bridge stopped");
    Ok(())
}

/// Aborts a helper task when the bridge returns, however it returns.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Reacts to a change of the emergency stop: halts the arm and records the event.
async fn on_estop(
    session: &Session,
    args: &ArmArgs,
    arm: &mut dyn Arm,
    counters: &Counters,
    last_session: &str,
    stopped: &mut bool,
    state: Option<String>,
) -> Result<(), BridgeError> {
    let (arm_state, detail) = match (&state, *stopped) {
        (Some(reason), false) => {
            counters.incr(counters::ESTOPS);
            if let Err(e) = arm.halt().await {
                warn!(arm = args.arm, "halting the arm failed: {e}");
            }
            warn!(arm = args.arm, "emergency stop engaged: {reason}");
            (ArmState::EmergencyStop, reason.clone())
        }
        (None, true) => {
            info!(arm = args.arm, "emergency stop reset");
            (ArmState::Reset, "emergency stop reset".to_string())
        }
        _ => return Ok(()),
    };
    *stopped = state.is_some();
    let status = ArmStatus {
        session: last_session.to_string(),
        arm: args.arm.clone(),
        seq: 0,
        object: 0,
        state: arm_state,
        sim_time_ms: arm.time_ms(),
        detail: urs_protocol::limits::clip_text(detail),
        joints: arm.joints(),
    };
    publish(
        session,
        &Key::ArmStatus {
            cell: args.cell.clone(),
            arm: args.arm.clone(),
        },
        &status,
    )
    .await?;
    Ok(())
}

async fn report_error(
    session: &Session,
    cell: &str,
    sid: &str,
    reason: String,
) -> Result<(), BridgeError> {
    let error = SessionError {
        session: sid.to_string(),
        cell: cell.to_string(),
        stage: "arm-bridge".into(),
        code: ErrorCode::ArmFailed,
        reason: urs_protocol::limits::clip_text(reason),
        missing: Vec::new(),
    };
    publish(
        session,
        &Key::SessionError {
            cell: cell.to_string(),
            session: sid.to_string(),
        },
        &error,
    )
    .await?;
    Ok(())
}

struct Exec<'a> {
    session: &'a Session,
    args: &'a ArmArgs,
    planner: &'a Planner,
    counters: &'a Counters,
}

/// How one command ended.
enum Outcome {
    Done,
    Rejected(ArmError),
    Halted(String),
    Failed(ArmError),
}

/// Executes one decision: every command not yet journalled, in order; stops at once, without
/// journalling the interrupted command, when the emergency stop is engaged.
async fn execute(
    ctx: &Exec<'_>,
    arm: &mut dyn Arm,
    journal: &mut Journal,
    stop: &mut StopState,
    decision: &Decision,
    manifest: &SessionManifest,
) -> Result<(), BridgeError> {
    let (session, args, counters) = (ctx.session, ctx.args, ctx.counters);
    let sid = &decision.session;
    if journal.is_complete(sid) {
        counters.incr(counters::DUPLICATE);
        info!(session = sid, "decision already executed; ignored");
        return Ok(());
    }
    let stopped_now = stop.borrow().clone();
    if let Some(reason) = stopped_now {
        counters.incr(counters::REFUSED_STOPPED);
        let reason = format!(
            "arm {} is emergency-stopped ({reason}); decision not executed, reset on {} and send it again",
            args.arm,
            select::estop(&args.cell, &args.arm)
        );
        warn!(session = sid, "{reason}");
        return report_error(session, &args.cell, sid, reason).await;
    }
    let bins = args.bin_poses(decision.bins)?;
    let commands = match plan(decision, manifest, &args.arm, &bins) {
        Ok(c) => c,
        Err(reason) => {
            counters.incr(counters::INVALID);
            warn!(session = sid, "decision refused: {reason}");
            return report_error(session, &args.cell, sid, reason).await;
        }
    };
    // From here on the session is this bridge's to finish, across restarts.
    journal.record_accepted(manifest, decision)?;
    let command_key = Key::ArmCommand {
        cell: args.cell.clone(),
        arm: args.arm.clone(),
    };
    let status_key = Key::ArmStatus {
        cell: args.cell.clone(),
        arm: args.arm.clone(),
    };
    let status = |cmd: &ArmCommand, state: ArmState, arm: &dyn Arm, detail: String| ArmStatus {
        session: sid.clone(),
        arm: args.arm.clone(),
        seq: cmd.seq,
        object: cmd.object,
        state,
        sim_time_ms: arm.time_ms(),
        detail: urs_protocol::limits::clip_text(detail),
        joints: arm.joints(),
    };
    let resumed = journal.done_count(sid);
    if resumed > 0 {
        info!(
            session = sid,
            done = resumed,
            "resuming a half-done session"
        );
    }
    for cmd in &commands {
        if journal.is_done(sid, cmd.seq) {
            continue;
        }
        let motion = match ctx.planner.plan(&cmd.pick, &cmd.place, &arm.joints()) {
            Ok(m) => m,
            Err(e) => {
                counters.incr(counters::REJECTED);
                warn!(
                    session = sid,
                    seq = cmd.seq,
                    object = cmd.object,
                    "command rejected: {e}"
                );
                publish(
                    session,
                    &status_key,
                    &status(cmd, ArmState::Rejected, arm, e.to_string()),
                )
                .await?;
                // A refused command is final: journalled so a restart does not try it again.
                journal.record_done(sid, cmd.seq)?;
                continue;
            }
        };
        let cmd = ArmCommand {
            joints: motion.joint_targets(),
            motion_ms: motion.duration_ms(),
            ..cmd.clone()
        };
        // Only what the planner accepted is sent, and everything sent is published (and recorded).
        publish(session, &command_key, &cmd).await?;
        publish(
            session,
            &status_key,
            &status(&cmd, ArmState::Started, arm, String::new()),
        )
        .await?;
        let mut outcome = Outcome::Done;
        for step in &motion.steps {
            let r = tokio::select! {
                biased;
                reason = engaged(stop) => Err(ArmError::Halted(reason)),
                r = run_step(arm, step) => r,
            };
            match r {
                Ok(()) => {}
                Err(ArmError::Halted(reason)) => {
                    outcome = Outcome::Halted(reason);
                    break;
                }
                Err(
                    e @ (ArmError::OutOfReach { .. }
                    | ArmError::Unreachable { .. }
                    | ArmError::JointLimit { .. }),
                ) => {
                    outcome = Outcome::Rejected(e);
                    break;
                }
                Err(e) => {
                    outcome = Outcome::Failed(e);
                    break;
                }
            }
            if matches!(step, Step::Grip { closed: true, .. }) {
                publish(
                    session,
                    &status_key,
                    &status(&cmd, ArmState::Picked, arm, String::new()),
                )
                .await?;
            }
        }
        match outcome {
            Outcome::Done => {
                journal.record_done(sid, cmd.seq)?;
                counters.incr(counters::EXECUTED);
                publish(
                    session,
                    &status_key,
                    &status(&cmd, ArmState::Done, arm, format!("bin {}", cmd.bin)),
                )
                .await?;
            }
            Outcome::Rejected(e) => {
                counters.incr(counters::REJECTED);
                publish(
                    session,
                    &status_key,
                    &status(&cmd, ArmState::Rejected, arm, e.to_string()),
                )
                .await?;
                journal.record_done(sid, cmd.seq)?;
            }
            Outcome::Halted(reason) => {
                if let Err(e) = arm.halt().await {
                    warn!(arm = args.arm, "halting the arm failed: {e}");
                }
                counters.incr(counters::HALTED);
                let detail = format!("emergency stop: {reason}");
                warn!(session = sid, seq = cmd.seq, "{detail}");
                publish(
                    session,
                    &status_key,
                    &status(&cmd, ArmState::Failed, arm, detail.clone()),
                )
                .await?;
                // Not journalled: after a reset the same decision resumes at this command.
                let reason = format!(
                    "{detail}; halted at command {} (object {}), {} of {} done",
                    cmd.seq,
                    cmd.object,
                    journal.done_count(sid),
                    commands.len()
                );
                return report_error(session, &args.cell, sid, reason).await;
            }
            Outcome::Failed(e) => {
                counters.incr(counters::FAILED);
                let detail = e.to_string();
                warn!(session = sid, seq = cmd.seq, "command failed: {detail}");
                publish(
                    session,
                    &status_key,
                    &status(&cmd, ArmState::Failed, arm, detail.clone()),
                )
                .await?;
                let reason = format!(
                    "command {} (object {}) failed: {detail}",
                    cmd.seq, cmd.object
                );
                return report_error(session, &args.cell, sid, reason).await;
            }
        }
    }
    journal.record_complete(sid)?;
    counters.incr(counters::SESSIONS);
    let mut last = commands.last().cloned();
    if let Some(c) = last.as_mut() {
        c.joints.clear();
    }
    let (seq, object) = last.map(|c| (c.seq, c.object)).unwrap_or((0, 0));
    publish(
        session,
        &status_key,
        &ArmStatus {
            session: sid.clone(),
            arm: args.arm.clone(),
            seq,
            object,
            state: ArmState::SessionComplete,
            sim_time_ms: arm.time_ms(),
            detail: format!("{} commands", commands.len()),
            joints: arm.joints(),
        },
    )
    .await?;
    info!(
        session = sid,
        commands = commands.len(),
        motion_ms = arm.time_ms(),
        "session executed"
    );
    Ok(())
}

/// Takes the arm-mounted camera to the viewpoint a query asks for (one joint move from where the
/// arm is), unless the emergency stop is engaged or the pose is out of reach; an emergency stop
/// during the move halts it.
async fn go_to_view(
    ctx: &Exec<'_>,
    arm: &mut dyn Arm,
    stop: &mut StopState,
    query: &urs_bus::zenoh::query::Query,
) -> ViewReply {
    let (args, counters) = (ctx.args, ctx.counters);
    let request = match query
        .payload()
        .map(|p| decode::<ViewRequest>(&p.to_bytes()))
    {
        Some(Ok(r)) => r,
        Some(Err(e)) => {
            counters.incr(counters::VIEWS_REFUSED);
            counters.incr(counters::MALFORMED);
            return view_reply(
                args,
                arm,
                None,
                false,
                format!("malformed view request: {e}"),
                0,
            );
        }
        None => {
            counters.incr(counters::VIEWS_REFUSED);
            return view_reply(
                args,
                arm,
                None,
                false,
                "view request without payload".into(),
                0,
            );
        }
    };
    let refuse = |why: String, arm: &dyn Arm| {
        counters.incr(counters::VIEWS_REFUSED);
        warn!(
            session = request.session,
            object = request.object,
            view = request.view,
            "viewpoint refused: {why}"
        );
        view_reply(args, arm, Some(&request), false, why, 0)
    };
    if request.arm != args.arm {
        return refuse(
            format!("request for arm {}, this is {}", request.arm, args.arm),
            arm,
        );
    }
    if let Some(reason) = stop.borrow().clone() {
        return refuse(format!("emergency stop engaged ({reason})"), arm);
    }
    let target = match ctx
        .planner
        .solve("viewpoint", &request.camera, &arm.joints())
    {
        Ok(t) => t,
        Err(e) => return refuse(e.to_string(), arm),
    };
    let segment = Segment::new("viewpoint", arm.joints(), target, &ctx.planner.limits);
    let motion_ms = (segment.duration_s() * 1e3).round() as u64;
    let moved = tokio::select! {
        r = arm.move_joints(&segment) => r.map_err(|e| e.to_string()),
        _ = stop.changed() => Err("emergency stop engaged during the move".to_string()),
    };
    match moved {
        Ok(()) => {
            counters.incr(counters::VIEWS);
            view_reply(args, arm, Some(&request), true, String::new(), motion_ms)
        }
        Err(why) => {
            if let Err(e) = arm.halt().await {
                warn!(arm = args.arm, "halting the arm failed: {e}");
            }
            refuse(why, arm)
        }
    }
}

fn view_reply(
    args: &ArmArgs,
    arm: &dyn Arm,
    request: Option<&ViewRequest>,
    reached: bool,
    reason: String,
    motion_ms: u64,
) -> ViewReply {
    ViewReply {
        session: request.map_or_else(|| "unknown".into(), |r| r.session.clone()),
        arm: args.arm.clone(),
        object: request.map_or(0, |r| r.object),
        view: request.map_or(0, |r| r.view),
        reached,
        reason: urs_protocol::limits::clip_text(reason),
        joints: arm.joints(),
        motion_ms,
    }
}

async fn run_step(arm: &mut dyn Arm, step: &Step) -> Result<(), ArmError> {
    match step {
        Step::Move(seg) => arm.move_joints(seg).await,
        Step::Grip { closed, ms } => arm.grip(*closed, *ms).await,
    }
}

/// Opens a Zenoh session and runs the bridge on the arm of `--driver` until `shutdown` (the
/// binary and `urs node arm-bridge`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    args: ArmArgs,
    shutdown: Shutdown,
) -> Result<(), BridgeError> {
    let arm: Box<dyn Arm> = match args.driver {
        Driver::Sim => Box::new(args.sim_arm()?),
        Driver::Ur => Box::new(
            ur::UrArm::connect(&ur::UrConfig::new(
                &args.ur_host,
                args.ur_script_port,
                args.ur_rtde_port,
            ))
            .await
            .map_err(|e| BridgeError::Config(format!("UR controller at {}: {e}", args.ur_host)))?,
        ),
    };
    let session = urs_bus::open(bus).await?;
    run(session, args, arm, Counters::default(), shutdown).await
}
