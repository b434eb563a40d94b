//! What camera-edge does with a session's end, shared by a running session
//! ([`crate::session`]) and the recovery of one a dead camera-edge left open
//! ([`crate::recovery`]): its deadlines, the questions it asks the cell (through
//! [`urs_bus::query_remote`]), the messages that move a [`Lifecycle`] on, and the error it
//! publishes when it gives a session up.

use std::time::Duration;

use tokio::sync::mpsc;
use tracing::{error, info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{publish_with_retry, Counters, QueryBounds};
use urs_protocol::keys::select;
use urs_protocol::{decode_keyed, ErrorCode, Inbound, Key, MessageKind, SessionError};

use crate::config::CameraConfig;
use crate::counters;
use crate::inbox::{self, Inbox, Received};
use crate::lifecycle::{Lifecycle, Outcome};
use crate::session::OUTCOME_BOUNDS;
use crate::EdgeError;

/// The stage camera-edge's session errors name.
pub const STAGE: &str = "camera-edge";

/// How often the session loops look at their timeouts.
pub(crate) const TICK: Duration = Duration::from_millis(50);

/// camera-edge's deadlines after the last acknowledgement.
pub(crate) struct Waits {
    pub(crate) decision: Duration,
    pub(crate) execution: Duration,
    pub(crate) query_interval: Duration,
}

impl Waits {
    pub(crate) fn of(config: &CameraConfig) -> Self {
        Waits {
            decision: Duration::from_millis(config.decision_wait_ms),
            execution: Duration::from_millis(config.execution_wait_ms),
            query_interval: Duration::from_millis(config.query_interval_ms.max(1)),
        }
    }
}

/// Replies kept per question at most (a decision, arm statuses), and their bytes.
const ASK_BOUNDS: (usize, usize) = (64, 4 << 20);

/// Asks the cell for what a session's end may have been missed: consensus for its decision,
/// the arm-bridges for its latest status. Answers come back on `rx`, decoded and checked by
/// [`urs_bus::query_remote`], to go through the same rules as live messages.
pub(crate) struct Asker {
    session: Session,
    decision: String,
    arm: String,
    timeout: Duration,
    counters: Counters,
    tx: mpsc::Sender<Inbound>,
    pub(crate) rx: mpsc::Receiver<Inbound>,
}

impl Asker {
    pub(crate) fn new(
        session: &Session,
        cell: &str,
        sid: &str,
        timeout: Duration,
        counters: &Counters,
    ) -> Self {
        let (tx, rx) = mpsc::channel(ASK_BOUNDS.0);
        let [decision, _] = select::session_outcome(cell, sid);
        Asker {
            session: session.clone(),
            decision,
            arm: format!("{}?session={sid}", select::arm_status(cell)),
            timeout,
            counters: counters.clone(),
            tx,
            rx,
        }
    }

    /// Sends the queries (the decision's only when `decision`), off this task.
    pub(crate) fn ask(&self, decision: bool) {
        if decision {
            self.query(self.decision.clone(), MessageKind::Decision);
        }
        self.query(self.arm.clone(), MessageKind::ArmStatus);
    }

    fn query(&self, selector: String, kind: MessageKind) {
        let (session, tx, counters) =
            (self.session.clone(), self.tx.clone(), self.counters.clone());
        let bounds = QueryBounds {
            timeout: self.timeout,
            max_replies: ASK_BOUNDS.0,
            max_bytes: ASK_BOUNDS.1,
            // Not this node's own state queryable.
            remote_only: true,
        };
        tokio::spawn(async move {
            let got = urs_bus::query_remote(&session, &selector, &[kind], bounds, &counters).await;
            for (_, message) in got.replies {
                // Full: the loop is behind; what is dropped is asked again next interval.
                if tx.try_send(message).is_err() {
                    return;
                }
            }
        });
    }
}

/// Applies one decoded message of the session's outcome channels to its lifecycle.
pub(crate) fn on_message(lifecycle: &mut Lifecycle, message: &Inbound) {
    if lifecycle.on_message(message) {
        match lifecycle.end() {
            Some(end) if end.outcome == Outcome::Executed => {
                info!(session = lifecycle.session(), "session executed");
            }
            Some(end) => {
                warn!(
                    session = lifecycle.session(),
                    "session failed: {}", end.reason
                );
            }
            None => {
                info!(session = lifecycle.session(), phase = ?lifecycle.phase(), "session moved on")
            }
        }
    }
}

/// The inboxes of a session's outcome channels: its decision, its errors, and the cell's arm
/// statuses.
pub(crate) struct Outcomes {
    /// The session's decision.
    pub decisions: Inbox<Received<Inbound>>,
    /// The session's errors.
    pub errors: Inbox<Received<Inbound>>,
    /// The arm statuses of the cell.
    pub arm: Inbox<Received<Inbound>>,
}

/// Subscribes to a session's outcome channels, each into an inbox of [`OUTCOME_BOUNDS`] (in
/// this order: decisions, errors, arm statuses). Only what is [`About::Session`] is queued,
/// decoded:
/// a flood of garbage, or of arm statuses of other sessions, on these keys cannot shed the
/// session's own decision from a full inbox (it did, once in a dozen runs of `tests/tests/flood.rs`:
/// the decision came while 256 forged ones were waiting).
pub(crate) async fn subscribe_outcomes(
    session: &Session,
    cell: &str,
    sid: &str,
    counters: &Counters,
) -> Result<Outcomes, EdgeError> {
    let [decision_key, error_key] = select::session_outcome(cell, sid);
    let one = |name: &'static str, key: String| {
        let (sid, bad) = (sid.to_string(), counters.clone());
        async move {
            let decode = move |key: &str, bytes: &[u8]| match about(&sid, key, bytes) {
                About::Session(message) => Some(message),
                About::Other => None,
                About::Malformed => {
                    bad.incr(counters::BAD_OUTCOMES);
                    None
                }
            };
            inbox::subscribe(session, name, &[key], OUTCOME_BOUNDS, counters, decode).await
        }
    };
    Ok(Outcomes {
        decisions: one("decisions", decision_key).await?,
        errors: one("errors", error_key).await?,
        arm: one("arm status", select::arm_status(cell)).await?,
    })
}

