//! A session's lifecycle, as camera-edge follows it: announced (manifest published) -> featured
//! (every frame acknowledged) -> decided (consensus's decision seen) -> executed | failed, with a
//! reason.
//!
//! Only a decoded, validated message of the session moves it on ([`Lifecycle::on_message`] takes
//! what [`urs_protocol::decode_keyed`] returned); a sample that does not decode changes nothing.
//! Pure: no bus, no clock; the shell says when a deadline passed ([`Lifecycle::time_out`]).
//!
//! What ends a session, with the arm-bridge's statuses read as it documents them:
//! - `session_complete`: every command is finished. Executed when every object was placed;
//!   failed ([`Failure::ArmRejected`], "k of n objects not placed: ...") when `k` commands were
//!   rejected (an object out of reach), counted from the live `rejected` statuses and from the
//!   completion's detail (`", <k> rejected"`), whichever says more.
//! - `rejected` with a detail starting `refused:`: the decision was refused as a whole.
//! - a [`urs_protocol::SessionError`] of the session, except a reuse refusal of another manifest
//!   ([`urs_protocol::SessionError::fails`]: consensus refused a later manifest under this id;
//!   this session stands), heard before the arm executes the session.
//! - once the arm executes it (a status of one of its commands was seen: the arm-bridge's
//!   journal owns the session from then on), only the arm's word ends it. An error of another
//!   node is *pending*: the arm stops before its next command and says so (`failed`, detail
//!   starting [`urs_protocol::ABANDONED_PREFIX`]): failed, with the error's reason; or, when the
//!   error came during its last command, it completes: executed, every object placed, the error
//!   noted. An error the arm-bridge reports itself (a halt, a failed command) is a note: the arm
//!   resumes the session after a reset or a restart. So camera-edge never reports failed a
//!   session the arm placed whole, nor executed one it gave up.
//! - camera-edge's own deadline ([`Lifecycle::time_out`]): the decision not seen in time, or no
//!   progress from the arm in time ([`Lifecycle::progress`] tells the shell when it moved);
//!   failed as timed out, or with the pending error's reason.
//!
//! A per-command `rejected` is not final (the arm goes on with the next command), nor are
//! `failed` and `emergency_stop` (the arm resumes the session after a reset): they are noted
//! ([`Lifecycle::notes`], and in a timeout's reason) while the end is awaited.

use serde::{Deserialize, Serialize};
use urs_protocol::{ArmState, Inbound};

/// Where a session is.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The manifest is out; frames are being dispatched.
    #[default]
    Announced,
    /// Every frame is acknowledged (features or a rejection).
    Featured,
    /// Consensus's decision was seen.
    Decided,
    /// The arm-bridge placed every object (`session_complete`).
    Executed,
    /// Something gave up; see [`End::reason`].
    Failed,
}

/// How a session ended.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The arm-bridge reported `session_complete` for it.
    Executed,
    /// It failed; [`End::failure`] says what gave up. (A session not known to be executed has
    /// failed: the default.)
    #[default]
    Failed,
}

/// What made a session fail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Failure {
    /// A node published a `SessionError` for it.
    SessionError,
    /// The arm refused the decision as a whole (`rejected`, `refused: ...`), or completed the
    /// session with some of its commands rejected (objects not placed).
    ArmRejected,
    /// The arm failed during a motion of it (`failed`). Not used by [`Lifecycle`] any more (a
    /// failed command is resumed after a reset); kept for records written before.
    ArmFailed,
    /// No decision, or no end of execution, before camera-edge's deadline.
    Timeout,
    /// camera-edge died mid-session and was restarted: the session was failed loudly.
    Restarted,
}

/// The end of a session.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct End {
    /// Executed or failed.
    pub outcome: Outcome,
    /// What gave up (`None` when executed).
    pub failure: Option<Failure>,
    /// Why, in words (empty when executed).
    pub reason: String,
}

impl End {
    /// A failure of `kind`, for `reason`.
    pub fn failed(kind: Failure, reason: impl Into<String>) -> Self {
        End {
            outcome: Outcome::Failed,
            failure: Some(kind),
            reason: reason.into(),
        }
    }

    /// Executed.
    pub fn executed() -> Self {
        End {
            outcome: Outcome::Executed,
            failure: None,
            reason: String::new(),
        }
    }
}

