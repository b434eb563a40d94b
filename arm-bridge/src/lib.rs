//! arm-bridge: turns each decision into pick-and-place motions and executes them on an arm,
//! exactly once per session, also across its own restarts (an append-only journal), and never
//! moves after an emergency stop until it is reset, also across its own restarts.
//!
//! In: `urs/<cell>/session/*/manifest` (pick poses), `urs/<cell>/session/*/decision`,
//! `urs/<cell>/session/*/error` (failed sessions: see below), `urs/<cell>/arm/<arm>/estop` ([`urs_protocol::EStop`]) and viewpoint queries on
//! `urs/<cell>/arm/<arm>/view` ([`urs_protocol::ViewRequest`]).
//! Out: every command sent to the arm on `urs/<cell>/arm/<arm>/command` ([`urs_protocol::ArmCommand`]),
//! progress on `urs/<cell>/arm/<arm>/status` ([`urs_protocol::ArmStatus`]), a
//! [`urs_protocol::SessionError`] for a decision that cannot be executed, viewpoint replies
//! ([`urs_protocol::ViewReply`]) and its configuration once at start (`urs/<cell>/config/arm-bridge/<arm>`).
//!
//! The planning is [`urs_arm`]'s (pure, shared with `urs verify`); this crate wires it to the bus
//! and to an arm:
//! - [`drivers`]: the [`Arm`] interface, the simulator and the UR controller driver.
//! - `exec`: executes one decision, command by command, journalled.
//! - `estop`: the emergency stop, journalled before it is acknowledged.
//! - `view`: the viewpoint queryable for an arm-mounted camera.
//! - [`pending`]: decisions waiting for their manifest, manifests waiting for their decision, on
//!   the injected clock.
//! - `recover`: asking for what the bridge missed (see below).
//! - [`status`]: the status queryable (see below).
//!
//! # Recovering what it missed
//!
//! A put published while this bridge (or the router) is down is lost for it, so it asks whoever
//! serves sessions (consensus: the manifest and decision of every session it decided in the last
//! `serve_decided_ms`; camera-edge: the manifest and state of the sessions it runs):
//! - at start, when it has a journal file: `get urs/<cell>/session/*/**`; every decision served
//!   with its manifest, whose session the journal holds neither as complete nor as accepted and
//!   for which no [`urs_protocol::SessionError`] was served, is executed (a decision served
//!   without its manifest waits for it as a live one does). Without a journal file nothing is
//!   recovered at start: the bridge cannot know what a previous run executed;
//! - when a decision comes whose manifest it does not know: `get urs/<cell>/session/<s>/manifest`,
//!   while the decision waits its `manifest_wait_ms`;
//! - when a manifest has been known for [`AWAIT_FIRST`] without a decision:
//!   `get urs/<cell>/session/<s>/decision` and `.../error`, again after twice as long each time
//!   (at most [`AWAIT_MAX`] apart), given up [`AWAIT_GIVE_UP`] after the manifest came, on the
//!   injected clock.
//!
//! Every reply is decoded and checked by [`decode_keyed`]; only manifests, decisions and errors
//! are read. Queries are bounded: [`recover::MAX_IN_FLIGHT`] at once, [`recover::QUERY_TIMEOUT`]
//! each, [`recover::MAX_REPLIES`] replies, [`recover::MAX_REPLY_BYTES`] bytes and
//! [`recover::MAX_SESSIONS`] sessions per query. Exactly once stays the journal's: a recovered
//! decision for a session it holds as complete moves nothing.
//!
//! # Failed sessions are not executed
//!
//! Every [`urs_protocol::SessionError`] heard (camera-edge's restart or deadline, consensus's
//! failures, this bridge's own refusals) fails its session here too, except a reuse refusal
//! ([`urs_protocol::SessionError::refused_reuse`]: a later manifest under a decided session's id
//! was refused; the session stands and is executed). The last 4096 failed ids are remembered,
//! with those served with an error to a recovery query; a decision for one of them is refused
//! (counted `decisions_refused_failed`, logged, nothing published) unless the journal holds the
//! session as accepted: a session the bridge already works on when its error comes is finished,
//! exactly once (resumed after a restart or a reset like any accepted session), rather than
//! stopped half-way with objects in an unknown state. (Stopping at the next command boundary
//! would need an "abandoned" record in the journal, so that a restart does not resume it.)
//!
//! # The session's end, on query
//!
//! `get urs/<cell>/arm/<arm>/status?session=<id>` (the queryable is declared on
//! `urs/<cell>/arm/<arm>/status`, so `urs/<cell>/arm/*/status?session=<id>` asks every arm of the
//! cell) is answered with at most one [`urs_protocol::ArmStatus`], on key
//! `urs/<cell>/arm/<arm>/status`, the session's latest:
//! - `state: session_complete`: every command of the session is finished and journalled. This
//!   is the status published at the end (`detail: "<n> commands"`), followed by
//!   `, <k> rejected` when `k` of its commands were rejected (placed nothing); after a restart,
//!   from the journal: `seq` 0, `object` 0, `detail: "complete (journal)"` (whether commands were
//!   rejected is not journalled). Final.
//! - `state: rejected`, `seq` 0, `object` 0, `detail: "refused: <reason>"`: the decision was
//!   refused as a whole and nothing moved (it does not fit its manifest, the arm was
//!   emergency-stopped, its manifest never came); the same reason went out as a
//!   [`urs_protocol::SessionError`] on `urs/<cell>/session/<id>/error`. Not journalled: after a
//!   restart such a session is unknown (no reply).
//! - otherwise the latest status the bridge published about the session, in progress or
//!   interrupted: `started`, `picked`, `done` (command `seq` of object `object`); `rejected`
//!   (command `seq` refused, e.g. out of reach; the session goes on with the next one); `failed`
//!   (command `seq` failed during motion; the session resumes at it after a restart or a reset of
//!   the emergency stop); `emergency_stop` / `reset` (the stop engaged or was reset during the
//!   session; it resumes after the reset).
//! - after a restart, before it is resumed, a session the journal holds accepted and unfinished:
//!   `started` (or `emergency_stop` when the bridge came up stopped), `seq` 0,
//!   `detail: "accepted before a restart; <n> commands done"`.
//! - no reply at all: the session is unknown to this bridge (never decided for this arm, or
//!   forgotten: statuses of the last [`status::STATUS_SESSIONS`] sessions and the journal's
//!   complete ids are kept), or the selector has no valid `session` parameter.