/// What a sample on a session's outcome keys is to that session.
#[derive(Debug)]
pub(crate) enum About {
    /// A decision, session error or arm status of the session, decoded.
    Session(Inbound),
    /// A well-formed message that moves no [`Lifecycle`] of the session (another session's
    /// arm status, say).
    Other,
    /// Not a small, well-formed message of its key.
    Malformed,
}

/// Whether `(key, bytes)` is a decision, session error or arm status of session `sid`.
pub(crate) fn about(sid: &str, key: &str, bytes: &[u8]) -> About {
    if bytes.len() > urs_protocol::limits::MAX_SMALL_MESSAGE_BYTES {
        return About::Malformed;
    }
    let Ok((_, message)) = decode_keyed(key, bytes) else {
        return About::Malformed;
    };
    let ours = match &message {
        Inbound::Decision(d) => d.session == sid,
        Inbound::SessionError(e) => e.session == sid,
        Inbound::ArmStatus(s) => s.session == sid,
        _ => false,
    };
    if ours {
        About::Session(message)
    } else {
        About::Other
    }
}

/// Publishes the error that tells every node a session failed at camera-edge.
pub(crate) async fn publish_error(
    session: &Session,
    cell: &str,
    sid: &str,
    code: ErrorCode,
    reason: &str,
    counters: &Counters,
) -> bool {
    let key = Key::SessionError {
        cell: cell.to_string(),
        session: sid.to_string(),
    };
    let error = SessionError {
        session: sid.to_string(),
        cell: cell.to_string(),
        stage: STAGE.into(),
        code,
        reason: urs_protocol::limits::clip_text(reason.to_string()),
        missing: Vec::new(),
    };
    match publish_with_retry(session, &key, &error, counters).await {
        Ok(()) => true,
        Err(e) => {
            error!(
                session = sid,
                "the session's error could not be published: {e}"
            );
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_protocol::{encode, ArmState, ArmStatus};

    fn status(session: &str) -> Vec<u8> {
        encode(&ArmStatus {
            session: session.into(),
            arm: "arm0".into(),
            seq: 1,
            object: 0,
            state: ArmState::Done,
            sim_time_ms: 0,
            detail: String::new(),
            joints: [0.0; 6],
        })
        .unwrap()
    }

    fn error(session: &str) -> Vec<u8> {
        encode(&SessionError {
            session: session.into(),
            cell: "c".into(),
            stage: "consensus".into(),
            code: ErrorCode::Timeout,
            reason: "late".into(),
            missing: vec![],
        })
        .unwrap()
    }

    #[test]
    fn only_well_formed_outcomes_of_the_session_are_queued() {
        let arm = "urs/c/arm/arm0/status";
        let err = "urs/c/session/s1/error";
        let ours = |key, bytes: &[u8]| matches!(about("s1", key, bytes), About::Session(_));
        let malformed = |key, bytes: &[u8]| matches!(about("s1", key, bytes), About::Malformed);
        assert!(matches!(
            about("s1", arm, &status("s1")),
            About::Session(Inbound::ArmStatus(s)) if s.session == "s1"
        ));
        // Another session's arm status is well formed, and not about s1.
        assert!(matches!(about("s1", arm, &status("s2")), About::Other));
        assert!(ours(err, &error("s1")));
        // An error of s2 on s1's key fails the key's identity check.
        assert!(malformed(err, &error("s2")));
        // Garbage, a truncated message, another kind, an oversized payload.
        assert!(malformed(err, &[0xde, 0xad, 0xbe, 0xef, 0, 1]));
        let whole = error("s1");
        assert!(malformed(err, &whole[..whole.len() - 1]));
        assert!(malformed(err, &status("s1")));
        let mut big = whole.clone();
        big.resize(urs_protocol::limits::MAX_SMALL_MESSAGE_BYTES + 1, 0);
        assert!(malformed(err, &big));
    }
}
