//! The status queryable: a session's latest [`ArmStatus`], for whoever waits for the session's end
//! and may have missed the published one (a status put while the router was down is lost).
//!
//! `get urs/<cell>/arm/<arm>/status?session=<id>` is answered from Zenoh's own thread (so it is
//! answered while the arm moves) from a [`StatusBook`] the bridge keeps: the ids of the sessions the
//! journal holds as complete (seeded from it at start), and the latest status published for each
//! recent session.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::{Arc, Mutex};

use tracing::warn;
use urs_protocol::{ArmState, ArmStatus};

/// Latest statuses kept, one per session, the oldest forgotten first.
pub const STATUS_SESSIONS: usize = 1024;
/// Complete session ids kept (as many as the journal keeps by default).
pub const COMPLETE_SESSIONS: usize = 65_536;

/// What the status queryable answers from, shared with its callback.
#[derive(Debug, Clone)]
pub struct StatusBook {
    inner: Arc<Mutex<Inner>>,
}

#[derive(Debug)]
struct Inner {
    /// The arm, and where it was at the last status recorded (for a made-up completion).
    arm: String,
    joints: [f64; 6],
    sim_time_ms: u64,
    latest: BTreeMap<String, ArmStatus>,
    /// Commands rejected per session of `latest`.
    rejected: BTreeMap<String, u32>,
    order: VecDeque<String>,
    complete: BTreeSet<String>,
    complete_order: VecDeque<String>,
    /// Commands rejected per complete session, as the journal says (only those with any).
    complete_rejected: BTreeMap<String, u32>,
    /// Sessions failed before their end, with the detail of their `failed` status.
    failed: BTreeMap<String, String>,
    failed_order: VecDeque<String>,
}