pub mod drivers;
mod durable;
mod estop;
mod exec;
pub mod pending;
pub mod recover;
pub mod status;
mod view;

use std::time::Duration;

use tokio::sync::watch;
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{BusError, Counters, SharedClock, Shutdown};
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, ArmState, ArmStatus, Decision, InboundError, Key, SessionManifest,
};

pub use drivers::{Arm, ArmFuture, SimArm};
pub use urs_arm::{
    expected_commands, kinematics, plan, ArmConfig, ArmError, ConfigError, Driver, Joints, Journal,
    JournalError, Limits, Motion, PlanError, Planner, Segment, Step, UrKinematics, Workspace,
    HOME_POSE, HOME_SEED,
};

use durable::Durable;
use pending::{Awaiting, Manifests, Pending};
use recover::{Asker, FailedSessions, Recovered};
use status::StatusBook;

/// Errors of the arm-bridge node.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The bus failed (subscribing, declaring).
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The journal cannot be read or written: refusing to move rather than risk a repeat.
    #[error(transparent)]
    Journal(#[from] JournalError),
    /// A blocking task (a journal write, reading the bins file) died: a panic.
    #[error("a blocking task of the bridge failed")]
    Blocking(#[source] tokio::task::JoinError),
    /// The configuration is inconsistent.
    #[error("configuration")]
    Config(#[from] ConfigError),
    /// The arm's controller cannot be reached.
    #[error("UR controller at {host}")]
    Controller {
        /// The controller's address.
        host: String,
        /// What the driver said.
        #[source]
        source: ArmError,
    },
}

/// Counter names of the arm-bridge (and the bus's `publish_retries`/`publish_failures`).
pub mod counters {
    /// Commands executed.
    pub const EXECUTED: &str = "commands_executed";
    /// Commands refused (target out of reach, ...).
    pub const REJECTED: &str = "commands_rejected";
    /// Decisions for sessions already executed (or in progress): ignored.
    pub const DUPLICATE: &str = "decisions_duplicate";
    /// Decisions whose session's manifest never came.
    pub const UNKNOWN_SESSION: &str = "decisions_unknown_session";
    /// Decisions that do not fit their manifest (unknown objects, missing objects), or messages
    /// whose body names another cell or arm than their key.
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
    /// Sessions resumed from the journal (after a restart, or after a reset).
    pub const RESUMED: &str = "sessions_resumed";
    /// Viewpoints reached for an arm-mounted camera.
    pub const VIEWS: &str = "viewpoints_reached";
    /// Viewpoint requests refused (out of reach, emergency stop, malformed, another arm's).
    pub const VIEWS_REFUSED: &str = "viewpoints_refused";
    /// Changes of the emergency stop the journal could not record (the bridge stays stopped).
    pub const ESTOP_NOT_JOURNALLED: &str = "estop_not_journalled";
    /// Recovery queries sent (at start, for a missing manifest, for a missing decision).
    pub const RECOVERY_QUERIES: &str = "recovery_queries";
    /// Recovery replies dropped (over a bound, or not a manifest, decision or error).
    pub const RECOVERY_DROPPED: &str = "recovery_replies_dropped";
    /// Decisions recovered by a query and taken to execution.
    pub const RECOVERED: &str = "decisions_recovered";
    /// Recovered decisions not executed because an error was served for their session.
    pub const RECOVERED_FAILED: &str = "decisions_recovered_with_error";
    /// Decisions not executed because a [`urs_protocol::SessionError`] failed their session
    /// (heard live, before the session was accepted for execution).
    pub const REFUSED_FAILED: &str = "decisions_refused_failed";
    /// Session errors heard live that fail their session (reuse refusals excluded).
    pub const SESSION_ERRORS: &str = "session_errors_heard";
}

/// Manifests remembered for decisions that come later.
const KNOWN_MANIFESTS: usize = 1024;
/// Failed sessions remembered (their decisions are refused).
const FAILED_SESSIONS: usize = 4096;
/// Decisions that may wait for their manifest at once.
const WAITING_DECISIONS: usize = 64;
/// How long a manifest is known without a decision before the bridge asks for the decision.
pub const AWAIT_FIRST: Duration = Duration::from_secs(10);
/// The longest time between two asks for a missing decision.
pub const AWAIT_MAX: Duration = Duration::from_secs(60);
/// How long after its manifest the bridge stops asking for a session's decision.
pub const AWAIT_GIVE_UP: Duration = Duration::from_secs(30 * 60);
/// Sessions asked for at most per tick.
const ASK_PER_TICK: usize = 4;

/// The session named by an emergency stop before the bridge worked on any.
const IDLE: &str = "idle";

/// The simulated arm of a configuration, at the planner's home.
pub fn sim_arm(config: &ArmConfig) -> Result<SimArm, ConfigError> {
    Ok(SimArm::new(config.planner()?.home(), config.time_scale))
}

/// What the node holds while it runs: the bus, the arm, the journal and the emergency stop.
struct Bridge {
    session: Session,
    config: ArmConfig,
    planner: Planner,
    counters: Counters,
    arm: Box<dyn Arm>,
    journal: Durable,
    /// The emergency stop as the operator last set it: `Some(reason)` while engaged.
    stop: watch::Receiver<Option<String>>,
    /// The emergency stop as journalled and acknowledged.
    stopped: bool,
    /// The session the arm worked on last (named in emergency-stop statuses).
    last_session: String,
    command_key: Key,
    status_key: Key,
    /// What the status queryable answers.
    book: StatusBook,
}

impl Bridge {
    /// Publishes under the common retry policy; a message given up is counted and logged by the
    /// bus, and the node goes on (what it reports next still reaches the others).
    async fn publish<M: urs_protocol::Message>(&self, key: &Key, message: &M) {
        if let Err(e) =
            urs_bus::publish_with_retry(&self.session, key, message, &self.counters).await
        {
            warn!(arm = self.config.arm, %key, "not published: {e}");
        }
    }

    /// Records a status for the status queryable, then publishes it.
    async fn report_status(&self, status: &ArmStatus) {
        if status.session != IDLE {
            self.book.record(status);
        }
        self.publish(&self.status_key, status).await;
    }

    /// Executes every session the journal holds unfinished, at its first unfinished command,
    /// unless the emergency stop is engaged (then they wait for the reset). `why` is logged per
    /// session. A reset seen on the way resumes the round again.
    async fn resume_unfinished(
        &mut self,
        known: &mut Manifests,
        why: &str,
    ) -> Result<(), BridgeError> {
        loop {
            let mut reset = false;
            for (manifest, decision) in self.journal.get().unfinished() {
                let sid = decision.session.clone();
                known.insert(manifest.clone());
                if let Some(reason) = self.stop_reason() {
                    warn!(
                        session = sid,
                        "session accepted and not finished: held until the emergency stop ({reason}) is reset"
                    );
                    continue;
                }
                info!(
                    session = sid,
                    done = self.journal.get().done_count(&sid),
                    "{why}"
                );
                self.counters.incr(counters::RESUMED);
                self.last_session = sid;
                self.execute(&decision, &manifest).await?;
                reset |= self.on_estop().await?;
            }
            if !reset {
                return Ok(());
            }
        }
    }

    /// Records a change of the emergency stop and, after a reset, resumes what the journal holds
    /// unfinished.
    async fn settle_estop(&mut self, known: &mut Manifests) -> Result<(), BridgeError> {
        if self.on_estop().await? {
            self.resume_unfinished(known, "resuming a session after the emergency stop reset")
                .await?;
        }
        Ok(())
    }
}

/// Runs the arm-bridge until `shutdown`. `clock` times the waits (a decision waiting for its
/// manifest); tests pass a [`urs_bus::ManualClock`].
pub async fn run(
    session: Session,
    config: ArmConfig,
    arm: Box<dyn Arm>,
    clock: SharedClock,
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
    // The bins file is read once, here, and travels in the configuration the node publishes.
    let config = tokio::task::spawn_blocking(move || config.resolve())
        .await
        .map_err(BridgeError::Blocking)??;
    let planner = config.planner()?;
    let journal = Durable::open(config.journal.clone()).await?;
    let cell = config.cell.clone();
    let arm_id = config.arm.clone();
    let (mk, dk) = (select::manifests(&cell), select::decisions(&cell));
    let ek = select::estop(&cell, &arm_id);
    let manifests = session
        .declare_subscriber(&mk)
        .await
        .map_err(zerr("subscribe", mk.clone()))?;
    let decisions = session
        .declare_subscriber(&dk)
        .await
        .map_err(zerr("subscribe", dk.clone()))?;
    let errk = select::session_errors(&cell);
    let errors = session
        .declare_subscriber(&errk)
        .await
        .map_err(zerr("subscribe", errk.clone()))?;
    let estop_sub = session
        .declare_subscriber(&ek)
        .await
        .map_err(zerr("subscribe", ek.clone()))?;
    let vk = select::arm_view(&cell, &arm_id);
    let views = session
        .declare_queryable(&vk)
        .await
        .map_err(zerr("declare queryable", vk.clone()))?;
    // A bridge that went down stopped comes up stopped: the journal's state is the first one.
    let journalled_stop = journal.get().estop().map(str::to_string);
    let book = StatusBook::new(&arm_id);
    for id in journal.get().complete_ids() {
        book.mark_complete(id);
    }
    for (_, d) in journal.get().unfinished() {
        book.record(&ArmStatus {
            session: d.session.clone(),
            arm: arm_id.clone(),
            seq: 0,
            object: 0,
            state: if journalled_stop.is_some() {
                ArmState::EmergencyStop
            } else {
                ArmState::Started
            },
            sim_time_ms: arm.time_ms(),
            detail: format!(
                "accepted before a restart; {} commands done",
                journal.get().done_count(&d.session)
            ),
            joints: arm.joints(),
        });
    }
    let sk = Key::ArmStatus {
        cell: cell.clone(),
        arm: arm_id.clone(),
    }
    .to_string();
    let _status_queryable = {
        let (book, key) = (book.clone(), sk.clone());
        session
            .declare_queryable(&sk)
            .callback(move |q| status::answer(&q, &key, &book))
            .await
            .map_err(zerr("declare queryable", sk.clone()))?
    };
    let (asker, mut recovered) = Asker::new(session.clone(), counters.clone());
    if config.journal.is_some() {
        // What was decided while this bridge was down (served by consensus for a while).
        asker.ask(select::open_sessions(&cell));
    }
    let (stop_tx, stop) = watch::channel(journalled_stop.clone());
    let _listener = AbortOnDrop(tokio::spawn(estop::listen(
        estop_sub,
        stop_tx,
        counters.clone(),
    )));
    let _announced = match urs_bus::announce_config(
        &session,
        &cell,
        urs_bus::roles::ARM_BRIDGE,
        &arm_id,
        &config,
        &counters,
    )
    .await
    {
        Ok(a) => Some(a),
        Err(e) => {
            warn!(arm = arm_id, "configuration not announced: {e}");
            None
        }
    };
    let _presence = urs_bus::announce(&session, &cell, urs_bus::roles::ARM_BRIDGE, &arm_id).await?;
    let mut bridge = Bridge {
        command_key: Key::ArmCommand {
            cell: cell.clone(),
            arm: arm_id.clone(),
        },
        status_key: Key::ArmStatus {
            cell: cell.clone(),
            arm: arm_id.clone(),
        },
        session,
        config,
        planner,
        counters,
        arm,
        journal,
        stop,
        stopped: journalled_stop.is_some(),
        last_session: String::from(IDLE),
        book: book.clone(),
    };
    if let Some(reason) = journalled_stop {
        bridge.come_up_stopped(&reason).await;
    }
    let mut known = Manifests::new(KNOWN_MANIFESTS);
    let manifest_wait = Duration::from_millis(bridge.config.manifest_wait_ms);
    let mut waiting = Pending::new(manifest_wait, WAITING_DECISIONS);
    let mut awaiting = Awaiting::new(AWAIT_FIRST, AWAIT_MAX, AWAIT_GIVE_UP, KNOWN_MANIFESTS);
    let mut failed = FailedSessions::new(FAILED_SESSIONS);
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    info!(cell, arm = arm_id, "arm-bridge ready");
    // Sessions a previous run accepted and did not finish: resumed now, from the journal, without
    // waiting for their decision again (consensus decides once); held while stopped.
    bridge
        .resume_unfinished(&mut known, "resuming a session accepted before a restart")
        .await?;
    loop {
        let mut ready: Vec<Decision> = Vec::new();
        tokio::select! {
            _ = shutdown.wait() => break,
            changed = bridge.stop.changed() => {
                if changed.is_err() { break; }
                bridge.stop.borrow_and_update();
                bridge.settle_estop(&mut known).await?;
            }
            q = views.recv_async() => {
                let Ok(q) = q else { break };
                bridge.answer_view(&q, &vk).await;
                // An emergency stop seen during the move was consumed there; record it here.
                bridge.settle_estop(&mut known).await?;
            }
            s = manifests.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(m) = bridge.inbound_manifest(&s) {
                    bridge.learn_manifest(m, &mut known, &mut awaiting, clock.monotonic());
                    ready.extend(waiting.ready(&known));
                }
            }
            s = decisions.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(d) = bridge.inbound_decision(&s) {
                    awaiting.remove(&d.session);
                    bridge.take_decision(d, &known, &mut waiting, &asker, clock.monotonic(), &mut ready);
                }
            }
            s = errors.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(urs_protocol::Inbound::SessionError(e)) = bridge.inbound(&s) {
                    bridge.on_session_error(&e, &mut failed, &mut awaiting);
                }
            }
            b = recovered.recv() => {
                let Some(b) = b else { break };
                for sid in &b.errors {
                    failed.insert(sid);
                }
                bridge.take_recovered(b, &mut known, &mut waiting, &mut awaiting, &asker, clock.monotonic(), &mut ready);
            }
            _ = tick.tick() => {
                for sid in awaiting.due(clock.monotonic(), ASK_PER_TICK) {
                    if bridge.journal.get().is_complete(&sid) || bridge.journal.get().is_accepted(&sid) {
                        awaiting.remove(&sid);
                        continue;
                    }
                    for key in [
                        Key::Decision { cell: cell.clone(), session: sid.clone() },
                        Key::SessionError { cell: cell.clone(), session: sid.clone() },
                    ] {
                        asker.ask(key.to_string());
                    }
                }
                for d in waiting.expire(clock.monotonic()) {
                    bridge.counters.incr(counters::UNKNOWN_SESSION);
                    let reason = format!("decision for session {} whose manifest is unknown; not executed", d.session);
                    warn!("{reason}");
                    bridge.report_error(&d.session, reason).await;
                }
            }
        }
        for decision in ready {
            let Some(manifest) = known.get(&decision.session).cloned() else {
                continue;
            };
            if bridge.refuses_failed(&decision.session, &failed) {
                continue;
            }
            bridge.last_session = decision.session.clone();
            bridge.execute(&decision, &manifest).await?;
            // An emergency stop seen mid-motion was consumed there; record the event here too.
            bridge.settle_estop(&mut known).await?;
        }
    }
    info!(arm = arm_id, "arm-bridge stopped");
    Ok(())
}

