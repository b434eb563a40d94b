//! arm-bridge: turns each decision into pick-and-place motions and executes them on an arm,
//! exactly once per session, also across its own restarts (an append-only journal), and never
//! moves after an emergency stop until it is reset, also across its own restarts.
//!
//! In: `urs/<cell>/session/*/manifest` (pick poses), `urs/<cell>/session/*/decision`,
//! `urs/<cell>/arm/<arm>/estop` ([`urs_protocol::EStop`]) and viewpoint queries on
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
//! - [`pending`]: decisions waiting for their manifest, on the injected clock.

pub mod drivers;
mod durable;
mod estop;
mod exec;
pub mod pending;
mod view;

use std::time::Duration;

use tokio::sync::watch;
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{BusError, Counters, SharedClock, Shutdown};
use urs_protocol::keys::select;
use urs_protocol::{decode_keyed, Decision, InboundError, Key, SessionManifest};

pub use drivers::{Arm, ArmFuture, SimArm};
pub use urs_arm::{
    expected_commands, kinematics, plan, ArmConfig, ArmError, ConfigError, Driver, Joints, Journal,
    JournalError, Limits, Motion, PlanError, Planner, Segment, Step, UrKinematics, Workspace,
    HOME_POSE, HOME_SEED,
};

use durable::Durable;
use pending::{Manifests, Pending};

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
}

/// Manifests remembered for decisions that come later.
const KNOWN_MANIFESTS: usize = 1024;
/// Decisions that may wait for their manifest at once.
const WAITING_DECISIONS: usize = 64;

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
        last_session: String::from("idle"),
    };
    if let Some(reason) = journalled_stop {
        bridge.come_up_stopped(&reason).await;
    }
    let mut known = Manifests::new(KNOWN_MANIFESTS);
    let manifest_wait = Duration::from_millis(bridge.config.manifest_wait_ms);
    let mut waiting = Pending::new(manifest_wait, WAITING_DECISIONS);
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
                    known.insert(m);
                    ready.extend(waiting.ready(&known));
                }
            }
            s = decisions.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(d) = bridge.inbound_decision(&s) {
                    if known.contains(&d.session) {
                        ready.push(d);
                    } else if !waiting.push(d, clock.monotonic()) {
                        bridge.counters.incr(counters::UNKNOWN_SESSION);
                    }
                }
            }
            _ = tick.tick() => {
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
    match decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes()) {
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
