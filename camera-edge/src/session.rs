//! One session on the bus: subscribe to its results, publish the manifest once the required
//! roles are present, hand the frames out as the [`Dispatcher`] says, and serve the session's
//! state until its decision comes (or the wait ends).

use std::collections::BTreeMap;
use std::time::Duration;

use tracing::{debug, info, warn};
use urs_bus::zenoh::handlers::FifoChannelHandler;
use urs_bus::zenoh::pubsub::Subscriber;
use urs_bus::zenoh::query::{Query, Queryable};
use urs_bus::zenoh::sample::{Sample, SampleKind};
use urs_bus::zenoh::Session;
use urs_bus::{publish_with_retry, BusError, Counters};
use urs_core::{SharedClock, SystemClock};
use urs_protocol::keys::select;
use urs_protocol::{decode_keyed, Inbound, Key, ViewRef};

use crate::config::CameraConfig;
use crate::counters;
use crate::dispatch::{DispatchLimits, Dispatcher};
use crate::prepare::PreparedSession;
use crate::state::{answer_query, SessionStore};
use crate::EdgeError;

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
    /// Whether the session's decision was seen (false when it failed, or with
    /// `decision_wait_ms` 0).
    pub decided: bool,
    /// Queries for the session's state answered (each one a consensus catching up).
    pub state_queries: u64,
    /// Frames a worker asked for again (it had received them damaged), answered from the
    /// session's buffer.
    pub frames_resent: u64,
}

type Sub = Subscriber<FifoChannelHandler<Sample>>;

/// The session's subscriptions, declared before the manifest goes out: the decision can come
/// right after the last frame.
struct Subscriptions {
    features: Sub,
    rejected: Sub,
    decisions: Sub,
    errors: Sub,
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

    /// Dispatches until every frame is acknowledged.
    async fn dispatch(&mut self, subs: &Subscriptions) -> Result<(), EdgeError> {
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        while !self.dispatcher.is_done() {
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
                q = subs.state.recv_async() => {
                    let Ok(q) = q else { break };
                    answer_query(&q, &self.store, self.prepared, self.counters, &mut self.report).await;
                }
                _ = tick.tick() => self.on_tick()?,
            }
        }
        Ok(())
    }

    /// Waits up to `wait` for the session's decision or error, serving its state meanwhile.
    async fn await_outcome(&mut self, subs: &Subscriptions, wait: Duration) {
        let deadline = tokio::time::sleep(wait);
        tokio::pin!(deadline);
        loop {
            tokio::select! {
                s = subs.decisions.recv_async() => {
                    if s.is_ok() { self.report.decided = true; }
                    break;
                }
                s = subs.errors.recv_async() => {
                    if let Ok(s) = s {
                        if let Ok((_, Inbound::SessionError(e))) =
                            decode_keyed(s.key_expr().as_str(), &s.payload().to_bytes())
                        {
                            warn!(session = %self.sid, stage = e.stage, "session failed: {}", e.reason);
                        }
                    }
                    break;
                }
                q = subs.state.recv_async() => {
                    let Ok(q) = q else { break };
                    answer_query(&q, &self.store, self.prepared, self.counters, &mut self.report).await;
                }
                _ = &mut deadline => {
                    warn!(session = %self.sid, ms = wait.as_millis() as u64, "no decision in time");
                    break;
                }
            }
        }
    }
}

/// Publishes a session and dispatches its frames to the live workers until every frame is
/// acknowledged. Returns when consensus has all it needs (it decides on its own).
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
    let started = clock.monotonic();
    publish_with_retry(session, &manifest_key, manifest, counters).await?;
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
    let mut run = Run {
        session,
        prepared,
        counters,
        cell,
        sid: sid.clone(),
        dispatcher: Dispatcher::new(prepared.frames.keys().copied(), limits, clock.clone()),
        store,
        report: DispatchReport {
            session: sid.clone(),
            frames: prepared.frames.len(),
            ..DispatchReport::default()
        },
    };
    run.dispatch(&subs).await?;
    run.report.elapsed_ms = clock.monotonic().saturating_sub(started).as_millis() as u64;
    info!(session = %sid, frames = run.report.frames, sent = run.report.frames_sent, "every frame acknowledged");
    if config.decision_wait_ms > 0 {
        run.await_outcome(&subs, Duration::from_millis(config.decision_wait_ms))
            .await;
    }
    Ok(run.report)
}
