//! The session table: every rule about which input of a session is accepted, and when a session
//! is complete, stalled or expired. No I/O and no timer: the node feeds it what arrives and calls
//! [`SessionTable::tick`] now and then, and does what the returned [`Action`]s say. Time is read
//! from the injected clock (monotonic), so every timeout is testable in simulated time.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::Duration;

use tracing::{info, warn};
use urs_core::{Counters, SharedClock};
use urs_protocol::{
    ErrorCode, Features, FrameRejected, Inbound, SessionError, SessionManifest, ViewRef,
};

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
    /// Publish this session error (the session timed out; its missing views are listed).
    Fail(SessionError),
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

/// The open sessions of one cell and the ids of those already finished.
#[derive(Debug)]
pub struct SessionTable {
    cell: String,
    config: TableConfig,
    clock: SharedClock,
    counters: Counters,
    sessions: BTreeMap<String, SessionState>,
    finished: BTreeSet<String>,
    finished_order: VecDeque<String>,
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
            finished: BTreeSet::new(),
            finished_order: VecDeque::new(),
        }
    }

    /// Sessions open (a manifest or features received, not yet decided or failed).
    pub fn open_sessions(&self) -> usize {
        self.sessions.len()
    }

    /// Whether the session was decided or failed (and is still remembered).
    pub fn is_finished(&self, session: &str) -> bool {
        self.finished.contains(session)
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
        if !self.finished.contains(session) {
            self.sessions.remove(session);
            self.mark_finished(session);
        }
    }

    /// A manifest. A second, different manifest under a known id is refused (the first stays).
    pub fn on_manifest(&mut self, m: SessionManifest) -> Option<Action> {
        if m.cell != self.cell {
            self.counters.incr(counters::MANIFEST_REFUSED);
            return None;
        }
        let id = m.session.clone();
        let now = self.clock.monotonic();
        let counters = self.counters.clone();
        let s = self.session_mut(&id)?;
        match &s.manifest {
            Some(existing) if *existing == m => return None,
            Some(_) => {
                warn!(
                    session = id,
                    "a different manifest for a known session; keeping the first"
                );
                counters.incr(counters::MANIFEST_REFUSED);
                return None;
            }
            None => {}
        }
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

    fn session_mut(&mut self, id: &str) -> Option<&mut SessionState> {
        if self.finished.contains(id) {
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
        let s = self.finish(id)?;
        let manifest = s.manifest?;
        Some(Action::Decide(Ready {
            manifest,
            features: s.features,
        }))
    }

    fn finish(&mut self, id: &str) -> Option<SessionState> {
        let s = self.sessions.remove(id)?;
        self.mark_finished(id);
        Some(s)
    }

    fn mark_finished(&mut self, id: &str) {
        self.finished.insert(id.to_string());
        self.finished_order.push_back(id.to_string());
        while self.finished_order.len() > FINISHED_MEMORY {
            if let Some(old) = self.finished_order.pop_front() {
                self.finished.remove(&old);
            }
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
            let Some(s) = self.finish(&id) else { continue };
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
