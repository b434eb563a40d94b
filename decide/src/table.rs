//! The session table: every rule about which input of a session is accepted, and when a session
//! is complete, stalled or expired. No I/O and no timer: the node feeds it what arrives and calls
//! [`SessionTable::tick`] now and then, and does what the returned [`Action`]s say. Time is read
//! from the injected clock (monotonic), so every timeout is testable in simulated time.
//!
//! Whose answer counts: a view's features (or its rejection) count only once camera-edge has
//! named the answer it took for that view ([`ViewAccepted`]: the worker it sent the frame to, and
//! whether that worker rejected it). Features that come before their view is named wait as
//! candidates (at most [`MAX_CANDIDATES`] workers per view); when it is named, the named worker's
//! are taken and the others dropped ([`counters::NOT_ACCEPTED`]). A worker certificate can
//! therefore not answer for a view it was never sent, nor end a view with a forged rejection.
//!
//! The feature space: a manifest that declares one ([`urs_protocol::FeatureSpace`]) has only
//! features of that space kept; without one, each space collects its own views and the session
//! is decided in the first that covers it, never in the space of the first vector seen.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use sha2::{Digest, Sha256};
use tracing::{info, warn};
use urs_core::{Counters, SharedClock};
use urs_protocol::{
    ErrorCode, Features, Inbound, Message, SessionError, SessionManifest, ViewAccepted, ViewRef,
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
    /// Features of another dimension than the feature space the session was decided in
    /// (counted when it is decided) or its manifest declares, or of a space beyond
    /// [`super::MAX_SPACES`].
    pub const WRONG_DIM: &str = "features_wrong_dim";
    /// Features from another model or recipe than the feature space the session was decided
    /// in (counted when it is decided) or its manifest declares.
    pub const MODEL_MISMATCH: &str = "features_model_mismatch";
    /// Features dropped to keep the features of sessions without a manifest under
    /// [`super::TableConfig::max_orphan_bytes`], or all features under
    /// [`super::TableConfig::max_feature_bytes`].
    pub const SHED: &str = "features_shed";
    /// Sessions without a manifest dropped whole to make room (bytes or session count).
    pub const ORPHANS_SHED: &str = "orphan_sessions_shed";
    /// Sessions with a manifest and no view accepted since, for longer than
    /// [`super::IDLE_MANIFEST_GRACE`], dropped whole to make room for a new manifest.
    pub const IDLE_SHED: &str = "idle_sessions_shed";
    /// Features received twice (a retried frame); the first is kept.
    pub const DUPLICATE: &str = "features_duplicate";
    /// Features from a worker other than the one camera-edge took the view's answer from
    /// ([`urs_protocol::ViewAccepted`]), or for a view it took a rejection for: not used.
    pub const NOT_ACCEPTED: &str = "features_not_accepted";
    /// Acceptances for a view already named with another worker or outcome (only a camera
    /// certificate can publish them): the first stands.
    pub const CONFLICTING_ACCEPTANCE: &str = "acceptances_conflicting";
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
    /// Errors published for a decided session, kept to be served with it (the node shell's).
    pub const ERRORS_SERVED: &str = "session_errors_served";
}

/// Decided or failed sessions remembered, to drop their late messages.
pub const FINISHED_MEMORY: usize = 4096;

/// How long a session with a manifest and no view accepted yet is safe from being shed for a
/// new manifest when the table is full: a real session's first acceptance comes well within it
/// (camera-edge's word on a worker's first answer), a forged manifest (a stolen camera
/// certificate's flood) never gets one (a worker certificate's features for it do not count),
/// so a flood of them cannot keep a real session out for long (the oldest idle one makes
/// room), nor push out a real session that has started.
pub const IDLE_MANIFEST_GRACE: Duration = Duration::from_secs(1);
/// Features kept for a session whose manifest has not come yet.
pub const ORPHAN_FEATURES_LIMIT: usize = 4096;
/// Feature spaces (model id, model hash, dimension) one session keeps features of at once:
/// the session is decided in the first that covers every view, never in the one of the first
/// vector seen.
pub const MAX_SPACES: usize = 4;
/// Workers whose features for one view wait for camera-edge to name the one it took: a frame
/// goes to a new worker only when the last did not answer in time (`max_attempts`, 5 by
/// default), so a real view has a few at most; more are dropped ([`counters::SHED`]) and the
/// view's answer comes again with the session's state (camera-edge serves the one it took).
pub const MAX_CANDIDATES: usize = 8;
/// Default of [`TableConfig::max_orphan_bytes`]: 64 MiB.
pub const DEFAULT_MAX_ORPHAN_BYTES: usize = 64 << 20;
/// Default of [`TableConfig::max_feature_bytes`]: 1 GiB.
pub const DEFAULT_MAX_FEATURE_BYTES: usize = 1 << 30;

