//! Executing one decision: every command not yet journalled, in order, each planned from where
//! the arm really is; an emergency stop interrupts it at once; an error published for the session
//! meanwhile stops it before its next command (never mid-motion), failed in the journal.

use tracing::{info, warn};
use urs_arm::{plan, ArmError, Step};
use urs_protocol::{
    ArmCommand, ArmState, ArmStatus, Decision, ErrorCode, Key, SessionError, SessionManifest,
};

use crate::drivers::Arm;
use crate::estop::engaged;
use crate::node::{error_reason, fails_execution, Bridge};
use crate::{counters, BridgeError, FAILED_SESSIONS};

/// How one command ended.
enum Outcome {
    Done,
    Rejected(ArmError),
    Halted(String),
    Failed(ArmError),
}

async fn run_step(arm: &mut dyn Arm, step: &Step) -> Result<(), ArmError> {
    match step {
        Step::Move(seg) => arm.move_joints(seg).await,
        Step::Grip { closed, ms } => arm.grip(*closed, *ms).await,
    }
}

impl Bridge {
    /// Reports a session this bridge cannot execute (or finish) on its error key.
    pub(crate) async fn report_error(&self, sid: &str, reason: String) {
        self.report_error_code(sid, ErrorCode::ArmFailed, reason)
            .await;
    }

    /// [`Bridge::report_error`] with another code.
    pub(crate) async fn report_error_code(&self, sid: &str, code: ErrorCode, reason: String) {
        // Refused as a whole (when no command of it has a status): what the status queryable
        // answers for the session.
        self.book.record_refusal(
            &ArmStatus {
                session: sid.to_string(),
                arm: self.config.arm.clone(),
                seq: 0,
                object: 0,
                state: ArmState::Rejected,
                sim_time_ms: self.arm.time_ms(),
                detail: String::new(),
                joints: self.arm.joints(),
            },
            &reason,
        );
        let error = SessionError {
            session: sid.to_string(),
            cell: self.config.cell.clone(),
            stage: "arm-bridge".into(),
            code,
            reason: urs_protocol::limits::clip_text(reason),
            missing: Vec::new(),
        };
        let key = Key::SessionError {
            cell: self.config.cell.clone(),
            session: sid.to_string(),
        };
        self.publish(&key, &error).await;
    }

    /// The status of one command.
    fn status(&self, cmd: &ArmCommand, state: ArmState, detail: String) -> ArmStatus {
        ArmStatus {
            session: cmd.session.clone(),
            arm: self.config.arm.clone(),
            seq: cmd.seq,
            object: cmd.object,
            state,
            sim_time_ms: self.arm.time_ms(),
            detail: urs_protocol::limits::clip_text(detail),
            joints: self.arm.joints(),
        }
    }

    async fn publish_status(&self, cmd: &ArmCommand, state: ArmState, detail: String) {
        let status = self.status(cmd, state, detail);
        self.report_status(&status).await;
    }

