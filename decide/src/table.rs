//! The session table: every rule about which input of a session is accepted, and when a session
//! is complete, stalled or expired. No I/O and no timer: the node feeds it what arrives and calls
//! [`SessionTable::tick`] now and then, and does what the returned [`Action`]s say. Time is read
//! from the injected clock (monotonic), so every timeout is testable in simulated time.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::Duration;

use sha2::{Digest, Sha256};
use tracing::{info, warn};
use urs_core::{Counters, SharedClock};
use urs_protocol::{
    ErrorCode, Features, FrameRejected, Inbound, SessionError, SessionManifest, ViewRef,
};

use crate::limits::SessionLimits;

/// Counter names of the session table and of the consensus node around it.
pub mod counters {
    /// Sessions decided.
    pub const DECIDED: &str = "sessions_decided";
    /// Sessions that failed (timeout, bad input).
    pub const FAILED: &str = "sessions_failed";
    /// Messages that could not be decoded.
    pub const MALFORMED: &str = "messages_malformed";
    /// Features whose manifest never arrived.
    pub const UNKNOWN_SESSION: &str = "features_unknown_session";
    /// Features for an object or view the manifest does not list.
    pub const UNKNOWN_VIEW: &str = "features_unknown_view";
    /// Features whose dimension differs from the session's first.
    pub const WRONG_DIM: &str = "features_wrong_dim";
    /// Features from another model than the session's first.
    pub const MODEL_MISMATCH: &str = "features_model_mismatch";
    /// Features received twice (a retried frame); the first is kept.
    pub const DUPLICATE: &str = "features_duplicate";
    /// Messages for a session already decided or failed.
    pub const LATE: &str = "messages_after_decision";
    /// Manifests refused (a different manifest under a known session id, another cell, or too
    /// many sessions).
    pub const MANIFEST_REFUSED: &str = "manifests_refused";
    /// State queries sent to camera-edge (at startup, and for sessions whose inputs stopped).
    pub const STATE_QUERIES: &str = "state_queries";
    /// Messages received in answer to state queries (duplicates of live ones included).
    pub const RECOVERED: &str = "messages_recovered";
    /// Manifests under a session id already used for another manifest (refused, or the open
    /// session failed).
    pub const REUSED_ID: &str = "session_ids_reused";
    /// Manifests over the cell's session limits (refused up front).
    pub const OVER_LIMITS: &str = "sessions_over_limits";
    /// Finished sessions that could not be written to the node's crash-safe record.
    pub const RECORD_FAILURES: &str = "record_write_failures";
}

/// Decided or failed sessions remembered, to drop their late messages.
pub const FINISHED_MEMORY: usize = 4096;
/// Features kept for a session whose manifest has not come yet.
pub const ORPHAN_FEATURES_LIMIT: usize = 4096;

/// The limits and timeouts of a [`SessionTable`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TableConfig {
    /// A session whose views are not all in this long after its manifest fails.
    pub session_timeout: Duration,
    /// Features of a session whose manifest never comes are dropped after this long.
    pub orphan_timeout: Duration,
    /// A session missing views with no input for this long is asked for again; `None`: never.
    pub requery: Option<Duration>,
    /// Sessions tracked at once; input for more is refused (at least 1).
    pub max_sessions: usize,
    /// What one session may ask for; a manifest over them fails at once.
    pub limits: SessionLimits,
}

/// A session whose every view is in (features or a rejection): what the decision needs.
#[derive(Debug, Clone, PartialEq)]
pub struct Ready {
    /// The session's manifest.
    pub manifest: SessionManifest,
    /// The features received, rejected views absent.
    pub features: BTreeMap<ViewRef, Features>,
}

/// What the node must do after an input or a tick.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Decide this session (off the event loop) and publish the decision or the error.
    Decide(Ready),
    /// Publish this session error: the session failed (timed out, its missing views listed; over
    /// the cell's limits; two manifests under its id while open). It is finished: remember it.
    Fail(SessionError),
    /// Publish this session error, which refuses a manifest reusing the id of a finished session
    /// (its reason starts with [`REUSED_ID_PREFIX`]); the finished session is unchanged.
    Refuse(SessionError),
    /// The session's inputs stopped: ask camera-edge for its state again.
    Requery {
        /// The session id.
        session: String,
    },
}

