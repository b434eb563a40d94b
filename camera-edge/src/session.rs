//! One session on the bus: subscribe to its results, publish the manifest once the required
//! roles are present, hand the frames out as the [`Dispatcher`] says, then follow the session to
//! its end (see [`crate::lifecycle`]): executed when the arm-bridge reports `session_complete`
//! for it, failed on a `SessionError`, an arm `rejected`/`failed` of it, or camera-edge's own
//! deadlines. Its state is served until that end. While it waits, camera-edge also asks (every
//! `query_interval_ms`) consensus for the decision and the arm-bridge for the session's end, since
//! a message published while the router is down is lost.
//!
//! With a state folder ([`CameraConfig::state_dir`]) the session is recorded as open before its
//! manifest goes out and the record removed at its end; a restarted camera-edge settles the
//! sessions a dead one left open ([`recover_open_sessions`]).

use std::collections::BTreeMap;
use std::time::Duration;

use tokio::sync::mpsc;
use tracing::error;

use tracing::{debug, info, warn};
use urs_bus::zenoh::handlers::FifoChannelHandler;
use urs_bus::zenoh::pubsub::Subscriber;
use urs_bus::zenoh::query::{Query, Queryable};
use urs_bus::zenoh::sample::{Sample, SampleKind};
use urs_bus::zenoh::Session;
use urs_bus::{publish_with_retry, BusError, Counters};
use urs_core::{SharedClock, SystemClock};
use urs_protocol::keys::select;
use urs_protocol::{decode_keyed, ErrorCode, Inbound, Key, SessionError, ViewRef};

use crate::config::CameraConfig;
use crate::counters;
use crate::dispatch::{DispatchLimits, Dispatcher};
use crate::lifecycle::{End, Failure, Lifecycle, Outcome, Phase};
use crate::prepare::PreparedSession;
use crate::record::{OpenRecord, OpenSession, StateDir};
use crate::state::{answer_query, SessionStore};
use crate::EdgeError;

/// The stage camera-edge's session errors name.
pub const STAGE: &str = "camera-edge";

/// The reason of the error a restarted camera-edge publishes for a session a dead one left open.
pub const RESTARTED: &str = "camera-edge restarted mid-session; run the batch again";

/// How often the dispatcher looks at its timeouts.
const TICK: Duration = Duration::from_millis(50);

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

/// Open-session records settled at start, waiting to be removed once reported.
#[derive(Debug, Clone, Default)]
pub struct SettledRecords(std::sync::Arc<std::sync::Mutex<Vec<OpenRecord>>>);

impl SettledRecords {
    fn push(&self, record: OpenRecord) {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(record);
    }
}

impl DispatchReport {
    /// Removes the records of the sessions this report lists as `recovered`; call it once the
    /// report is out (printed, returned to its caller).
    pub fn close_settled(&self) {
        let records: Vec<OpenRecord> = std::mem::take(
            &mut *self
                .settled_records
                .0
                .lock()
                .unwrap_or_else(|p| p.into_inner()),
        );
        for r in records {
            close_record(Some(r));
        }
    }
}

/// A session a dead camera-edge left open, and what its restart made of it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Recovered {
    /// Session id.
    pub session: String,
    /// Executed (the cell finished it meanwhile) or failed (failed loudly now).
    pub outcome: Outcome,
    /// What made it fail.
    pub failure: Option<Failure>,
    /// Why, in words.
    pub reason: String,
    /// Whether a `SessionError` was published for it.
    pub error_published: bool,
}