    /// Executes one decision: every command not yet journalled, in order; stops at once, without
    /// journalling the interrupted command, when the emergency stop is engaged (journalled and
    /// acknowledged before the command's failure is reported).
    pub(crate) async fn execute(
        &mut self,
        decision: &Decision,
        manifest: &SessionManifest,
    ) -> Result<(), BridgeError> {
        let sid = &decision.session;
        if self.journal.get().is_complete(sid) {
            self.counters.incr(counters::DUPLICATE);
            info!(session = sid, "decision already executed; ignored");
            return Ok(());
        }
        if let Some(reason) = self.journal.get().failed(sid) {
            self.counters.incr(counters::DUPLICATE);
            info!(
                session = sid,
                "decision of a session failed before its end ({reason}); ignored"
            );
            return Ok(());
        }
        if let Some(reason) = self.stop_reason() {
            self.counters.incr(counters::REFUSED_STOPPED);
            let reason = format!(
                "arm {} is emergency-stopped ({reason}); decision not executed, the session failed: reset on {} and run it again under a new id",
                self.config.arm,
                self.estop_key()
            );
            warn!(session = sid, "{reason}");
            self.report_error(sid, reason).await;
            return Ok(());
        }
        // The decision's numbers are checked against its manifest before anything is
        // allocated from them (bins above all).
        let planned = urs_arm::check_fits(decision, manifest)
            .and_then(|()| {
                self.config
                    .bin_poses(decision.bins)
                    .map_err(urs_arm::PlanError::from)
            })
            .and_then(|bins| plan(decision, manifest, &self.config.arm, &bins));
        let commands = match planned {
            Ok(c) => c,
            Err(e) => {
                self.counters.incr(counters::INVALID);
                warn!(session = sid, "decision refused: {e}");
                self.report_error(sid, e.to_string()).await;
                return Ok(());
            }
        };
        // From here on the session is this bridge's to finish, across restarts.
        if !self.journal.get().is_accepted(sid) {
            let (m, d) = (manifest.clone(), decision.clone());
            self.journal
                .write(move |j| j.record_accepted(&m, &d))
                .await?;
        }
        let resumed = self.journal.get().done_count(sid);
        if resumed > 0 {
            info!(
                session = sid,
                done = resumed,
                "resuming a half-done session"
            );
        }
        for cmd in &commands {
            if self.journal.get().is_done(sid, cmd.seq) {
                continue;
            }
            // An error published for the session while the last command moved: stop here, at
            // rest between two commands, before the next pick.
            if let Some(why) = self.failed_meanwhile(sid, manifest.created_ns) {
                self.abandon(sid, &why, Some(cmd), Some(commands.len()))
                    .await?;
                return Ok(());
            }
            // A full bin takes nothing more until the operator empties it: the pick is rejected
            // (final, like an out-of-reach one), the object stays where it is.
            // Events heard meanwhile first, before every pick: a bin emptied during a session
            // counts from 0 from the next pick on, and no pick placed after the emptying is
            // wiped by an event taken in later.
            self.drain_emptied().await?;
            if let Some(why) = self.bin_full(cmd.bin) {
                self.counters.incr(counters::BIN_FULL);
                self.reject_before_motion(cmd, why).await?;
                continue;
            }
            // Where the arm really is (after a restart, a halt or a failure it is not where the
            // last plan ended).
            let current = match self.arm.read_joints().await {
                Ok(q) => q,
                Err(e) => {
                    self.fail(cmd, &e).await;
                    return Ok(());
                }
            };
            let motion = match self.planner.plan(&cmd.pick, &cmd.place, &current) {
                Ok(m) => m,
                Err(e) => {
                    self.reject_before_motion(cmd, e.to_string()).await?;
                    continue;
                }
            };
            let cmd = ArmCommand {
                joints: motion.joint_targets(),
                motion_ms: motion.duration_ms(),
                ..cmd.clone()
            };
            // Only what the planner accepted is sent, and everything sent is published (and recorded).
            self.publish(&self.command_key, &cmd).await;
            self.publish_status(&cmd, ArmState::Started, String::new())
                .await;
            let mut outcome = Outcome::Done;
            for step in &motion.steps {
                let r = tokio::select! {
                    biased;
                    reason = engaged(&mut self.stop) => Err(ArmError::Halted(reason)),
                    r = run_step(self.arm.as_mut(), step) => r,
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
                    self.publish_status(&cmd, ArmState::Picked, String::new())
                        .await;
                }
            }
            match outcome {
                Outcome::Done => {
                    self.record_placed(sid, cmd.seq, cmd.bin).await?;
                    self.counters.incr(counters::EXECUTED);
                    self.publish_status(&cmd, ArmState::Done, format!("bin {}", cmd.bin))
                        .await;
                }
                Outcome::Rejected(e) => {
                    self.counters.incr(counters::REJECTED);
                    self.publish_status(&cmd, ArmState::Rejected, e.to_string())
                        .await;
                    self.record_rejected(sid, cmd.seq, e.to_string()).await?;
                }
                Outcome::Halted(reason) => {
                    if let Err(e) = self.arm.halt().await {
                        warn!(arm = self.config.arm, "halting the arm failed: {e}");
                    }
                    self.counters.incr(counters::HALTED);
                    // Halted, journalled and acknowledged before the command's end is reported.
                    self.on_estop().await?;
                    let detail = format!("emergency stop: {reason}");
                    warn!(session = sid, seq = cmd.seq, "{detail}");
                    self.publish_status(&cmd, ArmState::Failed, detail.clone())
                        .await;
                    // Not journalled: after a reset the session resumes at this command, planned
                    // from where the arm stopped.
                    let reason = format!(
                        "{detail}; halted at command {} (object {}), {} of {} done; resumes there after a reset",
                        cmd.seq,
                        cmd.object,
                        self.journal.get().done_count(sid),
                        commands.len()
                    );
                    self.report_error(sid, reason).await;
                    return Ok(());
                }
                Outcome::Failed(e) => {
                    self.fail(&cmd, &e).await;
                    return Ok(());
                }
            }
        }
        let rejected = self.journal.get().rejected_count(sid);
        self.journal
            .write({
                let sid = sid.clone();
                move |j| j.record_complete(&sid)
            })
            .await?;
        self.counters.incr(counters::SESSIONS);
        let (seq, object) = commands.last().map(|c| (c.seq, c.object)).unwrap_or((0, 0));
        let status = ArmStatus {
            session: sid.clone(),
            arm: self.config.arm.clone(),
            seq,
            object,
            state: ArmState::SessionComplete,
            sim_time_ms: self.arm.time_ms(),
            detail: if rejected == 0 {
                format!("{} commands", commands.len())
            } else {
                format!("{} commands, {rejected} rejected", commands.len())
            },
            joints: self.arm.joints(),
        };
        self.report_status(&status).await;
        info!(
            session = sid,
            commands = commands.len(),
            motion_ms = self.arm.time_ms(),
            "session executed"
        );
        Ok(())
    }

