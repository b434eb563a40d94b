//! The arm-bridge's event loop: what the node holds while it runs ([`Bridge`]), the loop over its
//! subscriptions, queries and timers ([`run`]), and the typed decode of what it receives.

use std::time::Duration;

use tokio::sync::watch;
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{AbortOnDrop, BusError, Counters, SharedClock, Shutdown};
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, ArmState, ArmStatus, Decision, ErrorCode, InboundError, Key, SessionManifest,
};

use crate::pending::Learned;
use crate::*;

/// A second, different manifest under the id of a session the bridge does not hold yet: the
/// session failed, and the alarm to publish.
pub(crate) struct Conflict {
    pub(crate) session: String,
    pub(crate) reason: String,
}

/// What the node holds while it runs: the bus, the arm, the journal and the emergency stop.
pub(crate) struct Bridge {
    pub(crate) session: Session,
    pub(crate) config: ArmConfig,
    pub(crate) planner: Planner,
    pub(crate) counters: Counters,
    pub(crate) arm: Box<dyn Arm>,
    pub(crate) journal: Durable,
    /// The emergency stop as the operator last set it: `Some(reason)` while engaged.
    pub(crate) stop: watch::Receiver<Option<String>>,
    /// The emergency stop as journalled and acknowledged.
    pub(crate) stopped: bool,
    /// The session the arm worked on last (named in emergency-stop statuses).
    pub(crate) last_session: String,
    pub(crate) command_key: Key,
    pub(crate) status_key: Key,
    /// What the status queryable answers.
    pub(crate) book: StatusBook,
    /// The live session errors of the cell (`urs/<cell>/session/*/error`): read by the loop, and
    /// drained between two commands of a session, so that an error for it stops it there.
    pub(crate) errors: FifoSubscriber,
    /// Session errors drained during an execution, for the loop to take in afterwards.
    pub(crate) heard: Vec<urs_protocol::SessionError>,
    /// The cell's bin-emptied events (`urs/<cell>/bins/empty/*`): read by the loop, and drained
    /// before a pick into a full bin, so a bin emptied during a session takes objects again.
    pub(crate) emptied: FifoSubscriber,
}

/// A subscriber on some of the cell's keys (session errors, bin-emptied events).
pub(crate) type FifoSubscriber = urs_bus::zenoh::pubsub::Subscriber<
    urs_bus::zenoh::handlers::FifoChannelHandler<urs_bus::zenoh::sample::Sample>,
>;

impl Bridge {
    /// Publishes under the common retry policy; a message given up is counted and logged by the
    /// bus, and the node goes on (what it reports next still reaches the others).
    pub(crate) async fn publish<M: urs_protocol::Message>(&self, key: &Key, message: &M) {
        if let Err(e) =
            urs_bus::publish_with_retry(&self.session, key, message, &self.counters).await
        {
            warn!(arm = self.config.arm, %key, "not published: {e}");
        }
    }

    /// Records a status for the status queryable, then publishes it.
    pub(crate) async fn report_status(&self, status: &ArmStatus) {
        if status.session != IDLE {
            self.book.record(status);
        }
        self.publish(&self.status_key, status).await;
    }