#[derive(Debug)]
struct SessionState {
    manifest: Option<SessionManifest>,
    features: BTreeMap<ViewRef, Features>,
    rejected: BTreeSet<ViewRef>,
    first_seen: Duration,
    manifest_at: Option<Duration>,
    /// Last input of any kind, or last state query: when the session is asked for again.
    last_activity: Duration,
    /// Decided by an earlier run and open again to serve its decision once more: it never fails
    /// (it returns to this record instead), and a different manifest under its id is refused.
    redecide: Option<Finished>,
}

impl SessionState {
    fn new(now: Duration) -> Self {
        Self {
            manifest: None,
            features: BTreeMap::new(),
            rejected: BTreeSet::new(),
            first_seen: now,
            manifest_at: None,
            last_activity: now,
            redecide: None,
        }
    }

    fn missing(&self) -> Vec<ViewRef> {
        let Some(m) = &self.manifest else {
            return Vec::new();
        };
        m.objects
            .iter()
            .flat_map(|o| (0..o.views).map(move |view| ViewRef { object: o.id, view }))
            .filter(|v| !self.features.contains_key(v) && !self.rejected.contains(v))
            .collect()
    }

    fn accept(&mut self, f: Features, counters: &Counters) {
        let view = ViewRef {
            object: f.object,
            view: f.view,
        };
        if self.manifest.is_none() && self.features.len() >= ORPHAN_FEATURES_LIMIT {
            counters.incr(counters::UNKNOWN_SESSION);
            return;
        }
        if let Some(m) = &self.manifest {
            match m.object(f.object) {
                Some(o) if f.view < o.views => {}
                _ => {
                    warn!(
                        session = f.session,
                        object = f.object,
                        view = f.view,
                        "features for a view the manifest does not list"
                    );
                    counters.incr(counters::UNKNOWN_VIEW);
                    return;
                }
            }
        }
        if let Some(first) = self.features.values().next() {
            if first.values.len() != f.values.len() {
                warn!(
                    session = f.session,
                    object = f.object,
                    view = f.view,
                    dim = f.values.len(),
                    expected = first.values.len(),
                    "features of the wrong dimension"
                );
                counters.incr(counters::WRONG_DIM);
                return;
            }
            if first.model_sha256 != f.model_sha256 || first.model_id != f.model_id {
                warn!(
                    session = f.session,
                    "features from another model or recipe ({}, the session's are {})",
                    f.model_id,
                    first.model_id
                );
                counters.incr(counters::MODEL_MISMATCH);
                return;
            }
        }
        if self.features.contains_key(&view) || self.rejected.contains(&view) {
            counters.incr(counters::DUPLICATE);
            return;
        }
        self.features.insert(view, f);
    }
}

pub use urs_protocol::REUSED_ID_PREFIX;

/// The `created_ns` of the manifest a consensus error refuses for reusing a finished session's
/// id, or `None` when the error is not such a refusal (then it fails the session): the rule is
/// [`SessionError::refused_reuse`]'s, shared by every node.
pub fn refused_reuse(error: &SessionError) -> Option<u64> {
    error.refused_reuse()
}

/// How a finished session ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Decided (here, or seen decided on the bus).
    Decided,
    /// Failed (timed out, over the limits, undecidable, its id reused while open).
    Failed,
}

/// A finished session as remembered: enough to tell a re-announcement of its manifest from a
/// different manifest under its id, and to say when it ended. Kept on disk by consensus (one
/// [`Finished::to_line`] per session) so that the memory survives a restart.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Finished {
    /// Session id.
    pub session: String,
    /// How it ended.
    pub outcome: Outcome,
    /// When it ended, wall clock, ns since the epoch.
    pub at_ns: u64,
    /// Its manifest's `created_ns` (0 when the manifest is unknown here).
    pub created_ns: u64,
    /// [`manifest_digest`] of its manifest (empty when unknown here).
    pub digest: String,
    /// Remembered from an earlier run (restored from disk): its decision is no longer served.
    pub restored: bool,
}