/// Bytes one feature vector holds in the table, roughly: its values, its strings and the
/// bookkeeping around them.
pub fn feature_bytes(f: &Features) -> usize {
    f.values.len() * std::mem::size_of::<f32>()
        + f.session.len()
        + f.model_id.len()
        + f.model_sha256.len()
        + f.worker.len()
        + std::mem::size_of::<Features>()
        + 64
}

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
    /// Bytes of features held for sessions whose manifest has not come, all of them together
    /// ([`feature_bytes`]); beyond it the oldest such sessions are dropped whole, counted
    /// ([`counters::ORPHANS_SHED`], [`counters::SHED`]) and logged.
    pub max_orphan_bytes: usize,
    /// Bytes of features held for all open sessions together; a vector beyond it is dropped,
    /// counted ([`counters::SHED`]) and logged.
    pub max_feature_bytes: usize,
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

/// The features of one session in one feature space.
#[derive(Debug)]
struct Space {
    model_id: String,
    model_sha256: String,
    dim: usize,
    features: BTreeMap<ViewRef, Features>,
}

impl Space {
    fn holds(&self, f: &Features) -> bool {
        self.dim == f.values.len()
            && self.model_id == f.model_id
            && self.model_sha256 == f.model_sha256
    }
}

#[derive(Debug)]
struct SessionState {
    manifest: Option<SessionManifest>,
    /// The features received, per feature space, in the order the spaces were first seen.
    spaces: Vec<Space>,
    /// Features of views camera-edge has not named the answer of yet, per view (at most
    /// [`MAX_CANDIDATES`] each, one per worker and feature space).
    candidates: BTreeMap<ViewRef, Vec<Features>>,
    /// The answer camera-edge took for each view: the worker, and whether it was a rejection.
    accepted: BTreeMap<ViewRef, (String, bool)>,
    /// [`feature_bytes`] of every vector held (candidates included).
    bytes: usize,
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
            spaces: Vec::new(),
            candidates: BTreeMap::new(),
            accepted: BTreeMap::new(),
            bytes: 0,
            first_seen: now,
            manifest_at: None,
            last_activity: now,
            redecide: None,
        }
    }

    /// Vectors held, all spaces and candidates together.
    fn feature_count(&self) -> usize {
        self.spaces.iter().map(|s| s.features.len()).sum::<usize>()
            + self.candidates.values().map(Vec::len).sum::<usize>()
    }

    /// Whether camera-edge took a rejection as the answer of `view`.
    fn is_rejected(&self, view: &ViewRef) -> bool {
        self.accepted
            .get(view)
            .is_some_and(|(_, rejected)| *rejected)
    }

    /// The views of the manifest neither rejected nor in `space` (all of them for `None`).
    fn missing_in(&self, space: Option<&Space>) -> Vec<ViewRef> {
        let Some(m) = &self.manifest else {
            return Vec::new();
        };
        m.objects
            .iter()
            .flat_map(|o| (0..o.views).map(move |view| ViewRef { object: o.id, view }))
            .filter(|v| !self.is_rejected(v) && !space.is_some_and(|s| s.features.contains_key(v)))
            .collect()
    }

    /// The space with the most views (the first seen of equals): what the session's missing
    /// views are counted against.
    fn best_space(&self) -> Option<&Space> {
        self.spaces.iter().rev().max_by_key(|s| s.features.len())
    }

    fn missing(&self) -> Vec<ViewRef> {
        self.missing_in(self.best_space())
    }

    /// The first space (in the order seen) that covers every view not rejected.
    fn complete_space(&self) -> Option<usize> {
        let frames = self.manifest.as_ref()?.frame_count();
        let rejected = self.accepted.values().filter(|(_, r)| *r).count();
        self.spaces
            .iter()
            .position(|s| {
                s.features.len() + rejected >= frames && self.missing_in(Some(s)).is_empty()
            })
            .or_else(|| self.missing_in(None).is_empty().then_some(0))
    }

    /// Takes the features of space `index` (empty when there is none), counting the vectors of
    /// the other spaces as refused.
    fn take_space(&mut self, index: usize, counters: &Counters) -> BTreeMap<ViewRef, Features> {
        if index >= self.spaces.len() {
            return BTreeMap::new();
        }
        let chosen = self.spaces.swap_remove(index);
        for other in self.spaces.drain(..) {
            let n = other.features.len() as u64;
            if n == 0 {
                continue;
            }
            let counter = if other.dim != chosen.dim {
                counters::WRONG_DIM
            } else {
                counters::MODEL_MISMATCH
            };
            counters.add(counter, n);
            warn!(
                session = chosen
                    .features
                    .values()
                    .next()
                    .map_or("", |f| f.session.as_str()),
                refused = n,
                dim = other.dim,
                model = other.model_id,
                decided_dim = chosen.dim,
                decided_model = chosen.model_id,
                "features of another feature space than the one that covers the session; not used"
            );
        }
        self.bytes = 0;
        self.candidates.clear();
        chosen.features
    }

    /// Camera-edge named the answer it took for a view: the named worker's features waiting for
    /// it are taken (or the view counts as rejected), the other workers' dropped. `room` is how
    /// many bytes the table lets the session add.
    fn note(&mut self, a: &ViewAccepted, room: usize, counters: &Counters) {
        let view = ViewRef {
            object: a.object,
            view: a.view,
        };
        if !lists(self.manifest.as_ref(), &view) {
            counters.incr(counters::UNKNOWN_VIEW);
            warn!(
                session = a.session,
                object = a.object,
                view = a.view,
                "an acceptance for a view the manifest does not list"
            );
            return;
        }
        if let Some(first) = self.accepted.get(&view) {
            if first.0 != a.worker || first.1 != a.rejected {
                counters.incr(counters::CONFLICTING_ACCEPTANCE);
                warn!(
                    session = a.session,
                    object = a.object,
                    view = a.view,
                    first = first.0,
                    worker = a.worker,
                    "a second, different acceptance for a view; the first stands"
                );
            }
            return;
        }
        if self.manifest.is_none() && self.accepted.len() >= ORPHAN_FEATURES_LIMIT {
            counters.incr(counters::UNKNOWN_SESSION);
            return;
        }
        self.accepted.insert(view, (a.worker.clone(), a.rejected));
        let waiting = self.candidates.remove(&view).unwrap_or_default();
        let freed: usize = waiting.iter().map(feature_bytes).sum();
        self.bytes = self.bytes.saturating_sub(freed);
        for f in waiting {
            if !a.rejected && f.worker == a.worker {
                self.accept(f, room.saturating_add(freed), counters);
            } else {
                counters.incr(counters::NOT_ACCEPTED);
            }
        }
    }

    /// Drops every vector held (the session is shed), returning how many.
    fn drop_features(&mut self) -> usize {
        let n = self.feature_count();
        self.spaces.clear();
        self.candidates.clear();
        self.bytes = 0;
        n
    }

    /// Takes a vector unless it breaks a rule; `room` is how many bytes the table lets it add.
    fn accept(&mut self, f: Features, room: usize, counters: &Counters) {
        let view = ViewRef {
            object: f.object,
            view: f.view,
        };
        if self.manifest.is_none() && self.feature_count() >= ORPHAN_FEATURES_LIMIT {
            counters.incr(counters::UNKNOWN_SESSION);
            return;
        }
        if !lists(self.manifest.as_ref(), &view) {
            warn!(
                session = f.session,
                object = f.object,
                view = f.view,
                "features for a view the manifest does not list"
            );
            counters.incr(counters::UNKNOWN_VIEW);
            return;
        }
        if let Some(space) = self
            .manifest
            .as_ref()
            .and_then(|m| m.feature_space.as_ref())
        {
            if !space.holds(&f) {
                let counter = if space.dim.is_some_and(|d| d as usize != f.values.len()) {
                    counters::WRONG_DIM
                } else {
                    counters::MODEL_MISMATCH
                };
                counters.incr(counter);
                warn!(
                    session = f.session,
                    object = f.object,
                    view = f.view,
                    worker = f.worker,
                    model = f.model_id,
                    dim = f.values.len(),
                    declared = %space,
                    "features of another feature space than the manifest declares; not used"
                );
                return;
            }
        }
        let named = match self.accepted.get(&view) {
            Some((worker, false)) if *worker == f.worker => true,
            Some(_) => {
                counters.incr(counters::NOT_ACCEPTED);
                return;
            }
            None => {
                let waiting = self.candidates.get(&view);
                // One per worker and feature space: a worker's vector of another size or model
                // for the view is kept beside it, as the spaces keep them (`complete_space`).
                let same = |x: &Features| {
                    x.worker == f.worker
                        && x.values.len() == f.values.len()
                        && x.model_id == f.model_id
                        && x.model_sha256 == f.model_sha256
                };
                if waiting.is_some_and(|c| c.iter().any(same)) {
                    counters.incr(counters::DUPLICATE);
                    return;
                }
                if waiting.is_some_and(|c| c.len() >= MAX_CANDIDATES) {
                    counters.incr(counters::SHED);
                    warn!(
                        session = f.session,
                        object = f.object,
                        view = f.view,
                        worker = f.worker,
                        "features of more than {MAX_CANDIDATES} workers wait for this view's acceptance; dropped"
                    );
                    return;
                }
                false
            }
        };
        let size = feature_bytes(&f);
        if size > room {
            counters.incr(counters::SHED);
            warn!(
                session = f.session,
                bytes = size,
                "features over the table's byte bound; dropped"
            );
            return;
        }
        if !named {
            // Not named yet: it waits for camera-edge's acceptance of the view.
            self.candidates.entry(view).or_default().push(f);
            self.bytes += size;
            return;
        }
        // The feature space is never fixed by the first vector seen: each space a vector
        // names collects its own views, and the session is decided in the first space that
        // covers it (see `complete_space`).
        let index = match self.spaces.iter().position(|s| s.holds(&f)) {
            Some(i) => i,
            None if self.spaces.len() < MAX_SPACES => {
                self.spaces.push(Space {
                    model_id: f.model_id.clone(),
                    model_sha256: f.model_sha256.clone(),
                    dim: f.values.len(),
                    features: BTreeMap::new(),
                });
                self.spaces.len() - 1
            }
            None => {
                warn!(
                    session = f.session,
                    dim = f.values.len(),
                    model = f.model_id,
                    "features of a feature space beyond the {MAX_SPACES} this session holds; dropped"
                );
                counters.incr(counters::WRONG_DIM);
                return;
            }
        };
        let space = &mut self.spaces[index];
        if space.features.contains_key(&view) {
            counters.incr(counters::DUPLICATE);
            return;
        }
        space.features.insert(view, f);
        self.bytes += size;
    }
}