    /// A command the arm failed (not journalled: a restart or a reset resumes at it, planned from
    /// where the arm really is).
    async fn fail(&self, cmd: &ArmCommand, e: &ArmError) {
        self.counters.incr(counters::FAILED);
        let detail = e.to_string();
        warn!(
            session = cmd.session,
            seq = cmd.seq,
            "command failed: {detail}"
        );
        self.publish_status(cmd, ArmState::Failed, detail.clone())
            .await;
        let reason = format!(
            "command {} (object {}) failed: {detail}",
            cmd.seq, cmd.object
        );
        self.report_error(&cmd.session, reason).await;
    }

    /// A command refused before any motion (the planner, a full bin): counted, logged, reported
    /// `rejected` with the reason, and journalled as final (with its reason) so a restart
    /// neither tries it again nor forgets it.
    async fn reject_before_motion(
        &mut self,
        cmd: &ArmCommand,
        why: String,
    ) -> Result<(), BridgeError> {
        self.counters.incr(counters::REJECTED);
        warn!(
            session = cmd.session,
            seq = cmd.seq,
            object = cmd.object,
            "command rejected: {why}"
        );
        self.publish_status(cmd, ArmState::Rejected, why.clone())
            .await;
        self.record_rejected(&cmd.session, cmd.seq, why).await
    }

    /// Journals command `seq` of `sid` done, its object placed in `bin`.
    async fn record_placed(&mut self, sid: &str, seq: u32, bin: u32) -> Result<(), BridgeError> {
        let sid = sid.to_string();
        self.journal
            .write(move |j| j.record_placed(&sid, seq, bin))
            .await
    }

    /// A sample on the bin-emptied keys: a well-formed event of this cell empties its bin (or
    /// every bin) in the journal, once per event id.
    pub(crate) async fn on_emptied_sample(
        &mut self,
        s: &urs_bus::zenoh::sample::Sample,
    ) -> Result<(), BridgeError> {
        // Decoded against its key, which is this cell's (the subscription's): the event's cell.
        let Some(urs_protocol::Inbound::BinsEmptied(e)) = self.inbound(s) else {
            return Ok(());
        };
        if self.journal.get().has_emptied(&e.event) {
            return Ok(()); // heard before: a re-sent put
        }
        let (id, bin) = (e.event.clone(), e.bin);
        let held = bin.map(|b| self.journal.get().fill(b));
        self.journal
            .write(move |j| j.record_emptied(&id, bin).map(|_| ()))
            .await?;
        self.counters.incr(counters::BINS_EMPTIED);
        let id = &e.event;
        match bin {
            Some(b) => info!(
                bin = b,
                event = id,
                operator = e.operator,
                held = held.unwrap_or(0),
                "bin emptied: it takes objects from 0 again"
            ),
            None => info!(
                event = id,
                operator = e.operator,
                "every bin emptied: they take objects from 0 again"
            ),
        }
        Ok(())
    }