impl Finished {
    /// One line of the crash-safe record, newline excluded:
    /// `v1 <decided|failed> <session> <at_ns> <created_ns> <digest|->`.
    pub fn to_line(&self) -> String {
        let outcome = match self.outcome {
            Outcome::Decided => "decided",
            Outcome::Failed => "failed",
        };
        let digest = if self.digest.is_empty() {
            "-"
        } else {
            &self.digest
        };
        format!(
            "v1 {outcome} {} {} {} {digest}",
            self.session, self.at_ns, self.created_ns
        )
    }

    /// A line written by [`Finished::to_line`] (restored: `restored` is set), or `None` for a
    /// line that is not one (a torn last line after a crash).
    pub fn parse_line(line: &str) -> Option<Self> {
        let mut parts = line.split(' ');
        if parts.next()? != "v1" {
            return None;
        }
        let outcome = match parts.next()? {
            "decided" => Outcome::Decided,
            "failed" => Outcome::Failed,
            _ => return None,
        };
        let session = parts.next()?;
        urs_protocol::keys::validate_id("session", session).ok()?;
        let at_ns = parts.next()?.parse().ok()?;
        let created_ns = parts.next()?.parse().ok()?;
        let digest = match parts.next()? {
            "-" => String::new(),
            d if d.len() == 64 && d.bytes().all(|b| b.is_ascii_hexdigit()) => d.to_string(),
            _ => return None,
        };
        if parts.next().is_some() {
            return None;
        }
        Some(Self {
            session: session.to_string(),
            outcome,
            at_ns,
            created_ns,
            digest,
            restored: true,
        })
    }
}

/// The sha256 (hex) of a manifest's wire body (bincode 2, standard): equal for equal manifests,
/// whatever node made it and whichever build reads it (the body is fixed by the format version).
pub fn manifest_digest(manifest: &SessionManifest) -> String {
    match bincode::serde::encode_to_vec(manifest, bincode::config::standard()) {
        Ok(bytes) => hex::encode(Sha256::digest(&bytes)),
        // Plain data always serialises; an empty digest only means "unknown" (never refused).
        Err(_) => String::new(),
    }
}

/// The open sessions of one cell and the ids of those already finished.
#[derive(Debug)]
pub struct SessionTable {
    cell: String,
    config: TableConfig,
    clock: SharedClock,
    counters: Counters,
    sessions: BTreeMap<String, SessionState>,
    finished: BTreeMap<String, Finished>,
    finished_order: VecDeque<String>,
    new_finished: Vec<Finished>,
}

impl SessionTable {
    /// An empty table for `cell`, reading time from `clock` and counting into `counters`.
    pub fn new(
        cell: impl Into<String>,
        config: TableConfig,
        clock: SharedClock,
        counters: Counters,
    ) -> Self {
        Self {
            cell: cell.into(),
            config: TableConfig {
                max_sessions: config.max_sessions.max(1),
                ..config
            },
            clock,
            counters,
            sessions: BTreeMap::new(),
            finished: BTreeMap::new(),
            finished_order: VecDeque::new(),
            new_finished: Vec::new(),
        }
    }

    /// The sessions finished (or changed outcome) since the last call, in order: what the node
    /// appends to its crash-safe record.
    pub fn take_new_finished(&mut self) -> Vec<Finished> {
        std::mem::take(&mut self.new_finished)
    }

    /// Remembers sessions finished by an earlier run (the crash-safe record, oldest first): their
    /// ids stay taken. Open sessions of the same id are closed.
    pub fn restore(&mut self, records: impl IntoIterator<Item = Finished>) {
        for record in records {
            self.sessions.remove(&record.session);
            self.remember(record);
        }
    }

    /// How a finished session ended, while it is remembered.
    pub fn finished(&self, session: &str) -> Option<&Finished> {
        self.finished.get(session)
    }

    /// Every finished session remembered, oldest first (what a compacted record holds).
    pub fn finished_all(&self) -> impl Iterator<Item = &Finished> {
        self.finished_order
            .iter()
            .filter_map(|id| self.finished.get(id))
    }

    /// A session handed out to decide could not be decided: remembered as failed.
    pub fn decision_failed(&mut self, session: &str) {
        if let Some(f) = self.finished.get_mut(session) {
            f.outcome = Outcome::Failed;
            f.at_ns = self.clock.now_ns();
            self.new_finished.push(f.clone());
        }
    }

    /// Sessions open (a manifest or features received, not yet decided or failed).
    pub fn open_sessions(&self) -> usize {
        self.sessions.len()
    }