/// Whether `view` is one of `manifest`'s (true while there is no manifest yet).
fn lists(manifest: Option<&SessionManifest>, view: &ViewRef) -> bool {
    manifest.is_none_or(|m| m.object(view.object).is_some_and(|o| view.view < o.views))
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
    let mut bytes = Vec::new();
    match manifest.encode_body(&mut bytes) {
        Ok(()) => hex::encode(Sha256::digest(&bytes)),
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
    /// Sessions asked for by their camera-edge ([`SessionTable::on_asked`]) and when, within
    /// the last [`ASKED_INTERVAL`].
    asked: BTreeMap<String, Duration>,
}

/// A session its camera-edge asks the decision of, unknown here, is asked for (its state
/// queried) at most once per this interval.
pub const ASKED_INTERVAL: Duration = Duration::from_secs(2);

/// Sessions asked for that way at most per [`ASKED_INTERVAL`], all together: a peer that asks
/// for ever new session ids costs at most this many state queries per interval.
pub const ASKED_PER_INTERVAL: usize = 16;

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
            asked: BTreeMap::new(),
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

    /// Someone (camera-edge, waiting for the decision) asked for the decision of `session`: if
    /// this table has neither decided it nor holds its manifest (the manifest was lost, shed
    /// under a flood, or pushed out of a full table), the session's state is asked for
    /// ([`Action::Requery`]), at most once per [`ASKED_INTERVAL`] per session and
    /// [`ASKED_PER_INTERVAL`] sessions in all.
    pub fn on_asked(&mut self, session: &str) -> Option<Action> {
        if self.finished.contains_key(session)
            || self
                .sessions
                .get(session)
                .is_some_and(|s| s.manifest.is_some())
        {
            return None;
        }
        let now = self.clock.monotonic();
        self.asked
            .retain(|_, at| now.saturating_sub(*at) < ASKED_INTERVAL);
        if self.asked.contains_key(session) || self.asked.len() >= ASKED_PER_INTERVAL {
            return None;
        }
        self.asked.insert(session.to_string(), now);
        Some(Action::Requery {
            session: session.to_string(),
        })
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
            Inbound::Accepted(a) => self.on_accepted(a),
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
                ErrorCode::ConflictingManifest,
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
        // The session's own early features are taken again below: they count as room.
        let room = self.feature_room(&id) + self.sessions.get(&id).map_or(0, |s| s.bytes);
        let s = self.session_mut_for_manifest(&id)?;
        // Features that came before the manifest are checked now.
        let early: Vec<Features> = std::mem::take(&mut s.spaces)
            .into_iter()
            .flat_map(|space| space.features.into_values())
            .chain(std::mem::take(&mut s.candidates).into_values().flatten())
            .collect();
        s.bytes = 0;
        s.manifest = Some(m);
        s.manifest_at = Some(now);
        // Acceptances that came before the manifest, for views it does not list, go.
        let before = s.accepted.len();
        s.accepted.retain(|v, _| lists(s.manifest.as_ref(), v));
        counters.add(counters::UNKNOWN_VIEW, (before - s.accepted.len()) as u64);
        for f in early {
            let room = room.saturating_sub(s.bytes);
            s.accept(f, room, &counters);
        }
        info!(session = id, "manifest received");
        self.take_if_complete(&id)
    }

    /// A feature vector (before or after its manifest).
    pub fn on_features(&mut self, f: Features) -> Option<Action> {
        let id = f.session.clone();
        let counters = self.counters.clone();
        let orphan = self.sessions.get(&id).is_none_or(|s| s.manifest.is_none());
        if orphan {
            self.make_orphan_room(&id, feature_bytes(&f));
        }
        let room = self.feature_room(&id);
        let room = if orphan {
            room.min(self.orphan_room())
        } else {
            room
        };
        self.session_mut(&id)?.accept(f, room, &counters);
        self.take_if_complete(&id)
    }

    /// Bytes of features held, all open sessions together.
    pub fn feature_bytes(&self) -> usize {
        self.sessions.values().map(|s| s.bytes).sum()
    }

    /// Bytes of features held for sessions without a manifest.
    pub fn orphan_bytes(&self) -> usize {
        self.sessions
            .values()
            .filter(|s| s.manifest.is_none())
            .map(|s| s.bytes)
            .sum()
    }

    /// Bytes session `id` may still add under [`TableConfig::max_feature_bytes`].
    fn feature_room(&self, id: &str) -> usize {
        let others: usize = self
            .sessions
            .iter()
            .filter(|(k, _)| k.as_str() != id)
            .map(|(_, s)| s.bytes)
            .sum();
        let own = self.sessions.get(id).map_or(0, |s| s.bytes);
        self.config
            .max_feature_bytes
            .saturating_sub(others)
            .saturating_sub(own)
    }

    /// Bytes sessions without a manifest may still add under [`TableConfig::max_orphan_bytes`].
    fn orphan_room(&self) -> usize {
        self.config
            .max_orphan_bytes
            .saturating_sub(self.orphan_bytes())
    }

    /// Drops the oldest sessions without a manifest (other than `id`) until `incoming` more
    /// bytes fit under [`TableConfig::max_orphan_bytes`]: a flood of features for sessions that
    /// never come costs at most the bound, and the newest orphans (a manifest late by a moment)
    /// are kept.
    fn make_orphan_room(&mut self, id: &str, incoming: usize) {
        let max = self.config.max_orphan_bytes;
        while self.orphan_bytes().saturating_add(incoming) > max {
            let oldest = self
                .sessions
                .iter()
                .filter(|(k, s)| s.manifest.is_none() && k.as_str() != id && s.bytes > 0)
                .min_by_key(|(_, s)| s.first_seen)
                .map(|(k, _)| k.clone());
            let Some(old) = oldest else {
                return;
            };
            self.shed_orphan(&old, "orphan features over the byte bound");
        }
    }

    /// Drops a session without a manifest whole (counted and logged).
    fn shed_orphan(&mut self, id: &str, why: &str) {
        if let Some(mut s) = self.sessions.remove(id) {
            let n = s.drop_features();
            self.counters.incr(counters::ORPHANS_SHED);
            self.counters.add(counters::SHED, n as u64);
            warn!(
                session = id,
                features = n,
                "{why}; the session without a manifest was dropped"
            );
        }
    }

    /// [`SessionTable::session_mut`] for a manifest: when the table is full, the oldest
    /// session without a manifest makes room (a flood of orphan sessions cannot keep a real
    /// session out); failing that, the session whose manifest came longest ago, past
    /// [`IDLE_MANIFEST_GRACE`], with no view accepted since (a flood of forged manifests, or
    /// of a worker certificate's features for them, cannot hold the table).
    fn session_mut_for_manifest(&mut self, id: &str) -> Option<&mut SessionState> {
        if !self.sessions.contains_key(id) && self.sessions.len() >= self.config.max_sessions {
            let oldest = self
                .sessions
                .iter()
                .filter(|(_, s)| s.manifest.is_none())
                .min_by_key(|(_, s)| s.first_seen)
                .map(|(k, _)| k.clone());
            if let Some(old) = oldest {
                self.shed_orphan(&old, "too many open sessions for a manifest");
            } else {
                self.shed_idle();
            }
        }
        self.session_mut(id)
    }

    /// Drops the session whose manifest came longest ago, past [`IDLE_MANIFEST_GRACE`], that
    /// had no view accepted since (not one open again to serve a decision).
    fn shed_idle(&mut self) {
        let now = self.clock.monotonic();
        let idle = self
            .sessions
            .iter()
            .filter(|(_, s)| {
                s.redecide.is_none()
                    && s.accepted.is_empty()
                    && s.manifest_at
                        .is_some_and(|t| now.saturating_sub(t) > IDLE_MANIFEST_GRACE)
            })
            .min_by_key(|(_, s)| s.manifest_at)
            .map(|(k, _)| k.clone());
        if let Some(id) = idle {
            self.sessions.remove(&id);
            self.counters.incr(counters::IDLE_SHED);
            warn!(
                session = id,
                "too many open sessions for a manifest; the session with no input since its manifest was dropped"
            );
        }
    }

    /// Camera-edge took this answer for a view: the named worker's features count (or, for a
    /// rejection, the view counts as in without features); every other worker's are dropped.
    pub fn on_accepted(&mut self, a: ViewAccepted) -> Option<Action> {
        let id = a.session.clone();
        let counters = self.counters.clone();
        let room = self.feature_room(&id);
        self.session_mut(&id)?.note(&a, room, &counters);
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
        let index = self
            .sessions
            .get(id)
            .and_then(SessionState::complete_space)?;
        let mut s = self.finish(id, Outcome::Decided)?;
        let features = s.take_space(index, &self.counters);
        let manifest = s.manifest?;
        Some(Action::Decide(Ready { manifest, features }))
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
                    let n = s.feature_count();
                    self.counters.add(counters::UNKNOWN_SESSION, n as u64);
                    warn!(
                        session = id,
                        features = n,
                        "features of a session whose manifest never came; dropped"
                    );
                }
            }
        }
        out
    }
}
