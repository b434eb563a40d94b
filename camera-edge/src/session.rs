//! One session on the bus: subscribe to its results, publish the manifest once the required
//! roles are present, hand the frames out as the [`Dispatcher`] says, then follow the session to
//! its end (see [`crate::lifecycle`]): executed when the arm-bridge reports `session_complete`
//! for it, failed on a `SessionError`, an arm `rejected`/`failed` of it, a second, different
//! manifest under its id (code `conflicting_manifest`, published for every node), or
//! camera-edge's own deadlines. Its state is served until that end. While it waits, camera-edge
//! also asks (every `query_interval_ms`) consensus for the decision and the arm-bridge for the
//! session's end, since a message published while the router is down is lost.
//!
//! Everything the session receives goes through bounded inboxes ([`crate::inbox`], bounds
//! below): a result for a view the session lacks is dropped before it is queued, and an answer
//! counts only from a worker its frame was sent to ([`crate::dispatch::Ack`]). The session's
//! store holds the manifest and at most one answer per view.
//!
//! With a state folder ([`CameraConfig::state_dir`]) the session is recorded as open before its
//! manifest goes out and the record removed at its end; a restarted camera-edge settles the
//! sessions a dead one left open ([`crate::recovery`]).

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use tracing::{debug, error, info, warn};
use urs_bus::zenoh::query::Query;
use urs_bus::zenoh::sample::SampleKind;
use urs_bus::zenoh::Session;
use urs_bus::{publish_bytes_with_retry, publish_with_retry, Counters, RetryPolicy};
use urs_core::{SharedClock, SystemClock};
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, encode, limits, ErrorCode, FeatureSpace, Inbound, Key, SessionManifest,
    ViewAccepted, ViewRef,
};

use crate::config::CameraConfig;
use crate::counters;
use crate::dispatch::{Ack, DispatchLimits, Dispatcher};
use crate::inbox::{self, Bounds, Inbox, Msg, Received, TokenBounds, TokenInbox};
use crate::lifecycle::{Failure, Lifecycle, Outcome, Phase};
use crate::outcome::{on_message, publish_error, subscribe_outcomes, Asker, Outcomes, Waits, TICK};
use crate::prepare::PreparedSession;
use crate::record::{OpenSession, StateDir};
use crate::recovery::{close_record, Recovered, SettledRecords};
use crate::state::{answer_query, SessionStore};
use crate::EdgeError;

pub use crate::outcome::STAGE;
pub use crate::recovery::RESTARTED;

/// Features and rejections held at most, waiting for the loop.
pub const RESULT_BOUNDS: Bounds = Bounds {
    items: 1024,
    bytes: 64 << 20,
};
/// Decisions, session errors, arm statuses (each inbox) held at most.
pub const OUTCOME_BOUNDS: Bounds = Bounds {
    items: 256,
    bytes: 16 << 20,
};
/// Manifests under the session's id held at most.
pub const MANIFEST_BOUNDS: Bounds = Bounds {
    items: 16,
    bytes: 16 << 20,
};
/// Worker liveliness token changes waiting at most: per worker id (a few more than a worker may
/// hold, [`crate::dispatch::MAX_TOKENS_PER_WORKER`]), and worker ids.
pub const TOKEN_BOUNDS: TokenBounds = TokenBounds {
    per_worker: 2 * crate::dispatch::MAX_TOKENS_PER_WORKER,
    workers: 2 * crate::dispatch::MAX_WORKERS,
};
/// State queries (a consensus catching up, a worker asking for a frame again) held at most.
pub const QUERY_BOUNDS: Bounds = Bounds {
    items: 64,
    bytes: 1 << 20,
};