/// One session's lifecycle.
#[derive(Debug, Clone)]
pub struct Lifecycle {
    session: String,
    /// The session's manifest's `created_ns`, when known (tells a reuse refusal of another
    /// manifest from one of this session's).
    created_ns: Option<u64>,
    /// The manifest's object count, when known.
    objects: Option<usize>,
    phase: Phase,
    decided: bool,
    /// Objects whose command the arm rejected (per-command `rejected`).
    rejected: std::collections::BTreeSet<u32>,
    /// The first rejection's words.
    first_rejection: Option<String>,
    /// Non-final events noted while waiting (failed commands, emergency stops).
    notes: Vec<String>,
    /// The arm executes the session (a status of one of its commands was seen).
    executing: bool,
    /// The reason of a session error heard while the arm executed it: its end is the arm's.
    pending: Option<String>,
    /// Statuses of the session's commands seen (the arm's progress).
    progress: u64,
    end: Option<End>,
}

/// Notes kept at most per session.
const MAX_NOTES: usize = 16;

/// The `<k>` of a `session_complete` detail ending with `", <k> rejected"`.
fn rejected_in_detail(detail: &str) -> usize {
    let Some(rest) = detail.strip_suffix(" rejected") else {
        return 0;
    };
    let digits: String = rest
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().unwrap_or(0)
}

/// The `<n>` of a `session_complete` detail starting with `"<n> commands"`.
fn commands_in_detail(detail: &str) -> Option<usize> {
    if !detail.contains(" commands") {
        return None;
    }
    detail.split(' ').next()?.parse().ok()
}

impl Lifecycle {
    /// A session whose manifest was just published.
    pub fn announced(session: &str) -> Self {
        Lifecycle {
            session: session.to_string(),
            created_ns: None,
            objects: None,
            phase: Phase::Announced,
            decided: false,
            rejected: std::collections::BTreeSet::new(),
            first_rejection: None,
            notes: Vec::new(),
            executing: false,
            pending: None,
            progress: 0,
            end: None,
        }
    }

    /// The same, knowing the session's manifest: its `created_ns` (a reuse refusal naming
    /// another one does not fail this session) and its object count (for "k of n objects not
    /// placed").
    pub fn of_manifest(mut self, created_ns: u64, objects: usize) -> Self {
        self.created_ns = Some(created_ns);
        self.objects = Some(objects);
        self
    }

    /// Non-final events noted while waiting for the end (a failed command, an emergency stop).
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    fn note(&mut self, note: String) {
        if self.notes.len() < MAX_NOTES {
            self.notes.push(note);
        }
    }

    /// The session's id.
    pub fn session(&self) -> &str {
        &self.session
    }

    /// Where it is.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Whether its decision was seen (also after it ended).
    pub fn decided(&self) -> bool {
        self.decided
    }

    /// Whether the arm executes it (its end is the arm's word).
    pub fn executing(&self) -> bool {
        self.executing
    }

    /// How many statuses of the session's commands were seen: the shell's execution deadline
    /// counts from the last time this moved.
    pub fn progress(&self) -> u64 {
        self.progress
    }

    /// The reason of a session error heard while the arm executed the session, if any.
    pub fn pending(&self) -> Option<&str> {
        self.pending.as_deref()
    }

    /// Its end, once it has one.
    pub fn end(&self) -> Option<&End> {
        self.end.as_ref()
    }

    /// Whether it ended.
    pub fn is_over(&self) -> bool {
        self.end.is_some()
    }

    /// Every frame was acknowledged.
    pub fn featured(&mut self) {
        if self.phase < Phase::Featured {
            self.phase = Phase::Featured;
        }
    }

    fn finish(&mut self, end: End) {
        if self.end.is_none() {
            self.phase = match end.outcome {
                Outcome::Executed => Phase::Executed,
                Outcome::Failed => Phase::Failed,
            };
            self.end = Some(end);
        }
    }

    /// Ends the session failed, unless it has ended already.
    pub fn fail(&mut self, kind: Failure, reason: impl Into<String>) {
        self.finish(End::failed(kind, reason));
    }

    /// A deadline passed: fails the session as timed out (unless it has ended), saying what it
    /// was waiting for.
    pub fn time_out(&mut self, waited_ms: u64) {
        let what = if self.decided {
            "session_complete from the arm-bridge"
        } else {
            "decision"
        };
        let mut reason = match &self.pending {
            Some(error) => format!(
                "{error} (the arm executed the session; its end not seen within {waited_ms} ms)"
            ),
            None if self.executing => {
                format!("no progress from the arm-bridge within {waited_ms} ms")
            }
            None => format!("no {what} within {waited_ms} ms"),
        };
        if !self.notes.is_empty() {
            reason.push_str(&format!(" (meanwhile: {})", self.notes.join("; ")));
        }
        let kind = if self.pending.is_some() {
            Failure::SessionError
        } else {
            Failure::Timeout
        };
        self.fail(kind, reason);
    }