    /// Whether the session was decided or failed (and is still remembered).
    pub fn is_finished(&self, session: &str) -> bool {
        self.finished.contains_key(session)
    }

    /// Views of an open session still missing (empty before its manifest).
    pub fn missing(&self, session: &str) -> Vec<ViewRef> {
        self.sessions
            .get(session)
            .map(SessionState::missing)
            .unwrap_or_default()
    }

    /// Feeds a decoded message; kinds the table does not track are ignored.
    pub fn on_inbound(&mut self, message: Inbound) -> Option<Action> {
        match message {
            Inbound::Manifest(m) => self.on_manifest(m),
            Inbound::Features(f) => self.on_features(f),
            Inbound::Rejected(r) => self.on_rejected(r),
            Inbound::Decision(d) => {
                self.on_decided(&d.session);
                None
            }
            _ => None,
        }
    }

    /// A decision for the session seen on the bus (another consensus serves it in answer to a
    /// state query): the session is finished here too, and its inputs from now on are late.
    pub fn on_decided(&mut self, session: &str) {
        if !self.finished.contains_key(session) {
            let s = self.sessions.remove(session);
            let manifest = s.as_ref().and_then(|s| s.manifest.as_ref());
            let record = self.record(session, Outcome::Decided, manifest);
            self.remember(record);
        }
    }

    /// A manifest. Session ids are unique per cell:
    /// * the same manifest again (a re-announcement, a state query's answer) changes nothing;
    /// * a different manifest under the id of a finished session is refused
    ///   ([`Action::Refuse`], reason [`REUSED_ID_PREFIX`]...), the finished session unchanged;
    /// * a different manifest under the id of an open session fails that session
    ///   ([`Action::Fail`]): the frames and features of the two cannot be told apart;
    /// * a manifest over the cell's [`SessionLimits`] fails at once, with the numbers.
    ///
    /// A session restored from an earlier run and decided there is decided again when its own
    /// manifest comes back (camera-edge still serves it: it is not executed yet), so that its
    /// decision, the same bit for bit, is served again to an arm-bridge that missed it.
    pub fn on_manifest(&mut self, m: SessionManifest) -> Option<Action> {
        if m.cell != self.cell {
            self.counters.incr(counters::MANIFEST_REFUSED);
            return None;
        }
        let id = m.session.clone();
        if let Some(first) = self.finished.get(&id) {
            let digest = manifest_digest(&m);
            if first.digest.is_empty() || first.digest == digest {
                let again = first.restored
                    && first.outcome == Outcome::Decided
                    && !first.digest.is_empty()
                    && self.config.limits.check(&m).is_ok()
                    && self.sessions.len() < self.config.max_sessions;
                if !again {
                    self.counters.incr(counters::LATE);
                    return None;
                }
                info!(
                    session = id,
                    "a session decided before a restart is still open at camera-edge; deciding it again"
                );
                let record = first.clone();
                self.forget(&id);
                let now = self.clock.monotonic();
                let mut state = SessionState::new(now);
                state.redecide = Some(record);
                self.sessions.insert(id.clone(), state);
            } else {
                return Some(Action::Refuse(self.refusal(&m)));
            }
        }
        if let Some(first) = self.sessions.get(&id).and_then(|s| s.manifest.as_ref()) {
            if *first == m {
                return None;
            }
            if let Some(record) = self.sessions.get(&id).and_then(|s| s.redecide.clone()) {
                // Decided before: the different one is a reuse, refused like any other.
                self.sessions.remove(&id);
                self.remember(record);
                return Some(Action::Refuse(self.refusal(&m)));
            }
            let reason = format!(
                "two different manifests under session id {id} while it was open (created_ns {} and {}): their frames and features cannot be told apart, so the session fails; run each again under a new id",
                first.created_ns, m.created_ns
            );
            let first = first.clone();
            return Some(self.fail_now(
                &first,
                ErrorCode::InvalidInput,
                reason,
                counters::REUSED_ID,
            ));
        }
        if let Err(over) = self.config.limits.check(&m) {
            let reason = format!("session over this cell's limits: {over}");
            return Some(self.fail_now(&m, ErrorCode::InvalidInput, reason, counters::OVER_LIMITS));
        }
        let now = self.clock.monotonic();
        let counters = self.counters.clone();
        let s = self.session_mut(&id)?;
        // Features that came before the manifest are checked now.
        let early = std::mem::take(&mut s.features);
        s.manifest = Some(m);
        s.manifest_at = Some(now);
        for f in early.into_values() {
            s.accept(f, &counters);
        }
        info!(session = id, "manifest received");
        self.take_if_complete(&id)
    }