impl Bridge {
    /// A session error heard live: unless it is a reuse refusal (the session it names stands),
    /// the session is failed for this bridge, and a decision for it that comes later (or waits
    /// for its manifest) is not executed. A session already accepted for execution is finished
    /// (see [`Bridge::refuses_failed`]).
    fn on_session_error(
        &self,
        e: &urs_protocol::SessionError,
        failed: &mut FailedSessions,
        awaiting: &mut Awaiting,
    ) {
        if e.refused_reuse().is_some() {
            info!(
                session = e.session,
                "a later manifest under this session id was refused; the session stands"
            );
            return;
        }
        if failed.insert(&e.session) {
            self.counters.incr(counters::SESSION_ERRORS);
            awaiting.remove(&e.session);
            info!(
                session = e.session,
                stage = e.stage,
                "session failed ({:?}: {}); its decision will not be executed",
                e.code,
                e.reason
            );
        }
    }

    /// Whether a ready decision is refused because its session failed: only when the journal
    /// holds the session neither as accepted nor as complete. A session accepted before its
    /// error came is finished (the journal owns it: resumed after a restart or a reset, exactly
    /// once); stopping it half-way would leave objects unsorted that no re-run can tell apart.
    fn refuses_failed(&self, sid: &str, failed: &FailedSessions) -> bool {
        let j = self.journal.get();
        if !failed.contains(sid) || j.is_accepted(sid) || j.is_complete(sid) {
            return false;
        }
        self.counters.incr(counters::REFUSED_FAILED);
        warn!(
            session = sid,
            "decision for a session that failed (a session error was published); not executed"
        );
        true
    }

