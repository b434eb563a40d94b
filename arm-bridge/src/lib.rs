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
//! - when a manifest has been known for [`ArmConfig::await_first_ms`] without a decision:
//!   `get urs/<cell>/session/<s>/decision` and `.../error`, again after twice as long each time
//!   (at most [`ArmConfig::await_max_ms`] apart), given up [`ArmConfig::await_give_up_ms`] after
//!   the manifest came, on the injected clock.
//!
//! Every reply is decoded and checked by [`decode_keyed`]; only manifests, decisions and errors
//! are read. Queries are bounded: [`recover::MAX_IN_FLIGHT`] at once, [`recover::QUERY_TIMEOUT`]
//! each, [`recover::MAX_REPLIES`] replies, [`recover::MAX_REPLY_BYTES`] bytes and
//! [`recover::MAX_SESSIONS`] sessions per query. Exactly once stays the journal's: a recovered
//! decision for a session it holds as complete moves nothing.
//!
//! # One manifest per session, and decisions that fit it
//!
//! The first manifest of a session is the one kept ([`pending::Manifests`]), never a later one.
//! A different manifest under the id of a session the journal does not hold fails the session:
//! the bridge publishes a [`urs_protocol::SessionError`] with code `conflicting_manifest` once
//! and never executes it. Under the id of a session the journal holds (accepted or complete) it
//! is a reused id: ignored (counted `manifests_conflicting`), the journal's manifest is executed.
//! A decision is checked against its manifest ([`urs_arm::check_fits`]: session, cell, bins,
//! objects) before any per-bin state is computed. The manifest memory is bounded in count and
//! bytes (`manifests_shed`), the decisions waiting for a manifest too.
//!
//! # Failed sessions are not executed
//!
//! Every [`urs_protocol::SessionError`] heard (camera-edge's restart or deadline, consensus's
//! failures, this bridge's own refusals) fails its session here too, except a reuse refusal
//! ([`urs_protocol::SessionError::refused_reuse`]: a later manifest under a decided session's id
//! was refused; the session stands and is executed). The last 4096 failed ids are remembered,
//! with those served with an error to a recovery query; a decision for one of them is refused
//! (counted `decisions_refused_failed`, logged, nothing published) unless the journal holds the
//! session as accepted.
//!
//! A session the journal holds accepted when its error comes is stopped at the next command
//! boundary, never mid-motion: while it executes, the bridge drains the cell's session errors
//! before every command, so the command moving when the error comes ends (placed, journalled),
//! the arm is halted where it rests (between two commands, as after an emergency stop), and the
//! session is journalled `failed` with the reason (synced before anything is reported, so a
//! restart never resumes it and a decision for it again moves nothing), then reported `failed`
//! (see below; counted `sessions_failed_mid_execution`). A session held accepted but not moving
//! (waiting for a reset, or interrupted) is failed the same way when its error is heard. The
//! commands done before stay done, exactly once; the rest are never commanded. Errors published
//! by an arm-bridge itself (stage `arm-bridge`: a halt or a failed command it reports, after
//! which it resumes the session at a reset or a restart) do not stop a session. An error served
//! to a recovery query (consensus serves the first error of each session it has decided, with
//! the decision) counts as heard: a restarted bridge whose journal holds unfinished sessions
//! waits for its first recovery answer (up to the query's bound and a second) before it resumes
//! them, so a session that failed while the bridge was down (camera-edge gave up on it, say) is
//! given up (`failed`, below), not moved on.
//!
//! camera-edge treats such a `failed` status (detail starting
//! [`urs_protocol::ABANDONED_PREFIX`]) as the session's end once the arm has executed any of it:
//! from its first command's status on, only the arm's word ends a session (an error of another
//! node is held until the arm stops or completes), so camera-edge never reports failed a session
//! the arm placed whole, nor executed one it gave up.
//!
//! # The session's end, on query
//!
//! `get urs/<cell>/arm/<arm>/status?session=<id>` (the queryable is declared on
//! `urs/<cell>/arm/<arm>/status`, so `urs/<cell>/arm/*/status?session=<id>` asks every arm of the
//! cell) is answered with at most one [`urs_protocol::ArmStatus`], on key
//! `urs/<cell>/arm/<arm>/status`, the session's latest:
//! - `state: session_complete`: every command of the session is finished and journalled. This
//!   is the status published at the end (`detail: "<n> commands"`), followed by
//!   `, <k> rejected` when `k` of its commands were rejected (placed nothing; the count is the
//!   journal's, so it covers rejections before a restart); after a restart, from the journal:
//!   `seq` 0, `object` 0, `detail: "complete (journal)"`, followed by `, <k> rejected` likewise.
//!   Final.
//! - `state: failed` with `detail` starting `session failed: <stage> (<code>): <reason>; stopped
//!   before command <seq> (object <object>), <d> of <n> commands finished (<k> rejected), the rest
//!   not executed` (`seq`/`object`: the command not started; `stopped, <d> commands finished ...`
//!   with `seq` 0 for a session that was not moving): a session error came while the session was
//!   accepted (see above). Journalled: after a restart the same detail, `seq` 0,
//!   `object` 0. Final: camera-edge failed the session on the same error.
//! - `state: rejected`, `seq` 0, `object` 0, `detail: "refused: <reason>"`: the decision was
//!   refused as a whole and nothing moved (it does not fit its manifest, the arm was
//!   emergency-stopped, its manifest never came); the same reason went out as a
//!   [`urs_protocol::SessionError`] on `urs/<cell>/session/<id>/error`. Not journalled: after a
//!   restart such a session is unknown (no reply).
//! - otherwise the latest status the bridge published about the session, in progress or
//!   interrupted: `started`, `picked`, `done` (command `seq` of object `object`); `rejected`
//!   (command `seq` refused, e.g. out of reach; journalled with its reason, never retried after a
//!   restart; the session goes on with the next one); `failed`
//!   (command `seq` failed during motion; the session resumes at it after a restart or a reset of
//!   the emergency stop); `emergency_stop` / `reset` (the stop engaged or was reset during the
//!   session; it resumes after the reset).
//! - after a restart, before it is resumed, a session the journal holds accepted and unfinished:
//!   `started` (or `emergency_stop` when the bridge came up stopped), `seq` 0,
//!   `detail: "accepted before a restart; <n> commands done (<k> rejected)"`.
//! - no reply at all: the session is unknown to this bridge (never decided for this arm, or
//!   forgotten: statuses of the last [`status::STATUS_SESSIONS`] sessions and the journal's
//!   complete ids are kept), or the selector has no valid `session` parameter.