    /// A feature vector (before or after its manifest).
    pub fn on_features(&mut self, f: Features) -> Option<Action> {
        let id = f.session.clone();
        let counters = self.counters.clone();
        self.session_mut(&id)?.accept(f, &counters);
        self.take_if_complete(&id)
    }

    /// A frame a worker rejected: the view counts as in, without features.
    pub fn on_rejected(&mut self, r: FrameRejected) -> Option<Action> {
        let id = r.session.clone();
        let s = self.session_mut(&id)?;
        let view = ViewRef {
            object: r.object,
            view: r.view,
        };
        if !s.features.contains_key(&view) {
            s.rejected.insert(view);
        }
        self.take_if_complete(&id)
    }

    /// What time asks for: a state query for each stalled session (at most once per requery
    /// interval each), then an error for each session past its timeout (orphans, whose manifest
    /// never came, are dropped without one).
    pub fn tick(&mut self) -> Vec<Action> {
        let mut out = Vec::new();
        if let Some(quiet) = self.config.requery.filter(|q| !q.is_zero()) {
            out.extend(
                self.stalled(quiet)
                    .into_iter()
                    .map(|session| Action::Requery { session }),
            );
        }
        out.extend(self.expired().into_iter().map(Action::Fail));
        out
    }

    /// The error refusing `m`, whose id is that of a finished session.
    fn refusal(&self, m: &SessionManifest) -> SessionError {
        self.counters.incr(counters::MANIFEST_REFUSED);
        self.counters.incr(counters::REUSED_ID);
        let (outcome, at_ns, created_ns) = match self.finished.get(&m.session) {
            Some(f) => (
                match f.outcome {
                    Outcome::Decided => "decided",
                    Outcome::Failed => "failed",
                },
                f.at_ns,
                f.created_ns,
            ),
            None => ("finished", 0, 0),
        };
        let ago = self.clock.now_ns().saturating_sub(at_ns) / 1_000_000_000;
        let reason = format!(
            "{REUSED_ID_PREFIX}{} (source {}): session {} was already {outcome} at {at_ns} ns since the epoch ({ago} s ago), from the manifest created_ns {created_ns}, which stands; session ids are unique per cell, run it again under a new id",
            m.created_ns, m.source, m.session
        );
        warn!(session = m.session, "{reason}");
        SessionError {
            session: m.session.clone(),
            cell: m.cell.clone(),
            stage: "consensus".into(),
            code: ErrorCode::InvalidInput,
            reason: urs_protocol::limits::clip_text(reason),
            missing: Vec::new(),
        }
    }

    /// Fails the session of `m` now (open or not yet seen): remembered as failed, its inputs
    /// from now on late.
    fn fail_now(
        &mut self,
        m: &SessionManifest,
        code: ErrorCode,
        reason: String,
        counter: &'static str,
    ) -> Action {
        self.counters.incr(counters::MANIFEST_REFUSED);
        self.counters.incr(counter);
        self.counters.incr(counters::FAILED);
        warn!(session = m.session, "session failed: {reason}");
        self.sessions.remove(&m.session);
        let record = self.record(&m.session, Outcome::Failed, Some(m));
        self.remember(record);
        Action::Fail(SessionError {
            session: m.session.clone(),
            cell: m.cell.clone(),
            stage: "consensus".into(),
            code,
            reason: urs_protocol::limits::clip_text(reason),
            missing: Vec::new(),
        })
    }

    fn session_mut(&mut self, id: &str) -> Option<&mut SessionState> {
        if self.finished.contains_key(id) {
            self.counters.incr(counters::LATE);
            return None;
        }
        if !self.sessions.contains_key(id) && self.sessions.len() >= self.config.max_sessions {
            warn!(session = id, "too many open sessions; dropping input");
            self.counters.incr(counters::MANIFEST_REFUSED);
            return None;
        }
        let now = self.clock.monotonic();
        let s = self
            .sessions
            .entry(id.to_string())
            .or_insert_with(|| SessionState::new(now));
        s.last_activity = now;
        Some(s)
    }