impl DispatchReport {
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

type Sub = Subscriber<FifoChannelHandler<Sample>>;

/// The session's subscriptions, declared before the manifest goes out: the decision can come
/// right after the last frame.
struct Subscriptions {
    features: Sub,
    rejected: Sub,
    decisions: Sub,
    errors: Sub,
    arm: Sub,
    workers: Sub,
    state: Queryable<FifoChannelHandler<Query>>,
}

fn zenoh_error(op: &'static str, key: &str) -> impl FnOnce(urs_bus::zenoh::Error) -> EdgeError {
    let key = key.to_string();
    move |e| {
        EdgeError::Bus(BusError::Zenoh {
            op,
            key,
            reason: e.to_string(),
        })
    }
}

async fn subscriber(session: &Session, key: &str) -> Result<Sub, EdgeError> {
    session
        .declare_subscriber(key)
        .await
        .map_err(zenoh_error("subscribe", key))
}

async fn subscribe(session: &Session, cell: &str, sid: &str) -> Result<Subscriptions, EdgeError> {
    let [features_key, rejected_key] = select::session_results(cell, sid);
    let [decision_key, error_key] = select::session_outcome(cell, sid);
    let state_key = select::session_state(cell, sid);
    let workers_key = select::workers(cell);
    Ok(Subscriptions {
        features: subscriber(session, &features_key).await?,
        rejected: subscriber(session, &rejected_key).await?,
        state: session
            .declare_queryable(&state_key)
            .await
            .map_err(zenoh_error("queryable", &state_key))?,
        decisions: subscriber(session, &decision_key).await?,
        errors: subscriber(session, &error_key).await?,
        arm: subscriber(session, &select::arm_status(cell)).await?,
        workers: session
            .liveliness()
            .declare_subscriber(&workers_key)
            .history(true)
            .await
            .map_err(zenoh_error("liveliness subscribe", &workers_key))?,
    })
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
}

impl Run<'_> {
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

    fn on_worker_token(&mut self, token: &Sample) {
        match Key::parse(token.key_expr().as_str()) {
            Ok(Key::Worker {
                worker, capacity, ..
            }) => match token.kind() {
                SampleKind::Put => {
                    info!(worker, capacity, "worker joined");
                    self.dispatcher.worker_joined(&worker, capacity);
                }
                SampleKind::Delete => {
                    let lost = self.dispatcher.worker_left(&worker);
                    warn!(
                        worker,
                        lost = lost.len(),
                        "worker left; re-dispatching its frames"
                    );
                }
            },
            _ => debug!("ignoring liveliness token {}", token.key_expr()),
        }
    }