    /// Remembers a manifest (live or recovered); its decision is awaited unless the journal
    /// already holds the session.
    fn learn_manifest(
        &self,
        m: SessionManifest,
        known: &mut Manifests,
        awaiting: &mut Awaiting,
        now: Duration,
    ) {
        let j = self.journal.get();
        if !(j.is_complete(&m.session) || j.is_accepted(&m.session)) {
            awaiting.insert(&m.session, now);
        }
        known.insert(m);
    }

    /// A decision (live or recovered): ready when its manifest is known, else waiting for it
    /// while the manifest is asked for.
    fn take_decision(
        &self,
        d: Decision,
        known: &Manifests,
        waiting: &mut Pending,
        asker: &Asker,
        now: Duration,
        ready: &mut Vec<Decision>,
    ) {
        if known.contains(&d.session) {
            ready.push(d);
            return;
        }
        let key = Key::Manifest {
            cell: self.config.cell.clone(),
            session: d.session.clone(),
        };
        if waiting.push(d, now) {
            if !asker.ask(key.to_string()) {
                warn!(%key, "too many recovery queries in flight; waiting for the manifest to be published");
            }
        } else {
            self.counters.incr(counters::UNKNOWN_SESSION);
        }
    }

    /// What a recovery query brought: its manifests remembered, its decisions taken unless the
    /// journal holds their session (complete, or accepted and resumed from the journal) or an
    /// error was served for it.
    #[allow(clippy::too_many_arguments)]
    fn take_recovered(
        &self,
        b: Recovered,
        known: &mut Manifests,
        waiting: &mut Pending,
        awaiting: &mut Awaiting,
        asker: &Asker,
        now: Duration,
        ready: &mut Vec<Decision>,
    ) {
        for sid in &b.errors {
            awaiting.remove(sid);
        }
        for m in b.manifests {
            if self.journal.get().is_complete(&m.session) || known.contains(&m.session) {
                continue;
            }
            self.learn_manifest(m, known, awaiting, now);
        }
        ready.extend(waiting.ready(known));
        for d in b.decisions {
            awaiting.remove(&d.session);
            let j = self.journal.get();
            if j.is_complete(&d.session) || j.is_accepted(&d.session) {
                continue;
            }
            if b.errors.contains(&d.session) {
                self.counters.incr(counters::RECOVERED_FAILED);
                warn!(
                    session = d.session,
                    selector = b.selector,
                    "recovered decision not executed: an error was served for its session"
                );
                continue;
            }
            if waiting.contains(&d.session) || ready.iter().any(|r| r.session == d.session) {
                continue;
            }
            info!(
                session = d.session,
                selector = b.selector,
                "decision recovered"
            );
            self.counters.incr(counters::RECOVERED);
            self.take_decision(d, known, waiting, asker, now, ready);
        }
    }