/// What a session's dispatch did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct DispatchReport {
    /// Session id.
    pub session: String,
    /// Frames in the session.
    pub frames: usize,
    /// Frames published, re-dispatches included.
    pub frames_sent: u64,
    /// Re-dispatches.
    pub redispatched: u64,
    /// Views a worker rejected.
    pub rejected: Vec<ViewRef>,
    /// Frames processed per worker.
    pub per_worker: BTreeMap<String, u64>,
    /// The feature space of the answers taken: the manifest's, with what it leaves out taken
    /// from the first answer (none when no features were taken).
    pub feature_space: Option<FeatureSpace>,
    /// Workers taken out of the session for answering in another feature space.
    pub wrong_space: Vec<String>,
    /// From the manifest to the last acknowledgement, milliseconds.
    pub elapsed_ms: u64,
    /// Whether the session's decision was seen (or the arm worked on it).
    pub decided: bool,
    /// How the session ended: `executed` only when the arm-bridge reported `session_complete`
    /// for it; otherwise `failed`.
    pub outcome: Outcome,
    /// `outcome == executed`.
    pub executed: bool,
    /// What made it fail (none when executed): `session_error`, `arm_rejected`, `arm_failed`,
    /// `timeout` (camera-edge's own deadline), `restarted`.
    pub failure: Option<Failure>,
    /// Why it failed, in words (empty when executed).
    pub reason: String,
    /// Where the session got to (`executed` or `failed` at the end).
    pub phase: Phase,
    /// Sessions a previous camera-edge left open (it died), settled at start.
    pub recovered: Vec<Recovered>,
    /// Queries for the session's state answered (each one a consensus catching up).
    pub state_queries: u64,
    /// Frames a worker asked for again (it had received them damaged), answered from the
    /// session's buffer.
    pub frames_resent: u64,
    /// The records of the `recovered` sessions, removed only once this report has reached its
    /// reader ([`DispatchReport::close_settled`]): a camera-edge killed before it reports them
    /// leaves them for the next one to settle and report again.
    #[serde(skip)]
    pub settled_records: SettledRecords,
}

impl DispatchReport {
    /// Removes the records of the sessions this report lists as `recovered`; call it once the
    /// report is out (printed, returned to its caller).
    pub fn close_settled(&self) {
        self.settled_records.close_all();
    }

    /// Copies the session's end into the report.
    fn set_end(&mut self, lifecycle: &Lifecycle) {
        self.decided = lifecycle.decided();
        self.phase = lifecycle.phase();
        if let Some(end) = lifecycle.end() {
            self.outcome = end.outcome;
            self.executed = end.outcome == Outcome::Executed;
            self.failure = end.failure;
            self.reason = end.reason.clone();
        }
    }
}

/// The session's subscriptions, declared before the manifest goes out: the decision can come
/// right after the last frame.
struct Subscriptions {
    results: Inbox<Received<Answer>>,
    decisions: Inbox<Received<Inbound>>,
    errors: Inbox<Received<Inbound>>,
    arm: Inbox<Received<Inbound>>,
    manifests: Inbox<Received<SessionManifest>>,
    workers: TokenInbox,
    state: Inbox<Query>,
}

/// A worker's answer for one frame of the session: its features, or its rejection.
#[derive(Debug, Clone)]
struct Answer {
    view: ViewRef,
    worker: String,
    /// The reason, for a rejection.
    rejected: Option<String>,
    /// The feature space of features (every part named); none for a rejection.
    space: Option<FeatureSpace>,
}

/// The answer `(key, bytes)` holds, when it is a small, well-formed features or rejection
/// message of session `sid` about one of its `views`, on a key that names the worker (the body
/// names the same one: [`decode_keyed`]; a router's ACL binds that key segment to the worker's
/// certificate); counted when it is not well formed
/// ([`counters::BAD_OUTCOMES`]) or names another session ([`counters::BAD_ACKS`]).
fn answer(
    sid: &str,
    views: &BTreeSet<ViewRef>,
    counters: &Counters,
    key: &str,
    bytes: &[u8],
) -> Option<Answer> {
    if bytes.len() > limits::MAX_SMALL_MESSAGE_BYTES {
        counters.incr(counters::BAD_OUTCOMES);
        return None;
    }
    let (session, answer) = match decode_keyed(key, bytes) {
        Ok((
            Key::Features {
                worker: Some(_), ..
            },
            Inbound::Features(f),
        )) => {
            let space = Some(FeatureSpace::of(&f));
            (
                f.session,
                Answer {
                    view: ViewRef {
                        object: f.object,
                        view: f.view,
                    },
                    worker: f.worker,
                    rejected: None,
                    space,
                },
            )
        }
        Ok((
            Key::FrameRejected {
                worker: Some(_), ..
            },
            Inbound::Rejected(r),
        )) => (
            r.session,
            Answer {
                view: ViewRef {
                    object: r.object,
                    view: r.view,
                },
                worker: r.worker,
                rejected: Some(r.reason),
                space: None,
            },
        ),
        Ok(_) => return None,
        Err(_) => {
            counters.incr(counters::BAD_OUTCOMES);
            return None;
        }
    };
    if session != sid {
        counters.incr(counters::BAD_ACKS);
        return None;
    }
    views.contains(&answer.view).then_some(answer)
}