    /// Executes every session the journal holds unfinished, at its first unfinished command,
    /// unless the emergency stop is engaged (then they wait for the reset). `why` is logged per
    /// session. A reset seen on the way resumes the round again.
    pub(crate) async fn resume_unfinished(
        &mut self,
        known: &mut Manifests,
        why: &str,
    ) -> Result<(), BridgeError> {
        loop {
            let mut reset = false;
            for (manifest, decision) in self.journal.get().unfinished() {
                let sid = decision.session.clone();
                // The journal's manifest is the one accepted: the first this bridge learned.
                let _ = known.insert(manifest.clone());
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
    pub(crate) async fn settle_estop(&mut self, known: &mut Manifests) -> Result<(), BridgeError> {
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
        move |e: urs_bus::zenoh::Error| BridgeError::Bus(BusError::Zenoh { op, key, source: e })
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
    let bk = select::bins_emptied(&cell);
    let emptied = session
        .declare_subscriber(&bk)
        .await
        .map_err(zerr("subscribe", bk.clone()))?;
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
        book.set_rejected(id, journal.get().rejected_count(id) as u32);
    }
    for (id, reason) in journal.get().failed_ids() {
        book.mark_failed(id, reason);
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
                "accepted before a restart; {} commands done ({} rejected)",
                journal.get().done_count(&d.session),
                journal.get().rejected_count(&d.session)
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
        errors,
        heard: Vec::new(),
        emptied,
    };
    if let Some(reason) = journalled_stop {
        bridge.come_up_stopped(&reason).await;
    }
    let mut books = Books::new(&bridge.config);
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    info!(cell, arm = arm_id, "arm-bridge ready");
    if bridge.config.journal.is_some() && !bridge.journal.get().unfinished().is_empty() {
        // Before a session the journal holds moves again, what the cell says of it: an error
        // published while this bridge was down (consensus serves it with the decided session)
        // gives it up, as camera-edge already reported it failed.
        match tokio::time::timeout(STARTUP_RECOVERY_WAIT, recovered.recv()).await {
            Ok(Some(b)) => {
                let now = clock.monotonic();
                bridge.apply_recovered(b, &mut books, &asker, now).await?;
            }
            Ok(None) => {}
            Err(_) => warn!(
                arm = arm_id,
                "no answer from the cell within {STARTUP_RECOVERY_WAIT:?}; resuming the journal's sessions"
            ),
        }
    }
    // Sessions a previous run accepted and did not finish: resumed now, from the journal, without
    // waiting for their decision again (consensus decides once); held while stopped.
    bridge
        .resume_unfinished(
            &mut books.known,
            "resuming a session accepted before a restart",
        )
        .await?;
    bridge
        .run_ready(
            std::mem::take(&mut books.ready),
            &mut books.known,
            &books.failed,
        )
        .await?;
    loop {
        // Errors drained while a session executed: taken in as if heard here.
        for e in std::mem::take(&mut bridge.heard) {
            bridge
                .on_session_error(&e, &mut books.failed, &mut books.awaiting)
                .await?;
        }
        tokio::select! {
            _ = shutdown.wait() => break,
            changed = bridge.stop.changed() => {
                if changed.is_err() { break; }
                bridge.stop.borrow_and_update();
                bridge.settle_estop(&mut books.known).await?;
            }
            q = views.recv_async() => {
                let Ok(q) = q else { break };
                bridge.answer_view(&q, &vk).await;
                // An emergency stop seen during the move was consumed there; record it here.
                bridge.settle_estop(&mut books.known).await?;
            }
            s = manifests.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(m) = bridge.inbound_manifest(&s) {
                    if let Some(c) = bridge.learn_manifest(m, &mut books.known, &mut books.awaiting, &mut books.failed, clock.monotonic()) {
                        bridge.report_conflict(c).await;
                    }
                    books.ready.extend(books.waiting.ready(&books.known));
                }
            }
            s = decisions.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(d) = bridge.inbound_decision(&s) {
                    books.awaiting.remove(&d.session);
                    bridge.take_decision(d, &books.known, &mut books.waiting, &asker, clock.monotonic(), &mut books.ready);
                }
            }
            s = bridge.emptied.recv_async() => {
                let Ok(s) = s else { break };
                bridge.on_emptied_sample(&s).await?;
            }
            s = bridge.errors.recv_async() => {
                let Ok(s) = s else { break };
                if let Some(urs_protocol::Inbound::SessionError(e)) = bridge.inbound(&s) {
                    bridge.on_session_error(&e, &mut books.failed, &mut books.awaiting).await?;
                }
            }
            b = recovered.recv() => {
                let Some(b) = b else { break };
                bridge.apply_recovered(b, &mut books, &asker, clock.monotonic()).await?;
            }
            _ = tick.tick() => {
                for sid in books.awaiting.due(clock.monotonic(), ASK_PER_TICK) {
                    if bridge.journal.get().is_finished(&sid) || bridge.journal.get().is_accepted(&sid) {
                        books.awaiting.remove(&sid);
                        continue;
                    }
                    for key in [
                        Key::Decision { cell: cell.clone(), session: sid.clone() },
                        Key::SessionError { cell: cell.clone(), session: sid.clone() },
                    ] {
                        asker.ask(key.to_string());
                    }
                }
                for d in books.waiting.expire(clock.monotonic()) {
                    bridge.counters.incr(counters::UNKNOWN_SESSION);
                    let reason = format!("decision for session {} whose manifest is unknown; not executed", d.session);
                    warn!("{reason}");
                    bridge.report_error(&d.session, reason).await;
                }
            }
        }
        bridge
            .run_ready(
                std::mem::take(&mut books.ready),
                &mut books.known,
                &books.failed,
            )
            .await?;
    }
    info!(arm = arm_id, "arm-bridge stopped");
    Ok(())
}

/// The session loop's books: what the bridge knows of the cell's sessions between messages.
pub(crate) struct Books {
    /// Manifests heard, by session.
    pub known: Manifests,
    /// Decisions that wait for their manifest.
    pub waiting: Pending,
    /// Sessions whose decision is awaited (asked again when late).
    pub awaiting: Awaiting,
    /// Sessions failed for this bridge: a decision for them is not executed.
    pub failed: FailedSessions,
    /// Decisions ready to execute, in order.
    pub ready: Vec<Decision>,
}

impl Books {
    /// Empty books, bounded and timed by `config`.
    pub(crate) fn new(config: &ArmConfig) -> Self {
        let ms = Duration::from_millis;
        Books {
            known: Manifests::new(KNOWN_MANIFESTS),
            waiting: Pending::new(ms(config.manifest_wait_ms), WAITING_DECISIONS),
            awaiting: Awaiting::new(
                ms(config.await_first_ms),
                ms(config.await_max_ms),
                ms(config.await_give_up_ms),
                KNOWN_MANIFESTS,
            ),
            failed: FailedSessions::new(FAILED_SESSIONS),
            ready: Vec::new(),
        }
    }
}

/// How long a restarted bridge whose journal holds unfinished sessions waits for the cell's
/// answer to its first recovery query before it resumes them (the query's own bound, and a
/// margin).
const STARTUP_RECOVERY_WAIT: Duration =
    Duration::from_millis(crate::recover::QUERY_TIMEOUT.as_millis() as u64 + 1000);

impl Bridge {
    /// Executes the decisions made ready, in order, unless their session failed meanwhile.
    async fn run_ready(
        &mut self,
        ready: Vec<Decision>,
        known: &mut Manifests,
        failed: &FailedSessions,
    ) -> Result<(), BridgeError> {
        for decision in ready {
            let Some(manifest) = known.get(&decision.session).cloned() else {
                continue;
            };
            if self.refuses_failed(&decision.session, failed) {
                continue;
            }
            self.last_session = decision.session.clone();
            self.execute(&decision, &manifest).await?;
            // An emergency stop seen mid-motion was consumed there; record the event here too.
            self.settle_estop(known).await?;
        }
        Ok(())
    }