    /// Applies one decoded, validated message; returns whether it moved the session on.
    /// Messages of other sessions, and those that say nothing of a session's end, are ignored.
    pub fn on_message(&mut self, message: &Inbound) -> bool {
        if self.is_over() {
            return false;
        }
        match message {
            Inbound::Decision(d) if d.session == self.session => {
                if self.decided {
                    return false;
                }
                self.decided = true;
                self.phase = self.phase.max(Phase::Decided);
                true
            }
            Inbound::SessionError(e) if e.session == self.session => {
                if !e.fails(self.created_ns) {
                    // Consensus refused another manifest under this id: this session stands.
                    self.note(format!(
                        "{} refused a later manifest under this id",
                        e.stage
                    ));
                    return false;
                }
                let reason = format!("{} ({:?}): {}", e.stage, e.code, e.reason);
                if self.executing {
                    if e.stage == "arm-bridge" {
                        // A halt or a failed command: the arm resumes after a reset or a restart.
                        self.note(reason);
                    } else if self.pending.is_none() {
                        // The arm stops before its next command, or completes if this was its
                        // last: its word ends the session.
                        self.note(format!("{reason} (while the arm executed the session)"));
                        self.pending = Some(reason);
                    }
                    return false;
                }
                self.fail(Failure::SessionError, reason);
                true
            }
            Inbound::ArmStatus(s) if s.session == self.session => {
                if s.state != ArmState::EmergencyStop && s.state != ArmState::Reset {
                    // The arm only works on (or refuses) decided sessions: decided, even if the
                    // decision was missed or is still queued behind this status.
                    self.decided = true;
                }
                self.on_arm_status(s)
            }
            _ => false,
        }
    }