async fn subscribe(
    session: &Session,
    cell: &str,
    sid: &str,
    views: BTreeSet<ViewRef>,
    counters: &Counters,
) -> Result<Subscriptions, EdgeError> {
    let [features_key, rejected_key] = select::session_results(cell, sid);
    let manifest_key = Key::Manifest {
        cell: cell.to_string(),
        session: sid.to_string(),
    }
    .to_string();
    // Only a well-formed answer for a view of the session is queued: garbage on these keys
    // cannot shed a real answer from a full inbox.
    let (own, bad) = (sid.to_string(), counters.clone());
    let known = move |key: &str, bytes: &[u8]| answer(&own, &views, &bad, key, bytes);
    let results = inbox::subscribe(
        session,
        "results",
        &[features_key, rejected_key],
        RESULT_BOUNDS,
        counters,
        known,
    )
    .await?;
    let state = inbox::queryable(
        session,
        "state queries",
        &select::session_state(cell, sid),
        QUERY_BOUNDS,
        counters,
    )
    .await?;
    let Outcomes {
        decisions,
        errors,
        arm,
    } = subscribe_outcomes(session, cell, sid, counters).await?;
    Ok(Subscriptions {
        results,
        state,
        decisions,
        errors,
        arm,
        manifests: inbox::subscribe(
            session,
            "manifests",
            &[manifest_key],
            MANIFEST_BOUNDS,
            counters,
            |key, bytes| {
                if bytes.len() > limits::MAX_FRAME_MESSAGE_BYTES {
                    return None;
                }
                match decode_keyed(key, bytes) {
                    Ok((_, Inbound::Manifest(m))) => Some(m),
                    _ => None,
                }
            },
        )
        .await?,
        workers: inbox::subscribe_tokens(
            session,
            "worker tokens",
            &select::workers(cell),
            TOKEN_BOUNDS,
            counters,
        )
        .await?,
    })
}

/// What the session loop heard next.
enum Event {
    Token(Msg),
    Result(Received<Answer>),
    Outcome(Received<Inbound>),
    Asked(Inbound),
    Manifest(Received<SessionManifest>),
    Query(Query),
    Tick,
    Closed,
}

/// The event of an inbox's next item; [`Event::Closed`] once the inbox is gone.
fn closed<T>(item: Option<T>, event: fn(T) -> Event) -> Event {
    item.map(event).unwrap_or(Event::Closed)
}

/// One session being dispatched.
struct Run<'a> {
    session: &'a Session,
    prepared: &'a PreparedSession,
    counters: &'a Counters,
    cell: String,
    sid: String,
    dispatcher: Dispatcher,
    store: SessionStore,
    report: DispatchReport,
    lifecycle: Lifecycle,
    asker: Asker,
    /// The feature space the manifest declares (none: undeclared).
    declared: Option<FeatureSpace>,
}