impl StatusBook {
    /// An empty book of arm `arm`.
    pub fn new(arm: &str) -> Self {
        Self {
            inner: Arc::new(Mutex::new(Inner {
                arm: arm.to_string(),
                joints: [0.0; 6],
                sim_time_ms: 0,
                latest: BTreeMap::new(),
                rejected: BTreeMap::new(),
                order: VecDeque::new(),
                complete: BTreeSet::new(),
                complete_order: VecDeque::new(),
                complete_rejected: BTreeMap::new(),
                failed: BTreeMap::new(),
                failed_order: VecDeque::new(),
            })),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A poisoned lock only means a panic elsewhere mid-update; the maps are still usable.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Records a status the bridge published (or would have) about its session.
    pub fn record(&self, status: &ArmStatus) {
        let mut inner = self.lock();
        inner.joints = status.joints;
        inner.sim_time_ms = status.sim_time_ms;
        if status.state == ArmState::SessionComplete {
            inner.mark_complete(&status.session);
        } else if inner.complete.contains(&status.session)
            || inner.failed.contains_key(&status.session)
        {
            // An emergency stop after the end names the session it followed: the end stays.
            return;
        }
        if status.state == ArmState::Rejected {
            *inner.rejected.entry(status.session.clone()).or_default() += 1;
        }
        if inner
            .latest
            .insert(status.session.clone(), status.clone())
            .is_none()
        {
            inner.order.push_back(status.session.clone());
        }
        while inner.order.len() > STATUS_SESSIONS {
            if let Some(old) = inner.order.pop_front() {
                inner.latest.remove(&old);
                inner.rejected.remove(&old);
            }
        }
    }

    /// Records that a session's decision was refused as a whole (before any command), unless a
    /// status of the session is recorded already: `rejected`, seq 0, object 0, detail
    /// `refused: <reason>`.
    pub fn record_refusal(&self, base: &ArmStatus, reason: &str) {
        let mut inner = self.lock();
        if inner.latest.contains_key(&base.session) {
            return;
        }
        let status = ArmStatus {
            seq: 0,
            object: 0,
            state: ArmState::Rejected,
            detail: urs_protocol::limits::clip_text(format!("refused: {reason}")),
            ..base.clone()
        };
        inner.order.push_back(status.session.clone());
        inner.latest.insert(status.session.clone(), status);
        while inner.order.len() > STATUS_SESSIONS {
            if let Some(old) = inner.order.pop_front() {
                inner.latest.remove(&old);
                inner.rejected.remove(&old);
            }
        }
    }

    /// Records a session the journal holds as complete.
    pub fn mark_complete(&self, session: &str) {
        self.lock().mark_complete(session);
    }

    /// Records how many commands of a complete session the journal holds as rejected (named in
    /// the answer made up from the journal).
    pub fn set_rejected(&self, session: &str, rejected: u32) {
        let mut inner = self.lock();
        if rejected > 0 && inner.complete.contains(session) {
            inner
                .complete_rejected
                .insert(session.to_string(), rejected);
        }
    }

    /// Records the `failed` status of a session given up before its end: final, answered from
    /// then on (a later status naming the session changes nothing).
    pub fn record_failed(&self, status: &ArmStatus) {
        let mut inner = self.lock();
        inner.joints = status.joints;
        inner.sim_time_ms = status.sim_time_ms;
        inner.mark_failed(&status.session, &status.detail);
        if inner
            .latest
            .insert(status.session.clone(), status.clone())
            .is_none()
        {
            inner.order.push_back(status.session.clone());
        }
        while inner.order.len() > STATUS_SESSIONS {
            if let Some(old) = inner.order.pop_front() {
                inner.latest.remove(&old);
                inner.rejected.remove(&old);
            }
        }
    }

    /// Records a session the journal holds as failed, with the reason it journalled.
    pub fn mark_failed(&self, session: &str, reason: &str) {
        self.lock().mark_failed(session, reason);
    }

    /// Whether a status is recorded for a session.
    pub fn knows(&self, session: &str) -> bool {
        self.lock().latest.contains_key(session)
    }

    /// The answer for a session: `SessionComplete` once the journal holds it as complete (the
    /// completion status itself when it is still recorded, its detail followed by
    /// `, <k> rejected` when commands of it were rejected and it does not say so already; else
    /// one with seq 0, object 0, the arm's last joints and detail `complete (journal)`, followed
    /// by `, <k> rejected` likewise); `Failed` once the journal holds it as failed (the status
    /// recorded with [`StatusBook::record_failed`], else one with seq 0, object 0 and the
    /// journalled reason as detail, `session failed: ...`); else the latest status recorded,
    /// else nothing.
    pub fn answer(&self, session: &str) -> Option<ArmStatus> {
        let inner = self.lock();
        let latest = inner.latest.get(session);
        if let Some(detail) = inner.failed.get(session) {
            if let Some(s) = latest.filter(|s| s.state == ArmState::Failed && &s.detail == detail) {
                return Some(s.clone());
            }
            return Some(ArmStatus {
                session: session.to_string(),
                arm: inner.arm.clone(),
                seq: 0,
                object: 0,
                state: ArmState::Failed,
                sim_time_ms: inner.sim_time_ms,
                detail: detail.clone(),
                joints: inner.joints,
            });
        }
        if inner.complete.contains(session) {
            if let Some(s) = latest.filter(|s| s.state == ArmState::SessionComplete) {
                let mut s = s.clone();
                if let Some(k) = inner
                    .rejected
                    .get(session)
                    .filter(|_| !s.detail.ends_with(" rejected"))
                {
                    s.detail =
                        urs_protocol::limits::clip_text(format!("{}, {k} rejected", s.detail));
                }
                return Some(s);
            }
            return Some(ArmStatus {
                session: session.to_string(),
                arm: inner.arm.clone(),
                seq: 0,
                object: 0,
                state: ArmState::SessionComplete,
                sim_time_ms: inner.sim_time_ms,
                detail: match inner.complete_rejected.get(session) {
                    Some(k) => format!("complete (journal), {k} rejected"),
                    None => "complete (journal)".into(),
                },
                joints: inner.joints,
            });
        }
        latest.cloned()
    }
}

impl Inner {
    fn mark_complete(&mut self, session: &str) {
        if self.complete.insert(session.to_string()) {
            self.complete_order.push_back(session.to_string());
        }
        while self.complete_order.len() > COMPLETE_SESSIONS {
            if let Some(old) = self.complete_order.pop_front() {
                self.complete.remove(&old);
                self.complete_rejected.remove(&old);
            }
        }
    }

    fn mark_failed(&mut self, session: &str, detail: &str) {
        if self
            .failed
            .insert(session.to_string(), detail.to_string())
            .is_none()
        {
            self.failed_order.push_back(session.to_string());
        }
        while self.failed_order.len() > COMPLETE_SESSIONS {
            if let Some(old) = self.failed_order.pop_front() {
                self.failed.remove(&old);
            }
        }
    }
}

/// Answers one status query: the `session` parameter's latest status, or nothing (no reply at
/// all) for a session unknown here, a missing or invalid `session` parameter.
pub(crate) fn answer(query: &urs_bus::zenoh::query::Query, key: &str, book: &StatusBook) {
    let Some(session) = query.parameters().get("session") else {
        return;
    };
    if urs_protocol::keys::validate_id("session", session).is_err() {
        return;
    }
    let Some(status) = book.answer(session) else {
        return;
    };
    let bytes = match urs_protocol::encode(&status) {
        Ok(b) => b,
        Err(e) => {
            warn!("status reply not encodable: {e}");
            return;
        }
    };
    if let Err(e) = urs_bus::zenoh::Wait::wait(query.reply(key, bytes)) {
        warn!("answering a status query: {e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(session: &str, state: ArmState) -> ArmStatus {
        ArmStatus {
            session: session.into(),
            arm: "arm0".into(),
            seq: 3,
            object: 3,
            state,
            sim_time_ms: 10,
            detail: String::new(),
            joints: [0.0; 6],
        }
    }

    #[test]
    fn complete_wins_then_the_latest_then_nothing() {
        let book = StatusBook::new("arm0");
        assert_eq!(book.answer("s"), None);
        book.record(&status("s", ArmState::Started));
        assert_eq!(book.answer("s").unwrap().state, ArmState::Started);
        book.record(&status("s", ArmState::Failed));
        assert_eq!(book.answer("s").unwrap().state, ArmState::Failed);
        book.record(&status("s", ArmState::Rejected));
        book.record(&status("s", ArmState::SessionComplete));
        // An emergency stop after the end names the session it followed: still complete.
        book.record(&status("s", ArmState::EmergencyStop));
        let a = book.answer("s").unwrap();
        assert_eq!((a.state, a.seq), (ArmState::SessionComplete, 3));
        assert_eq!(a.detail, ", 1 rejected");
        // From the journal only (after a restart).
        book.mark_complete("old");
        let a = book.answer("old").unwrap();
        assert_eq!(
            (a.state, a.session.as_str(), a.seq),
            (ArmState::SessionComplete, "old", 0)
        );
        assert_eq!(a.detail, "complete (journal)");
        // A decision refused as a whole.
        book.record_refusal(&status("r", ArmState::Started), "the arm is stopped");
        let a = book.answer("r").unwrap();
        assert_eq!((a.state, a.seq), (ArmState::Rejected, 0));
        assert_eq!(a.detail, "refused: the arm is stopped");
        // Not over a status already recorded.
        book.record_refusal(&status("s", ArmState::Started), "late");
        assert_eq!(book.answer("s").unwrap().state, ArmState::SessionComplete);
    }

    #[test]
    fn a_failed_session_stays_failed_and_rejections_from_the_journal_are_named() {
        let book = StatusBook::new("arm0");
        book.record(&status("f", ArmState::Done));
        let mut failed = status("f", ArmState::Failed);
        failed.detail = "session failed: consensus (Timeout): late".into();
        book.record_failed(&failed);
        // Statuses naming it later (an emergency stop) do not change its end.
        book.record(&status("f", ArmState::EmergencyStop));
        book.record(&status("f", ArmState::SessionComplete));
        let a = book.answer("f").unwrap();
        assert_eq!(a.state, ArmState::Failed);
        assert_eq!(a.detail, "session failed: consensus (Timeout): late");
        // From the journal only (after a restart).
        book.mark_failed("g", "session failed: camera-edge (Timeout): x");
        let a = book.answer("g").unwrap();
        assert_eq!((a.state, a.seq), (ArmState::Failed, 0));
        assert_eq!(a.detail, "session failed: camera-edge (Timeout): x");
        book.mark_complete("old");
        book.set_rejected("old", 2);
        assert_eq!(
            book.answer("old").unwrap().detail,
            "complete (journal), 2 rejected"
        );
        // A completion that says its rejections already is not told twice.
        book.record(&status("r", ArmState::Rejected));
        let mut done = status("r", ArmState::SessionComplete);
        done.detail = "3 commands, 1 rejected".into();
        book.record(&done);
        assert_eq!(book.answer("r").unwrap().detail, "3 commands, 1 rejected");
    }

    #[test]
    fn the_book_is_bounded() {
        let book = StatusBook::new("arm0");
        for i in 0..STATUS_SESSIONS + 5 {
            book.record(&status(&format!("s{i}"), ArmState::Started));
        }
        assert!(!book.knows("s0") && book.knows("s5"));
    }
}