    /// Drains the bin-emptied events heard since the loop last read them (so a bin emptied
    /// while a session runs takes objects again before its next pick).
    async fn drain_emptied(&mut self) -> Result<(), BridgeError> {
        while let Ok(Some(s)) = self.emptied.try_recv() {
            self.on_emptied_sample(&s).await?;
        }
        Ok(())
    }

    /// Why a pick into `bin` is refused: the bin holds `--bin-capacity` objects since it was
    /// last emptied, as the journal counts them.
    fn bin_full(&self, bin: u32) -> Option<String> {
        let capacity = self.config.bin_capacity?;
        let held = self.journal.get().fill(bin);
        (held >= capacity).then(|| {
            format!(
                "{}bin {bin} holds {held} objects since it was last emptied (capacity {capacity}): empty it and say so (urs bins empty {bin})",
                urs_protocol::BIN_FULL_PREFIX
            )
        })
    }

    async fn record_rejected(
        &mut self,
        sid: &str,
        seq: u32,
        reason: String,
    ) -> Result<(), BridgeError> {
        let sid = sid.to_string();
        self.journal
            .write(move |j| j.record_rejected(&sid, seq, &reason))
            .await
    }

    /// Drains the session errors heard since the loop last read them (kept in `heard` for it)
    /// and returns the reason of one that stops session `sid` (manifest created at
    /// `created_ns`), if any ([`fails_execution`]).
    pub(crate) fn failed_meanwhile(&mut self, sid: &str, created_ns: u64) -> Option<String> {
        while let Ok(Some(s)) = self.errors.try_recv() {
            if let Some(urs_protocol::Inbound::SessionError(e)) = self.inbound(&s) {
                if self.heard.len() < FAILED_SESSIONS {
                    self.heard.push(e);
                }
            }
        }
        self.heard
            .iter()
            .find(|e| e.session == sid && fails_execution(e, created_ns))
            .map(error_reason)
    }

    /// Gives up a session the journal holds accepted, because an error was published for it:
    /// the arm is halted where it rests (between two commands: `next` is the command not
    /// started, of `total`), the session is journalled failed with the reason (synced, before
    /// anything is reported: a restart does not resume it), then reported `failed` in its status
    /// (published and answered by the status queryable from then on). Commands done stay done.
    pub(crate) async fn abandon(
        &mut self,
        sid: &str,
        why: &str,
        next: Option<&ArmCommand>,
        total: Option<usize>,
    ) -> Result<(), BridgeError> {
        if let Err(e) = self.arm.halt().await {
            warn!(arm = self.config.arm, "halting the arm failed: {e}");
        }
        let j = self.journal.get();
        let (done, rejected) = (j.done_count(sid), j.rejected_count(sid));
        let finished = match total {
            Some(n) => format!("{done} of {n} commands finished ({rejected} rejected)"),
            None => format!("{done} commands finished ({rejected} rejected)"),
        };
        let at = next.map_or(String::new(), |c| {
            format!(" before command {} (object {})", c.seq, c.object)
        });
        let detail = urs_protocol::limits::clip_text(format!(
            "{}{why}; stopped{at}, {finished}, the rest not executed",
            urs_protocol::ABANDONED_PREFIX
        ));
        let d = detail.clone();
        let s = sid.to_string();
        self.journal.write(move |j| j.record_failed(&s, &d)).await?;
        self.counters.incr(counters::ABANDONED);
        warn!(session = sid, "{detail}");
        let status = ArmStatus {
            session: sid.to_string(),
            arm: self.config.arm.clone(),
            seq: next.map_or(0, |c| c.seq),
            object: next.map_or(0, |c| c.object),
            state: ArmState::Failed,
            sim_time_ms: self.arm.time_ms(),
            detail,
            joints: self.arm.joints(),
        };
        self.book.record_failed(&status);
        self.publish(&self.status_key, &status).await;
        Ok(())
    }
}