impl Run<'_> {
    /// Whether an answer in `space` may be taken: the space of the first features taken, every
    /// part named, once there is one; before, the manifest's declaration (anything without one).
    fn in_space(&self, space: &FeatureSpace) -> bool {
        match (&self.report.feature_space, &self.declared) {
            (Some(taken), _) => taken == space,
            (None, Some(declared)) => declared.admits(space),
            (None, None) => true,
        }
    }

    /// Features in another space than the session's from `worker`: not an answer. The worker
    /// is taken out of the session and the view goes to another ([`Dispatcher::wrong_space`]).
    fn on_wrong_space(&mut self, view: ViewRef, worker: &str, space: &FeatureSpace) {
        match self.dispatcher.wrong_space(view, worker) {
            Ack::Accepted => {
                self.counters.incr(counters::ANSWERS_WRONG_SPACE);
                self.counters.incr(counters::WORKERS_EXCLUDED);
                if self.report.wrong_space.len() < crate::dispatch::MAX_WORKERS {
                    self.report.wrong_space.push(worker.to_string());
                }
                let session_space = self
                    .report
                    .feature_space
                    .as_ref()
                    .or(self.declared.as_ref());
                warn!(
                    object = view.object,
                    view = view.view,
                    worker,
                    space = %space,
                    session_space = session_space.map(ToString::to_string).unwrap_or_default(),
                    "an answer in another feature space than the session's: the worker gets no more frames of this session, its frames go to the others"
                );
            }
            Ack::Duplicate => self.counters.incr(counters::ANSWERS_WRONG_SPACE),
            Ack::UnknownView | Ack::NotSent => self.counters.incr(counters::REFUSED_ACKS),
        }
    }

    /// Hands out as much work as the workers have room for. A frame whose publish fails after
    /// the retries stays in flight: its ack timeout sends it again.
    async fn send_assigned(&mut self) -> Result<(), EdgeError> {
        while let Some(next) = self.dispatcher.assign() {
            let a = next.map_err(|source| EdgeError::Dispatch {
                session: self.sid.clone(),
                source,
            })?;
            let Some(frame) = self.prepared.frames.get(&a.view) else {
                continue;
            };
            if a.attempt > 1 {
                self.counters.incr(counters::REDISPATCHED);
                self.report.redispatched += 1;
            }
            let key = Key::Frame {
                cell: self.cell.clone(),
                session: self.sid.clone(),
                worker: a.worker.clone(),
                object: a.view.object,
                view: a.view.view,
            };
            match publish_with_retry(self.session, &key, frame, self.counters).await {
                Ok(()) => {
                    self.counters.incr(counters::FRAMES_SENT);
                    self.report.frames_sent += 1;
                }
                Err(e) => warn!(
                    object = a.view.object,
                    view = a.view.view,
                    worker = a.worker,
                    "frame not sent, left to its ack timeout: {e}"
                ),
            }
        }
        Ok(())
    }

    /// The next thing that happens to the session: one select over every inbox, for both the
    /// dispatch loop and the wait for the session's end.
    async fn next_event(
        &mut self,
        subs: &mut Subscriptions,
        tick: &mut tokio::time::Interval,
    ) -> Event {
        tokio::select! {
            m = subs.workers.recv() => closed(m, Event::Token),
            m = subs.results.recv() => closed(m, Event::Result),
            m = subs.decisions.recv() => closed(m, Event::Outcome),
            m = subs.errors.recv() => closed(m, Event::Outcome),
            m = subs.arm.recv() => closed(m, Event::Outcome),
            m = subs.manifests.recv() => closed(m, Event::Manifest),
            m = self.asker.rx.recv() => m.map(Event::Asked).unwrap_or(Event::Tick),
            q = subs.state.recv() => q.map(Event::Query).unwrap_or(Event::Closed),
            _ = tick.tick() => Event::Tick,
        }
    }

    /// Handles every event but a tick; false when the inboxes closed.
    async fn handle(&mut self, event: Event) -> bool {
        match event {
            Event::Token(m) => self.on_worker_token(&m),
            Event::Result(m) => self.on_result(m).await,
            Event::Outcome(m) => on_message(&mut self.lifecycle, &m.item),
            Event::Asked(message) => on_message(&mut self.lifecycle, &message),
            Event::Manifest(m) => self.on_manifest(m).await,
            Event::Query(q) => {
                answer_query(
                    &q,
                    &self.store,
                    self.prepared,
                    &mut self.dispatcher,
                    self.counters,
                    &mut self.report,
                )
                .await
            }
            Event::Tick => {}
            Event::Closed => return false,
        }
        true
    }

    fn on_worker_token(&mut self, token: &Msg) {
        match Key::parse(&token.key) {
            Ok(Key::Worker {
                worker, capacity, ..
            }) => match token.kind {
                SampleKind::Put => {
                    let new = !self.dispatcher.is_dispatching(&worker);
                    if self.dispatcher.worker_joined(&worker, capacity) {
                        if new {
                            info!(worker, capacity, "worker joined");
                        } else {
                            debug!(worker, capacity, "another token of a worker in dispatch");
                        }
                    } else {
                        self.counters.incr(counters::WORKERS_REFUSED);
                        warn!(
                            worker,
                            "worker token refused (benched, or too many workers)"
                        );
                    }
                }
                SampleKind::Delete => {
                    let was = self.dispatcher.is_dispatching(&worker);
                    let lost = self.dispatcher.worker_left(&worker, capacity);
                    if was && !self.dispatcher.is_dispatching(&worker) {
                        warn!(
                            worker,
                            capacity,
                            lost = lost.len(),
                            "worker left (its last token went); re-dispatching its frames"
                        );
                    } else {
                        debug!(worker, capacity, "a worker token went; the worker stays");
                    }
                }
            },
            _ => debug!("ignoring liveliness token {}", token.key),
        }
    }

    /// A features or rejection sample: the acknowledgement of one frame of this session, if it
    /// is about one of its views and comes from a worker that frame was sent to. The first such
    /// answer of a view is the one taken: consensus is told which ([`ViewAccepted`]) and uses no
    /// other, and the state queryable serves both.
    async fn on_result(&mut self, sample: Received<Answer>) {
        let Answer {
            view,
            worker,
            rejected,
            space,
        } = sample.item;
        if let Some(space) = &space {
            if !self.in_space(space) {
                self.on_wrong_space(view, &worker, space);
                return;
            }
        }
        match self.dispatcher.ack(view, &worker) {
            Ack::Accepted => {}
            Ack::Duplicate => {
                self.counters.incr(counters::DUPLICATE_ACKS);
                return;
            }
            Ack::UnknownView | Ack::NotSent => {
                self.counters.incr(counters::REFUSED_ACKS);
                let n = self.counters.get(counters::REFUSED_ACKS);
                if n == 1 || n.is_multiple_of(1000) {
                    warn!(
                        object = view.object,
                        view = view.view,
                        worker,
                        refused = n,
                        "refused an answer for a view this session lacks or a frame not sent to that worker"
                    );
                }
                return;
            }
        }
        if self.report.feature_space.is_none() {
            if let Some(space) = space {
                info!(space = %space, worker, "the session's feature space (its first answer taken)");
                self.report.feature_space = Some(space);
            }
        }
        self.store.push(sample.key, sample.bytes);
        self.accept(view, &worker, rejected.is_some()).await;
        match rejected {
            None => *self.report.per_worker.entry(worker).or_default() += 1,
            Some(reason) => {
                self.counters.incr(counters::REJECTED);
                warn!(
                    object = view.object,
                    view = view.view,
                    worker,
                    "frame rejected: {reason}"
                );
                self.report.rejected.push(view);
            }
        }
    }

    /// Tells consensus which answer was taken for `view` (and keeps it for the state queryable).
    /// A publish that fails after its retries is logged: consensus then has the view's answer
    /// from the state it asks for when the session's inputs stop.
    async fn accept(&mut self, view: ViewRef, worker: &str, rejected: bool) {
        let key = Key::Accepted {
            cell: self.cell.clone(),
            session: self.sid.clone(),
            object: view.object,
            view: view.view,
        };
        let message = ViewAccepted {
            session: self.sid.clone(),
            object: view.object,
            view: view.view,
            worker: worker.to_string(),
            rejected,
        };
        let bytes = match encode(&message) {
            Ok(bytes) => bytes,
            Err(e) => {
                warn!(
                    object = view.object,
                    view = view.view,
                    "acceptance not encoded: {e}"
                );
                return;
            }
        };
        let key = key.to_string();
        self.store.push(key.clone(), bytes.clone());
        let policy = RetryPolicy::default();
        if let Err(e) =
            publish_bytes_with_retry(self.session, &key, bytes, self.counters, policy).await
        {
            warn!(
                object = view.object,
                view = view.view,
                worker,
                "acceptance not published (consensus will have it from the session's state): {e}"
            );
        }
    }

    /// A manifest on the session's own key: its own is ignored; a different one (forged by
    /// another camera certificate) fails the session loudly, in every node.
    async fn on_manifest(&mut self, sample: Received<SessionManifest>) {
        let theirs = sample.item;
        if theirs == self.prepared.manifest || self.lifecycle.is_over() {
            return;
        }
        self.counters.incr(counters::CONFLICTING_MANIFESTS);
        let reason = format!(
            "a second, different manifest under session {} (source {:?}, created_ns {}, {} objects): the session cannot be trusted",
            self.sid,
            theirs.source,
            theirs.created_ns,
            theirs.objects.len()
        );
        error!(session = %self.sid, "{reason}");
        publish_error(
            self.session,
            &self.cell,
            &self.sid,
            ErrorCode::ConflictingManifest,
            &reason,
            self.counters,
        )
        .await;
        self.lifecycle.fail(Failure::SessionError, reason);
    }

    fn on_tick(&mut self) -> Result<(), EdgeError> {
        let late = self
            .dispatcher
            .tick()
            .map_err(|source| EdgeError::Dispatch {
                session: self.sid.clone(),
                source,
            })?;
        for l in late {
            warn!(
                object = l.view.object,
                view = l.view.view,
                worker = l.worker,
                attempt = l.attempt,
                "no answer in time; re-dispatching"
            );
            if l.benched {
                self.counters.incr(counters::WORKERS_BENCHED);
                warn!(
                    worker = l.worker,
                    "worker taken out of dispatch: its frames time out without an answer"
                );
            }
        }
        Ok(())
    }

    /// Dispatches until every frame is acknowledged (or the session ends before that: a
    /// session error).
    async fn dispatch(&mut self, subs: &mut Subscriptions) -> Result<(), EdgeError> {
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        while !self.dispatcher.is_done() && !self.lifecycle.is_over() {
            self.send_assigned().await?;
            match self.next_event(subs, &mut tick).await {
                Event::Tick => self.on_tick()?,
                event => {
                    if !self.handle(event).await {
                        break;
                    }
                }
            }
        }
        Ok(())
    }

    /// Follows the session to its end, serving its state meanwhile: up to `decision_wait` for
    /// the decision, then up to `execution_wait` (from the decision, and from the arm's last
    /// reported step) for the arm's end, asking
    /// the cell every `query_interval`, on `clock`'s monotonic time.
    async fn await_end(&mut self, subs: &mut Subscriptions, waits: &Waits, clock: &SharedClock) {
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let start = clock.monotonic();
        let decision_deadline = start + waits.decision;
        let mut execution_deadline = None;
        let mut progress = 0;
        let mut next_ask = start + waits.query_interval;
        while !self.lifecycle.is_over() {
            match self.next_event(subs, &mut tick).await {
                Event::Tick => {
                    let now = clock.monotonic();
                    if self.lifecycle.decided() {
                        // From the decision, and again from each step the arm reports: a long
                        // session is waited for as long as the arm moves it on.
                        if self.lifecycle.progress() != progress {
                            progress = self.lifecycle.progress();
                            execution_deadline = Some(now + waits.execution);
                        }
                        let deadline = *execution_deadline.get_or_insert(now + waits.execution);
                        if now >= deadline {
                            self.lifecycle.time_out(waits.execution.as_millis() as u64);
                        }
                    } else if now >= decision_deadline {
                        self.lifecycle.time_out(waits.decision.as_millis() as u64);
                    }
                    if now >= next_ask && !self.lifecycle.is_over() {
                        next_ask = now + waits.query_interval;
                        self.counters.incr(counters::END_QUERIES);
                        self.asker.ask(!self.lifecycle.decided());
                    }
                }
                event => {
                    if !self.handle(event).await {
                        break;
                    }
                }
            }
        }
    }
}