    fn on_arm_status(&mut self, s: &urs_protocol::ArmStatus) -> bool {
        let refused = s.state == ArmState::Rejected && s.detail.starts_with("refused:");
        if !refused && !matches!(s.state, ArmState::EmergencyStop | ArmState::Reset) {
            self.executing = true;
            self.progress += 1;
        }
        if s.abandoned() {
            let reason = format!("arm {}: {}", s.arm, s.detail);
            self.fail(Failure::SessionError, reason);
            return true;
        }
        match s.state {
            ArmState::SessionComplete => {
                let k = self.rejected.len().max(rejected_in_detail(&s.detail));
                if let Some(error) = self.pending.take() {
                    self.note(format!(
                        "{error}: came during the arm's last command, which it finished"
                    ));
                }
                if k == 0 {
                    self.finish(End::executed());
                } else {
                    let n = self
                        .objects
                        .or_else(|| commands_in_detail(&s.detail))
                        .unwrap_or(k)
                        .max(k);
                    let first = self
                        .first_rejection
                        .clone()
                        .unwrap_or_else(|| format!("arm {}: {}", s.arm, s.detail));
                    self.fail(
                        Failure::ArmRejected,
                        format!("{k} of {n} objects not placed: {first}"),
                    );
                }
                true
            }
            ArmState::Rejected if s.detail.starts_with("refused:") => {
                self.fail(
                    Failure::ArmRejected,
                    format!("arm {} refused the decision: {}", s.arm, s.detail),
                );
                true
            }
            ArmState::Rejected => {
                // One command refused (e.g. out of reach): the arm goes on with the next one.
                if self.rejected.insert(s.object) && self.first_rejection.is_none() {
                    self.first_rejection = Some(format!(
                        "arm {} rejected command {} (object {}): {}",
                        s.arm, s.seq, s.object, s.detail
                    ));
                }
                let moved = self.phase < Phase::Decided;
                self.phase = self.phase.max(Phase::Decided);
                moved
            }
            ArmState::Failed | ArmState::EmergencyStop => {
                // Not final: the arm resumes the session after a reset.
                self.note(format!(
                    "arm {} {:?} at command {} (object {}): {}",
                    s.arm, s.state, s.seq, s.object, s.detail
                ));
                if s.state == ArmState::Failed {
                    self.phase = self.phase.max(Phase::Decided);
                }
                false
            }
            ArmState::Started | ArmState::Picked | ArmState::Done => {
                let moved = self.phase < Phase::Decided;
                self.phase = self.phase.max(Phase::Decided);
                moved
            }
            ArmState::Reset => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_protocol::{ArmStatus, ErrorCode, SessionError};

    fn status(session: &str, state: ArmState) -> Inbound {
        Inbound::ArmStatus(ArmStatus {
            session: session.into(),
            arm: "arm0".into(),
            seq: 3,
            object: 7,
            state,
            sim_time_ms: 0,
            detail: "out of reach".into(),
            joints: [0.0; 6],
        })
    }

    #[test]
    fn only_session_complete_executes() {
        let mut l = Lifecycle::announced("s1");
        l.featured();
        assert!(!l.on_message(&status("other", ArmState::SessionComplete)));
        assert!(l.on_message(&status("s1", ArmState::Done)));
        assert!(l.decided() && !l.is_over());
        assert!(l.on_message(&status("s1", ArmState::SessionComplete)));
        assert_eq!(l.end(), Some(&End::executed()));
        assert_eq!(l.phase(), Phase::Executed);
        // The end is final.
        assert!(!l.on_message(&status("s1", ArmState::Rejected)));
    }

    #[test]
    fn errors_rejections_and_deadlines_fail_it_with_their_reason() {
        let mut l = Lifecycle::announced("s1");
        l.on_message(&Inbound::SessionError(SessionError {
            session: "s1".into(),
            cell: "c".into(),
            stage: "consensus".into(),
            code: ErrorCode::Timeout,
            reason: "3 views missing".into(),
            missing: vec![],
        }));
        let end = l.end().unwrap();
        assert_eq!(end.failure, Some(Failure::SessionError));
        assert!(end.reason.contains("consensus") && end.reason.contains("3 views missing"));

        // A per-command rejection is not final: the session fails at session_complete.
        let mut l = Lifecycle::announced("s1").of_manifest(5, 3);
        l.on_message(&status("s1", ArmState::Rejected));
        assert!(!l.is_over());
        // The arm refuses only decided sessions' commands, whatever came first.
        assert!(l.decided());
        let mut complete = status("s1", ArmState::SessionComplete);
        if let Inbound::ArmStatus(c) = &mut complete {
            c.detail = "3 commands".into();
        }
        l.on_message(&complete);
        assert_eq!(l.end().unwrap().failure, Some(Failure::ArmRejected));
        assert!(l
            .end()
            .unwrap()
            .reason
            .starts_with("1 of 3 objects not placed: "));
        assert!(l.end().unwrap().reason.contains("out of reach"));

        // Only from the completion's detail (the live rejection missed).
        let mut l = Lifecycle::announced("s1");
        if let Inbound::ArmStatus(c) = &mut complete {
            c.detail = "4 commands, 2 rejected".into();
        }
        l.on_message(&complete);
        assert!(l
            .end()
            .unwrap()
            .reason
            .starts_with("2 of 4 objects not placed"));

        // A decision refused as a whole is final.
        let mut l = Lifecycle::announced("s1");
        let mut refused = status("s1", ArmState::Rejected);
        if let Inbound::ArmStatus(c) = &mut refused {
            c.detail = "refused: the arm is stopped".into();
        }
        l.on_message(&refused);
        assert_eq!(l.end().unwrap().failure, Some(Failure::ArmRejected));

        // Failed and emergency_stop are not final: the arm resumes after a reset.
        let mut l = Lifecycle::announced("s1");
        l.on_message(&status("s1", ArmState::Failed));
        l.on_message(&status("s1", ArmState::EmergencyStop));
        assert!(!l.is_over() && l.notes().len() == 2);
        if let Inbound::ArmStatus(c) = &mut complete {
            c.detail = "3 commands".into();
        }
        l.on_message(&complete);
        assert_eq!(l.end(), Some(&End::executed()));

        // A reuse refusal of another manifest does not fail the session; of its own, it does.
        let reuse = |created: u64| {
            Inbound::SessionError(SessionError {
                session: "s1".into(),
                cell: "c".into(),
                stage: "consensus".into(),
                code: ErrorCode::InvalidInput,
                reason: format!(
                    "{}{created} (source x): ...",
                    urs_protocol::REUSED_ID_PREFIX
                ),
                missing: vec![],
            })
        };
        let mut l = Lifecycle::announced("s1").of_manifest(5, 3);
        assert!(!l.on_message(&reuse(6)));
        assert!(!l.is_over());
        assert!(l.on_message(&reuse(5)));
        assert_eq!(l.end().unwrap().failure, Some(Failure::SessionError));

        let mut l = Lifecycle::announced("s1");
        l.time_out(500);
        assert_eq!(l.end().unwrap().failure, Some(Failure::Timeout));
        assert_eq!(l.end().unwrap().reason, "no decision within 500 ms");
    }

    fn error(stage: &str, reason: &str) -> Inbound {
        Inbound::SessionError(SessionError {
            session: "s1".into(),
            cell: "c".into(),
            stage: stage.into(),
            code: ErrorCode::Timeout,
            reason: reason.into(),
            missing: vec![],
        })
    }

    fn with_detail(mut m: Inbound, detail: &str) -> Inbound {
        if let Inbound::ArmStatus(s) = &mut m {
            s.detail = detail.into();
        }
        m
    }

    #[test]
    fn once_the_arm_executes_only_its_word_ends_the_session() {
        // An error while the arm executes: the arm stops before its next command and says so.
        let mut l = Lifecycle::announced("s1").of_manifest(5, 3);
        assert!(l.on_message(&status("s1", ArmState::Started)));
        assert!(l.executing() && l.progress() == 1);
        assert!(!l.on_message(&error("camera-edge", "operator gave up")));
        assert!(!l.is_over());
        assert_eq!(l.pending(), Some("camera-edge (Timeout): operator gave up"));
        let abandoned = with_detail(
            status("s1", ArmState::Failed),
            &format!(
                "{}camera-edge (Timeout): operator gave up; stopped before command 2",
                urs_protocol::ABANDONED_PREFIX
            ),
        );
        assert!(l.on_message(&abandoned));
        let end = l.end().unwrap();
        assert_eq!(end.failure, Some(Failure::SessionError));
        assert!(end.reason.contains("operator gave up") && end.reason.contains("stopped before"));

        // The same error during the last command: the arm finishes it, every object placed.
        let mut l = Lifecycle::announced("s1").of_manifest(5, 3);
        l.on_message(&status("s1", ArmState::Done));
        l.on_message(&status("s1", ArmState::Started));
        l.on_message(&error("consensus", "late alarm"));
        assert!(!l.is_over());
        assert!(l.on_message(&with_detail(
            status("s1", ArmState::SessionComplete),
            "3 commands"
        )));
        assert_eq!(l.end(), Some(&End::executed()));
        assert!(l.notes().iter().any(|n| n.contains("late alarm")));

        // The arm-bridge's own error (a halt) is a note: it resumes after a reset.
        let mut l = Lifecycle::announced("s1");
        l.on_message(&status("s1", ArmState::Started));
        l.on_message(&with_detail(
            status("s1", ArmState::Failed),
            "emergency stop: x",
        ));
        assert!(!l.on_message(&error("arm-bridge", "halted; resumes there after a reset")));
        assert!(!l.is_over() && l.pending().is_none());
        l.on_message(&with_detail(
            status("s1", ArmState::SessionComplete),
            "1 commands",
        ));
        assert_eq!(l.end(), Some(&End::executed()));

        // No word from the arm: the pending error is the reason at the deadline.
        let mut l = Lifecycle::announced("s1");
        l.on_message(&status("s1", ArmState::Picked));
        l.on_message(&error("consensus", "forged manifest"));
        l.time_out(900);
        let end = l.end().unwrap();
        assert_eq!(end.failure, Some(Failure::SessionError));
        assert!(end.reason.contains("forged manifest") && end.reason.contains("900 ms"));

        // Executing, silent, no error: the arm made no progress.
        let mut l = Lifecycle::announced("s1");
        l.on_message(&status("s1", ArmState::Done));
        l.time_out(900);
        assert_eq!(l.end().unwrap().failure, Some(Failure::Timeout));
        assert!(l
            .end()
            .unwrap()
            .reason
            .starts_with("no progress from the arm-bridge"));

        // A refusal of the whole decision, and an e-stop status, are not execution.
        let mut l = Lifecycle::announced("s1");
        l.on_message(&status("s1", ArmState::EmergencyStop));
        assert!(!l.executing() && l.progress() == 0);
        l.on_message(&error(
            "arm-bridge",
            "arm is emergency-stopped; decision not executed",
        ));
        assert_eq!(l.end().unwrap().failure, Some(Failure::SessionError));
    }
}