    /// A features or rejection sample: the acknowledgement of one frame of this session.
    fn on_result(&mut self, sample: &Sample) {
        let key = sample.key_expr().as_str();
        let bytes = sample.payload().to_bytes();
        let (view, worker, rejected) = match decode_keyed(key, &bytes) {
            Ok((_, Inbound::Features(f))) if f.session == self.sid => (
                ViewRef {
                    object: f.object,
                    view: f.view,
                },
                f.worker,
                None,
            ),
            Ok((_, Inbound::Rejected(r))) if r.session == self.sid => (
                ViewRef {
                    object: r.object,
                    view: r.view,
                },
                r.worker,
                Some(r.reason),
            ),
            Ok(_) => {
                self.counters.incr(counters::BAD_ACKS);
                return;
            }
            Err(e) => {
                self.counters.incr(counters::BAD_ACKS);
                warn!("undecodable result on {key}: {e}");
                return;
            }
        };
        if !self.dispatcher.ack(view) {
            self.counters.incr(counters::DUPLICATE_ACKS);
            return;
        }
        self.store.push(key.to_string(), bytes.to_vec());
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
        }
        Ok(())
    }

    /// A sample on the session's decision or error key, or an arm's status: it moves the
    /// session on only if it decodes, validates and is about this session.
    fn on_outcome(&mut self, key: &str, bytes: &[u8]) {
        on_outcome(&mut self.lifecycle, self.counters, key, bytes);
    }

    /// Dispatches until every frame is acknowledged (or the session ends before that: a
    /// session error).
    async fn dispatch(&mut self, subs: &Subscriptions) -> Result<(), EdgeError> {
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        while !self.dispatcher.is_done() && !self.lifecycle.is_over() {
            self.send_assigned().await?;
            tokio::select! {
                token = subs.workers.recv_async() => {
                    let Ok(token) = token else { break };
                    self.on_worker_token(&token);
                }
                s = subs.features.recv_async() => {
                    let Ok(s) = s else { break };
                    self.on_result(&s);
                }
                s = subs.rejected.recv_async() => {
                    let Ok(s) = s else { break };
                    self.on_result(&s);
                }
                s = subs.decisions.recv_async() => {
                    let Ok(s) = s else { break };
                    self.on_outcome(s.key_expr().as_str(), &s.payload().to_bytes());
                }
                s = subs.errors.recv_async() => {
                    let Ok(s) = s else { break };
                    self.on_outcome(s.key_expr().as_str(), &s.payload().to_bytes());
                }
                s = subs.arm.recv_async() => {
                    let Ok(s) = s else { break };
                    self.on_outcome(s.key_expr().as_str(), &s.payload().to_bytes());
                }
                q = subs.state.recv_async() => {
                    let Ok(q) = q else { break };
                    answer_query(&q, &self.store, self.prepared, self.counters, &mut self.report).await;
                }
                _ = tick.tick() => self.on_tick()?,
            }
        }
        Ok(())
    }

    /// Follows the session to its end, serving its state meanwhile: up to `decision_wait` for
    /// the decision, then up to `execution_wait` (from the decision) for the arm's end, asking
    /// the cell every `query_interval`, on `clock`'s monotonic time.
    async fn await_end(&mut self, subs: &Subscriptions, waits: &Waits, clock: &SharedClock) {
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let start = clock.monotonic();
        let decision_deadline = start + waits.decision;
        let mut execution_deadline = None;
        let mut next_ask = start + waits.query_interval;
        while !self.lifecycle.is_over() {
            tokio::select! {
                s = subs.decisions.recv_async() => {
                    let Ok(s) = s else { break };
                    self.on_outcome(s.key_expr().as_str(), &s.payload().to_bytes());
                }
                s = subs.errors.recv_async() => {
                    let Ok(s) = s else { break };
                    self.on_outcome(s.key_expr().as_str(), &s.payload().to_bytes());
                }
                s = subs.arm.recv_async() => {
                    let Ok(s) = s else { break };
                    self.on_outcome(s.key_expr().as_str(), &s.payload().to_bytes());
                }
                item = self.asker.rx.recv() => {
                    if let Some((key, bytes)) = item {
                        self.on_outcome(&key, &bytes);
                    }
                }
                q = subs.state.recv_async() => {
                    let Ok(q) = q else { break };
                    answer_query(&q, &self.store, self.prepared, self.counters, &mut self.report).await;
                }
                _ = tick.tick() => {
                    let now = clock.monotonic();
                    if self.lifecycle.decided() {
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
            }
        }
    }
}

/// Applies one (key, payload) of the session's outcome channels to its lifecycle.
fn on_outcome(lifecycle: &mut Lifecycle, counters: &Counters, key: &str, bytes: &[u8]) {
    match decode_keyed(key, bytes) {
        Ok((_, message)) => {
            if lifecycle.on_message(&message) {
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
        Err(e) => {
            counters.incr(counters::BAD_OUTCOMES);
            warn!("undecodable sample on {key}, ignored: {e}");
        }
    }
}

/// camera-edge's deadlines after the last acknowledgement.
struct Waits {
    decision: Duration,
    execution: Duration,
    query_interval: Duration,
}

impl Waits {
    fn of(config: &CameraConfig) -> Self {
        Waits {
            decision: Duration::from_millis(config.decision_wait_ms),
            execution: Duration::from_millis(config.execution_wait_ms),
            query_interval: Duration::from_millis(config.query_interval_ms.max(1)),
        }
    }
}

/// Asks the cell for what a session's end may have been missed: consensus for its decision,
/// the arm-bridges for its latest status. Answers come back on `rx` as (key, bytes), to go
/// through the same checks as live messages.
struct Asker {
    session: Session,
    decision: String,
    arm: String,
    timeout: Duration,
    tx: mpsc::Sender<(String, Vec<u8>)>,
    rx: mpsc::Receiver<(String, Vec<u8>)>,
}

impl Asker {
    fn new(session: &Session, cell: &str, sid: &str, timeout: Duration) -> Self {
        let (tx, rx) = mpsc::channel(64);
        let [decision, _] = select::session_outcome(cell, sid);
        Asker {
            session: session.clone(),
            decision,
            arm: format!("{}?session={sid}", select::arm_status(cell)),
            timeout,
            tx,
            rx,
        }
    }

    /// Sends the queries (the decision's only when `decision`), off this task.
    fn ask(&self, decision: bool) {
        if decision {
            self.query(self.decision.clone());
        }
        self.query(self.arm.clone());
    }

    fn query(&self, selector: String) {
        use urs_bus::zenoh::query::{ConsolidationMode, QueryTarget};
        use urs_bus::zenoh::sample::Locality;
        let (session, timeout, tx) = (self.session.clone(), self.timeout, self.tx.clone());
        tokio::spawn(async move {
            let replies = match session
                .get(&selector)
                .target(QueryTarget::All)
                .consolidation(ConsolidationMode::None)
                // Not this node's own state queryable.
                .allowed_destination(Locality::Remote)
                .timeout(timeout)
                .await
            {
                Ok(r) => r,
                Err(e) => {
                    debug!("query {selector}: {e}");
                    return;
                }
            };
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result() {
                    let item = (
                        sample.key_expr().to_string(),
                        sample.payload().to_bytes().to_vec(),
                    );
                    if tx.send(item).await.is_err() {
                        return;
                    }
                }
            }
        });
    }
}

/// Publishes the error that tells every node a session failed at camera-edge.
async fn publish_error(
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
        reason: reason.to_string(),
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

/// Closes a session's record (if it has one); a failure to is logged (the next start would
/// find the session open and ask the cell for its end again).
fn close_record(record: Option<OpenRecord>) {
    if let Some(r) = record {
        let sid = r.session.session.clone();
        if let Err(e) = r.close() {
            error!(
                session = sid,
                "the session's open record could not be removed: {e}"
            );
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
    let subs = subscribe(session, &cell, &sid).await?;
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
        asker: Asker::new(session, &cell, &sid, waits.query_interval),
    };
    if let Err(e) = run.dispatch(&subs).await {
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
            run.await_end(&subs, &waits, &clock).await;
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

/// Settles the sessions of `config.cell` a dead camera-edge left open in `config.state_dir`
/// (nothing without one): each is asked for its end (consensus's decision, the arm-bridges'
/// latest status), a few times, `query_interval_ms` apart. One the arm-bridge completed is
/// executed (it is not run again); one that is decided and still executing is followed up to
/// `execution_wait_ms`; any other is failed loudly: a `SessionError` (stage `camera-edge`, code
/// `timeout`, reason [`RESTARTED`]) goes out for every node to see, and the log says so.
/// Camera-edge fails rather than resumes them: their frames were only in the dead process's
/// memory (a camera's captures cannot be taken again as they were), and a failed session is
/// simply run again.
pub async fn recover_open_sessions(
    session: &Session,
    config: &CameraConfig,
    counters: &Counters,
    clock: &SharedClock,
) -> Result<(Vec<Recovered>, SettledRecords), EdgeError> {
    let records = SettledRecords::default();
    let Some(dir) = &config.state_dir else {
        return Ok((Vec::new(), records));
    };
    let orphans = StateDir::new(dir)
        .orphans(&config.cell)
        .map_err(EdgeError::State)?;
    let waits = Waits::of(config);
    let mut settled = Vec::new();
    for record in orphans {
        let sid = record.session.session.clone();
        warn!(
            session = sid,
            pid = record.session.pid,
            "a session left open by a camera-edge that died; asking the cell for its end"
        );
        let end = settle(session, &config.cell, &sid, &waits, counters, clock).await?;
        let mut recovered = Recovered {
            session: sid.clone(),
            outcome: end.outcome,
            failure: end.failure,
            reason: end.reason.clone(),
            error_published: false,
        };
        if end.outcome == Outcome::Executed {
            info!(
                session = sid,
                "the session left open was executed meanwhile"
            );
        } else {
            let reason = if end.reason.is_empty() {
                RESTARTED.to_string()
            } else {
                format!("{RESTARTED} ({})", end.reason)
            };
            recovered.error_published = publish_error(
                session,
                &config.cell,
                &sid,
                ErrorCode::Timeout,
                &reason,
                counters,
            )
            .await;
            error!(session = sid, "session failed: {reason}");
            recovered.failure = Some(Failure::Restarted);
            recovered.reason = reason;
        }
        // Removed once the report naming it is out, not now: see `DispatchReport::close_settled`.
        records.push(record);
        settled.push(recovered);
    }
    Ok((settled, records))
}

/// How many times a restarted camera-edge asks for an open session's end before it fails it.
const RECOVERY_ASKS: u32 = 3;

/// Asks the cell for one session's end (live messages heard meanwhile count too).
async fn settle(
    session: &Session,
    cell: &str,
    sid: &str,
    waits: &Waits,
    counters: &Counters,
    clock: &SharedClock,
) -> Result<End, EdgeError> {
    let [decision_key, error_key] = select::session_outcome(cell, sid);
    let decisions = subscriber(session, &decision_key).await?;
    let errors = subscriber(session, &error_key).await?;
    let arm = subscriber(session, &select::arm_status(cell)).await?;
    let mut asker = Asker::new(session, cell, sid, waits.query_interval);
    let mut lifecycle = Lifecycle::announced(sid);
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let start = clock.monotonic();
    let mut asked = 0u32;
    let mut next_ask = start;
    let mut execution_deadline = None;
    while !lifecycle.is_over() {
        tokio::select! {
            s = decisions.recv_async() => {
                let Ok(s) = s else { break };
                on_outcome(&mut lifecycle, counters, s.key_expr().as_str(), &s.payload().to_bytes());
            }
            s = errors.recv_async() => {
                let Ok(s) = s else { break };
                on_outcome(&mut lifecycle, counters, s.key_expr().as_str(), &s.payload().to_bytes());
            }
            s = arm.recv_async() => {
                let Ok(s) = s else { break };
                on_outcome(&mut lifecycle, counters, s.key_expr().as_str(), &s.payload().to_bytes());
            }
            item = asker.rx.recv() => {
                if let Some((key, bytes)) = item {
                    on_outcome(&mut lifecycle, counters, &key, &bytes);
                }
            }
            _ = tick.tick() => {
                let now = clock.monotonic();
                if lifecycle.decided() {
                    // Decided and being executed: followed to its end.
                    let deadline = *execution_deadline.get_or_insert(now + waits.execution);
                    if now >= deadline {
                        lifecycle.time_out(waits.execution.as_millis() as u64);
                    }
                } else if asked >= RECOVERY_ASKS && now >= next_ask {
                    lifecycle.fail(Failure::Restarted, String::new());
                }
                if now >= next_ask && !lifecycle.is_over() {
                    next_ask = now + waits.query_interval;
                    asked += 1;
                    counters.incr(counters::END_QUERIES);
                    asker.ask(!lifecycle.decided());
                }
            }
        }
    }
    Ok(lifecycle
        .end()
        .cloned()
        .unwrap_or_else(|| End::failed(Failure::Restarted, String::new())))
}