    fn take_if_complete(&mut self, id: &str) -> Option<Action> {
        let complete = self
            .sessions
            .get(id)
            .is_some_and(|s| s.manifest.is_some() && s.missing().is_empty());
        if !complete {
            return None;
        }
        let s = self.finish(id, Outcome::Decided)?;
        let manifest = s.manifest?;
        Some(Action::Decide(Ready {
            manifest,
            features: s.features,
        }))
    }

    fn finish(&mut self, id: &str, outcome: Outcome) -> Option<SessionState> {
        let s = self.sessions.remove(id)?;
        let record = self.record(id, outcome, s.manifest.as_ref());
        self.remember(record);
        Some(s)
    }

    fn record(&self, id: &str, outcome: Outcome, manifest: Option<&SessionManifest>) -> Finished {
        Finished {
            session: id.to_string(),
            outcome,
            at_ns: self.clock.now_ns(),
            created_ns: manifest.map_or(0, |m| m.created_ns),
            digest: manifest.map(manifest_digest).unwrap_or_default(),
            restored: false,
        }
    }

    fn remember(&mut self, record: Finished) {
        let id = record.session.clone();
        if !record.restored {
            self.new_finished.push(record.clone());
        }
        if self.finished.insert(id.clone(), record).is_some() {
            self.finished_order.retain(|o| *o != id);
        }
        self.finished_order.push_back(id);
        while self.finished_order.len() > FINISHED_MEMORY {
            if let Some(old) = self.finished_order.pop_front() {
                self.finished.remove(&old);
            }
        }
    }

    fn forget(&mut self, id: &str) {
        if self.finished.remove(id).is_some() {
            self.finished_order.retain(|o| o != id);
        }
    }

    /// Sessions with a manifest, missing views, and nothing heard for `quiet` (their clock
    /// restarts, so each is asked at most once per `quiet`).
    fn stalled(&mut self, quiet: Duration) -> Vec<String> {
        let now = self.clock.monotonic();
        let mut out = Vec::new();
        for (id, s) in &mut self.sessions {
            if s.manifest.is_some()
                && now.saturating_sub(s.last_activity) > quiet
                && !s.missing().is_empty()
            {
                s.last_activity = now;
                out.push(id.clone());
            }
        }
        out
    }

    fn expired(&mut self) -> Vec<SessionError> {
        let now = self.clock.monotonic();
        let (session_timeout, orphan_timeout) =
            (self.config.session_timeout, self.config.orphan_timeout);
        let ids: Vec<String> = self
            .sessions
            .iter()
            .filter(|(_, s)| match s.manifest_at {
                Some(t) => now.saturating_sub(t) > session_timeout,
                None => now.saturating_sub(s.first_seen) > orphan_timeout,
            })
            .map(|(id, _)| id.clone())
            .collect();
        let mut out = Vec::new();
        for id in ids {
            if let Some(record) = self.sessions.get(&id).and_then(|s| s.redecide.clone()) {
                // Decided before a restart: it stays decided, whatever came back of it.
                self.sessions.remove(&id);
                self.remember(record);
                continue;
            }
            let Some(s) = self.finish(&id, Outcome::Failed) else {
                continue;
            };
            match &s.manifest {
                Some(m) => {
                    let missing = s.missing();
                    self.counters.incr(counters::FAILED);
                    let error = SessionError {
                        session: id.clone(),
                        cell: m.cell.clone(),
                        stage: "consensus".into(),
                        code: ErrorCode::Timeout,
                        reason: format!(
                            "{} of {} views never arrived within {} ms",
                            missing.len(),
                            m.frame_count(),
                            session_timeout.as_millis()
                        ),
                        missing,
                    };
                    warn!(session = id, "session failed: {}", error.reason);
                    out.push(error);
                }
                None => {
                    self.counters
                        .add(counters::UNKNOWN_SESSION, s.features.len() as u64);
                    warn!(
                        session = id,
                        features = s.features.len(),
                        "features of a session whose manifest never came; dropped"
                    );
                }
            }
        }
        out
    }
}