    /// A manifest from a sample, or `None` (counted) when it does not decode or fit its key.
    fn inbound_manifest(&self, s: &urs_bus::zenoh::sample::Sample) -> Option<SessionManifest> {
        match self.inbound(s)? {
            urs_protocol::Inbound::Manifest(m) => Some(m),
            _ => None,
        }
    }

    /// A decision from a sample, or `None` (counted) when it does not decode or fit its key.
    fn inbound_decision(&self, s: &urs_bus::zenoh::sample::Sample) -> Option<Decision> {
        match self.inbound(s)? {
            urs_protocol::Inbound::Decision(d) => Some(d),
            _ => None,
        }
    }

    fn inbound(&self, s: &urs_bus::zenoh::sample::Sample) -> Option<urs_protocol::Inbound> {
        inbound(&self.counters, s)
    }
}

/// Decodes a sample through [`decode_keyed`]: a body that names another cell, session or arm than
/// its key counts as invalid, anything else that does not decode as malformed.
fn inbound(
    counters: &Counters,
    s: &urs_bus::zenoh::sample::Sample,
) -> Option<urs_protocol::Inbound> {
    decode(counters, s.key_expr().as_str(), &s.payload().to_bytes())
}

/// [`inbound`] of a key and its payload (a sample's, or a query reply's).
fn decode(counters: &Counters, key: &str, payload: &[u8]) -> Option<urs_protocol::Inbound> {
    match decode_keyed(key, payload) {
        Ok((_, m)) => Some(m),
        Err(e @ InboundError::Mismatch { .. }) => {
            counters.incr(counters::INVALID);
            warn!("refused: {e}");
            None
        }
        Err(e) => {
            counters.incr(counters::MALFORMED);
            warn!("malformed: {e}");
            None
        }
    }
}

/// Aborts a helper task when the bridge returns, however it returns.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Opens a Zenoh session and runs the bridge on the arm of `config.driver` until `shutdown`
/// (`urs node arm-bridge`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    config: ArmConfig,
    shutdown: Shutdown,
) -> Result<(), BridgeError> {
    let arm: Box<dyn Arm> = match config.driver {
        Driver::Sim => Box::new(sim_arm(&config)?),
        Driver::Ur => Box::new(
            drivers::UrArm::connect(&drivers::UrConfig::new(
                &config.ur_host,
                config.ur_script_port,
                config.ur_rtde_port,
            ))
            .await
            .map_err(|source| BridgeError::Controller {
                host: config.ur_host.clone(),
                source,
            })?,
        ),
    };
    let session = urs_bus::open(bus).await?;
    run(
        session,
        config,
        arm,
        urs_bus::SystemClock::shared(),
        Counters::default(),
        shutdown,
    )
    .await
}