/// Publishes a session and dispatches its frames to the live workers until every frame is
/// acknowledged, then follows it to its end (executed or failed, in the report).
pub async fn run_session(
    session: &Session,
    prepared: &PreparedSession,
    config: &CameraConfig,
    counters: &Counters,
) -> Result<DispatchReport, EdgeError> {
    run_session_with_clock(session, prepared, config, counters, SystemClock::shared()).await
}

/// [`run_session`] with the dispatcher's clock given.
pub async fn run_session_with_clock(
    session: &Session,
    prepared: &PreparedSession,
    config: &CameraConfig,
    counters: &Counters,
    clock: SharedClock,
) -> Result<DispatchReport, EdgeError> {
    let manifest = &prepared.manifest;
    let cell = manifest.cell.clone();
    let sid = manifest.session.clone();
    let views: BTreeSet<ViewRef> = prepared.frames.keys().copied().collect();
    let mut subs = subscribe(session, &cell, &sid, views, counters).await?;
    let manifest_key = Key::Manifest {
        cell: cell.clone(),
        session: sid.clone(),
    };
    let mut store = SessionStore::default();
    store.push(manifest_key.to_string(), urs_protocol::encode(manifest)?);

    // Publishing before consensus and the arm-bridge listen would lose the manifest.
    urs_bus::wait_for_roles(
        session,
        &cell,
        &config.require,
        Duration::from_millis(config.worker_wait_ms),
    )
    .await?;
    // Recorded as open, durably, before anyone hears of it.
    let record = match &config.state_dir {
        Some(dir) => Some(
            StateDir::new(dir)
                .open(OpenSession {
                    cell: cell.clone(),
                    session: sid.clone(),
                    opened_ns: clock.now_ns(),
                    pid: std::process::id(),
                })
                .map_err(EdgeError::State)?,
        ),
        None => None,
    };
    let started = clock.monotonic();
    if let Err(e) = publish_with_retry(session, &manifest_key, manifest, counters).await {
        close_record(record);
        return Err(e.into());
    }
    info!(
        session = %sid,
        objects = manifest.objects.len(),
        frames = prepared.frames.len(),
        bins = manifest.bins,
        "manifest published"
    );
    let limits = DispatchLimits {
        ack_timeout: Duration::from_millis(config.ack_timeout_ms),
        max_attempts: config.max_attempts,
        worker_wait: Duration::from_millis(config.worker_wait_ms),
    };
    let waits = Waits::of(config);
    let mut run = Run {
        session,
        prepared,
        counters,
        cell: cell.clone(),
        sid: sid.clone(),
        dispatcher: Dispatcher::new(prepared.frames.keys().copied(), limits, clock.clone()),
        store,
        report: DispatchReport {
            session: sid.clone(),
            frames: prepared.frames.len(),
            ..DispatchReport::default()
        },
        lifecycle: Lifecycle::announced(&sid)
            .of_manifest(manifest.created_ns, manifest.objects.len()),
        asker: Asker::new(session, &cell, &sid, waits.query_interval, counters),
        declared: manifest.feature_space.clone(),
    };
    if let Err(e) = run.dispatch(&mut subs).await {
        // The session cannot go on: every node hears it failed here.
        let reason = format!("dispatch gave up: {e}");
        publish_error(session, &cell, &sid, ErrorCode::Timeout, &reason, counters).await;
        close_record(record);
        return Err(e);
    }
    run.report.elapsed_ms = clock.monotonic().saturating_sub(started).as_millis() as u64;
    if !run.lifecycle.is_over() {
        run.lifecycle.featured();
        info!(session = %sid, frames = run.report.frames, sent = run.report.frames_sent, "every frame acknowledged");
        if config.decision_wait_ms > 0 {
            run.await_end(&mut subs, &waits, &clock).await;
        } else {
            run.lifecycle.fail(
                Failure::Timeout,
                "its end was not waited for (decision_wait_ms 0)",
            );
        }
    }
    if config.decision_wait_ms > 0
        && run.lifecycle.end().and_then(|e| e.failure) == Some(Failure::Timeout)
    {
        // camera-edge's own deadline: it tells the cell.
        let reason = run
            .lifecycle
            .end()
            .map(|e| e.reason.clone())
            .unwrap_or_default();
        publish_error(session, &cell, &sid, ErrorCode::Timeout, &reason, counters).await;
    }
    run.report.set_end(&run.lifecycle);
    match run.report.outcome {
        Outcome::Executed => info!(session = %sid, "session executed"),
        Outcome::Failed => {
            warn!(session = %sid, failure = ?run.report.failure, "session failed: {}", run.report.reason)
        }
    }
    close_record(record);
    Ok(run.report)
}