pub mod drivers;
mod durable;
mod estop;
mod exec;
mod node;
pub mod pending;
pub mod recover;
pub mod status;
mod view;

use urs_bus::{BusError, Counters, Shutdown};

pub use drivers::{Arm, ArmFuture, SimArm};
pub use node::run;
pub use urs_arm::{
    check_fits, expected_commands, kinematics, plan, ArmConfig, ArmError, ConfigError, Driver,
    Joints, Journal, JournalError, Limits, Motion, PlanError, Planner, Segment, Step, UrKinematics,
    Workspace, HOME_POSE, HOME_SEED,
};

use durable::Durable;
use pending::{Awaiting, Manifests, Pending};
use recover::{Ask, Asker, FailedSessions, Recovered};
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
    /// Different manifests under the id of a known session (the first is kept; the session is
    /// failed unless the journal already holds it).
    pub const MANIFEST_CONFLICTS: &str = "manifests_conflicting";
    /// Sessions given up before their end because an error was published for them while the
    /// journal held them accepted (stopped between two commands, journalled failed).
    pub const ABANDONED: &str = "sessions_failed_mid_execution";
    /// Manifests forgotten to stay within the manifest memory's count and byte caps.
    pub const MANIFESTS_SHED: &str = "manifests_shed";
    /// Picks rejected because their bin was full (`--bin-capacity`).
    pub const BIN_FULL: &str = "commands_rejected_bin_full";
    /// Bin-emptied events taken in (each once).
    pub const BINS_EMPTIED: &str = "bins_emptied";
}

/// Manifests remembered for decisions that come later.
const KNOWN_MANIFESTS: usize = 1024;
/// Failed sessions remembered (their decisions are refused).
const FAILED_SESSIONS: usize = 4096;
/// Decisions that may wait for their manifest at once.
const WAITING_DECISIONS: usize = 64;
/// Sessions asked for at most per tick.
const ASK_PER_TICK: usize = 4;

/// The session named by an emergency stop before the bridge worked on any.
const IDLE: &str = "idle";

/// The simulated arm of a configuration, at the planner's home.
pub fn sim_arm(config: &ArmConfig) -> Result<SimArm, ConfigError> {
    Ok(SimArm::new(config.planner()?.home(), config.time_scale))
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