    /// A recovery batch taken in: its errors count as heard (a session held in the journal is
    /// given up), then its manifests and decisions ([`Bridge::take_recovered`]), conflicts
    /// reported.
    async fn apply_recovered(
        &mut self,
        b: Recovered,
        books: &mut Books,
        asker: &Asker,
        now: Duration,
    ) -> Result<(), BridgeError> {
        for e in b.errors.values() {
            self.on_session_error(e, &mut books.failed, &mut books.awaiting)
                .await?;
        }
        for c in self.take_recovered(b, books, asker, now) {
            self.report_conflict(c).await;
        }
        Ok(())
    }
}

impl Bridge {
    /// A session error heard live: unless it is a reuse refusal (the session it names stands),
    /// the session is failed for this bridge, and a decision for it that comes later (or waits
    /// for its manifest) is not executed. A session the journal holds accepted and unfinished
    /// (held by the emergency stop, or interrupted) is failed in the journal at once and never
    /// resumed ([`Bridge::abandon`]), unless the error is this bridge's own (see
    /// [`fails_execution`]); one executing is stopped before its next command (see `exec`).
    pub(crate) async fn on_session_error(
        &mut self,
        e: &urs_protocol::SessionError,
        failed: &mut FailedSessions,
        awaiting: &mut Awaiting,
    ) -> Result<(), BridgeError> {
        if e.refused_reuse().is_some() {
            info!(
                session = e.session,
                "a later manifest under this session id was refused; the session stands"
            );
            return Ok(());
        }
        let held = self
            .journal
            .get()
            .accepted(&e.session)
            .map(|(m, _)| m.created_ns);
        if let Some(created_ns) = held {
            if fails_execution(e, created_ns) {
                self.abandon(&e.session, &error_reason(e), None, None)
                    .await?;
            }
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
        Ok(())
    }

    /// Whether a ready decision is refused because its session failed: only when the journal
    /// holds the session neither as accepted nor as complete. A session accepted before its
    /// error came is finished (the journal owns it: resumed after a restart or a reset, exactly
    /// once); stopping it half-way would leave objects unsorted that no re-run can tell apart.
    pub(crate) fn refuses_failed(&self, sid: &str, failed: &FailedSessions) -> bool {
        let j = self.journal.get();
        if !failed.contains(sid) || j.is_accepted(sid) || j.is_finished(sid) {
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
    /// already holds the session. The first manifest of a session is the one kept: a different
    /// one under the id of a session the journal does not hold (not accepted, not complete) fails
    /// the session ([`Conflict`]: the caller publishes it; the session is in `failed` at once, so
    /// its decision is never executed). Under the id of a session the journal holds, it is a
    /// reused id (consensus refuses it): the session stands, the journal's manifest is executed.
    pub(crate) fn learn_manifest(
        &self,
        m: SessionManifest,
        known: &mut Manifests,
        awaiting: &mut Awaiting,
        failed: &mut FailedSessions,
        now: Duration,
    ) -> Option<Conflict> {
        let sid = m.session.clone();
        let held = {
            let j = self.journal.get();
            j.is_finished(&sid) || j.is_accepted(&sid)
        };
        let (learned, shed) = known.insert(m);
        if !shed.is_empty() {
            self.counters
                .add(counters::MANIFESTS_SHED, shed.len() as u64);
            warn!(
                shed = shed.len(),
                bytes = known.bytes(),
                "manifest memory full; the oldest manifests were forgotten"
            );
        }
        match learned {
            Learned::New => {
                if !held {
                    awaiting.insert(&sid, now);
                }
                None
            }
            Learned::Duplicate => None,
            Learned::Conflict { .. } if held => {
                self.counters.incr(counters::MANIFEST_CONFLICTS);
                warn!(
                    session = sid,
                    "a different manifest under the id of a session this bridge holds; ignored, the first one stands"
                );
                None
            }
            Learned::Conflict {
                kept_ns,
                refused_ns,
                first,
            } => {
                self.counters.incr(counters::MANIFEST_CONFLICTS);
                awaiting.remove(&sid);
                failed.insert(&sid);
                if !first {
                    // Reported at the first conflict already.
                    return None;
                }
                let reason = format!(
                    "two different manifests under session id {sid} (created_ns {kept_ns} kept, {refused_ns} refused): the session is failed and will not be executed; run it again under a new id"
                );
                warn!(session = sid, "{reason}");
                Some(Conflict {
                    session: sid,
                    reason,
                })
            }
        }
    }

    /// Publishes the alarm of a [`Conflict`]: a [`urs_protocol::SessionError`] with code
    /// `conflicting_manifest` on the session's error key.
    pub(crate) async fn report_conflict(&self, conflict: Conflict) {
        self.report_error_code(
            &conflict.session,
            ErrorCode::ConflictingManifest,
            conflict.reason,
        )
        .await;
    }

    /// A decision (live or recovered): ready when its manifest is known, else waiting for it
    /// while the manifest is asked for.
    pub(crate) fn take_decision(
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
        let parked = d.session.clone();
        let shed = waiting.push(d, now);
        for old in &shed {
            self.counters.incr(counters::UNKNOWN_SESSION);
            warn!(
                session = old.session,
                waiting = waiting.len(),
                bytes = waiting.bytes(),
                "too many decisions wait for their manifest; dropped (the one that waited longest, or one over the byte bound alone)"
            );
        }
        if waiting.contains(&parked) && !asker.ask_as(Ask::Stranger, key.to_string()) {
            warn!(%key, "too many recovery queries in flight; waiting for the manifest to be published");
        }
    }

    /// What a recovery query brought: its manifests remembered, its decisions taken unless the
    /// journal holds their session (complete, or accepted and resumed from the journal) or an
    /// error was served for it.
    pub(crate) fn take_recovered(
        &self,
        b: Recovered,
        books: &mut Books,
        asker: &Asker,
        now: Duration,
    ) -> Vec<Conflict> {
        let Books {
            known,
            waiting,
            awaiting,
            failed,
            ready,
        } = books;
        let mut conflicts = Vec::new();
        for sid in b.errors.keys() {
            awaiting.remove(sid);
        }
        for m in b.manifests {
            if self.journal.get().is_finished(&m.session) {
                continue;
            }
            conflicts.extend(self.learn_manifest(m, known, awaiting, failed, now));
        }
        ready.extend(waiting.ready(known));
        for d in b.decisions {
            awaiting.remove(&d.session);
            let j = self.journal.get();
            if j.is_finished(&d.session) || j.is_accepted(&d.session) {
                continue;
            }
            if b.errors.contains_key(&d.session) {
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
        conflicts
    }

    /// A manifest from a sample, or `None` (counted) when it does not decode or fit its key.
    pub(crate) fn inbound_manifest(
        &self,
        s: &urs_bus::zenoh::sample::Sample,
    ) -> Option<SessionManifest> {
        match self.inbound(s)? {
            urs_protocol::Inbound::Manifest(m) => Some(m),
            _ => None,
        }
    }

    /// A decision from a sample, or `None` (counted) when it does not decode or fit its key.
    pub(crate) fn inbound_decision(&self, s: &urs_bus::zenoh::sample::Sample) -> Option<Decision> {
        match self.inbound(s)? {
            urs_protocol::Inbound::Decision(d) => Some(d),
            _ => None,
        }
    }

    pub(crate) fn inbound(
        &self,
        s: &urs_bus::zenoh::sample::Sample,
    ) -> Option<urs_protocol::Inbound> {
        inbound(&self.counters, s)
    }
}

/// Whether a session error stops the execution of a session the journal holds accepted, whose
/// manifest was created at `created_ns`: every error that fails the session
/// ([`urs_protocol::SessionError::fails`]) except the arm-bridge's own (stage `arm-bridge`: a
/// halt or a failed command it reports itself, after which the session resumes at a reset or a
/// restart).
pub(crate) fn fails_execution(e: &urs_protocol::SessionError, created_ns: u64) -> bool {
    e.stage != "arm-bridge" && e.fails(Some(created_ns))
}

/// The reason a session error gives, as the journal and the status say it.
pub(crate) fn error_reason(e: &urs_protocol::SessionError) -> String {
    format!("{} ({:?}): {}", e.stage, e.code, e.reason)
}

/// Decodes a sample through [`decode_keyed`]: a body that names another cell, session or arm than
/// its key counts as invalid, anything else that does not decode as malformed.
pub(crate) fn inbound(
    counters: &Counters,
    s: &urs_bus::zenoh::sample::Sample,
) -> Option<urs_protocol::Inbound> {
    decode(counters, s.key_expr().as_str(), &s.payload().to_bytes())
}

/// [`inbound`] of a key and its payload (a sample's, or a query reply's).
pub(crate) fn decode(
    counters: &Counters,
    key: &str,
    payload: &[u8],
) -> Option<urs_protocol::Inbound> {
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
