//! consensus: gathers the manifest and the features of each sorting session and decides the bin
//! of every object (agglomerative clustering for one view per object, MVEC for several). The rules
//! and the decision live in `urs-decide`; this crate only wires them to the bus.
//!
//! In: `urs/<cell>/session/*/manifest`, `.../features/*/*`, `.../rejected/*/*`, each checked by
//! [`urs_protocol::decode_keyed`] (the key and the body must agree).
//! Out: `urs/<cell>/session/<s>/decision` ([`urs_protocol::Decision`]) once every view is in, or
//! `urs/<cell>/session/<s>/error` ([`urs_protocol::SessionError`]) when the session times out or
//! cannot be decided; `urs/<cell>/config/consensus/<id>` (its [`ConsensusConfig`]) at start.
//! Each session is decided at most once; duplicates are counted and dropped.
//!
//! Decisions run on the blocking pool, never on the event loop: a heavy session does not delay
//! the inputs of the others, and a stopping node cancels the decisions under way.
//!
//! Recovery: camera-edge serves the state of each session it runs (manifest, features and
//! rejections received so far) as a queryable. A consensus that starts in the middle of sessions
//! (a restart after a crash) asks for the state of every open session of its cell; one whose
//! inputs stop coming (a link that went down) is asked again every `requery_ms`. What comes back
//! goes through the same checks as live messages, so nothing is counted twice. In turn, consensus
//! serves the manifest and the decision of each session it decided for `serve_decided_ms`, on
//! `urs/<cell>/session/<s>/{manifest,decision}` (a get on `urs/<cell>/session/<s>/**` or on
//! `.../decision`), for an arm-bridge that missed them.
//!
//! Session ids are unique per cell. The same manifest again (camera-edge re-announcing it, a
//! state query's answer) is a harmless duplicate. A different manifest under the id of a session
//! this node decided or failed is refused at once with a [`urs_protocol::SessionError`] on that
//! id's error key (stage `consensus`, code `invalid_input`, reason starting with
//! [`urs_decide::REUSED_ID_PREFIX`] and the refused manifest's `created_ns`, then when and how the
//! first session ended): the first session stands, and [`urs_decide::refused_reuse`] tells every
//! node which manifest the error is about. A different manifest under the id of a session still
//! open fails that session with code `conflicting_manifest` (the frames and features of the two
//! cannot be told apart; docs/protocol.md, "Authority"). With a
//! `state_dir`, the finished ids are kept in a crash-safe record ([`DecidedRecord`]) and a
//! restarted consensus refuses reused ids as before; a session decided before the restart and
//! still open at camera-edge is decided again (the same decision) so that it is served again.
//!
//! Limits: a manifest over the cell's [`urs_decide::SessionLimits`] (objects, views, partitions,
//! the work and memory of its decision; [`ConsensusConfig`]'s `max_*`) fails up front with the
//! numbers, so no session can keep the node busy for hours.

pub mod bins;
mod config;
pub mod served;
mod state;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{publish_with_retry, BusError, Counters, SharedClock, Shutdown, SystemClock};
use urs_decide::{decide_cancellable, Action, DecideError, Ready, SessionTable};
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, encode, Decision, Features, Inbound, Key, MemoryCause, MessageKind, SessionError,
    SessionManifest, ViewRef,
};

use crate::bins::Bins;

pub use config::ConsensusConfig;
pub use served::Served;
pub use state::{DecidedRecord, StateError, RECORD_FILE};
pub use urs_decide::counters;

/// Role of the node in presence tokens and configuration keys.
pub const ROLE: &str = urs_bus::roles::CONSENSUS;

/// Errors of the consensus node.
#[derive(Debug, thiserror::Error)]
pub enum ConsensusError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The record of finished sessions cannot be opened.
    #[error(transparent)]
    State(#[from] StateError),
}

/// What a decision on the blocking pool gives back: its inputs and its result.
type Decided = (
    SessionManifest,
    BTreeMap<ViewRef, Features>,
    Result<Decision, DecideError>,
);

/// A decision that finished on the blocking pool.
struct Outcome {
    session: String,
    elapsed: Duration,
    result: Result<Decided, tokio::task::JoinError>,
}

/// Runs the consensus node until `shutdown`, on the system clock.
pub async fn run(
    session: Session,
    config: ConsensusConfig,
    counters: Counters,
    shutdown: Shutdown,
) -> Result<(), ConsensusError> {
    run_with_clock(session, config, SystemClock::shared(), counters, shutdown).await
}

/// Runs the consensus node until `shutdown`, reading time from `clock`.
pub async fn run_with_clock(
    session: Session,
    config: ConsensusConfig,
    clock: SharedClock,
    counters: Counters,
    mut shutdown: Shutdown,
) -> Result<(), ConsensusError> {
    let cell = config.cell.clone();
    let id = format!("consensus-{}", std::process::id());
    let (mut record, restored) = match &config.state_dir {
        Some(dir) => {
            let (record, restored) = DecidedRecord::open(dir)?;
            (Some(record), restored)
        }
        None => (None, Vec::new()),
    };
    let subscribe = |key: String| {
        let session = &session;
        async move {
            session
                .declare_subscriber(&key)
                .await
                .map_err(BusError::zenoh("subscribe", key.clone()))
        }
    };
    let mut bins = Bins::open(
        &cell,
        config.bin_memory,
        config.memory(),
        config.state_dir.as_deref(),
    )?;
    let manifests = subscribe(select::manifests(&cell)).await?;
    let emptied = subscribe(select::bins_emptied(&cell)).await?;
    let features = subscribe(select::features(&cell)).await?;
    let rejections = subscribe(select::rejections(&cell)).await?;
    let served = Served::new(
        clock.clone(),
        Duration::from_millis(config.serve_decided_ms),
    );
    let _serving = if config.serve_decided_ms > 0 {
        Some(serve_decided(&session, &cell, served.clone()).await?)
    } else {
        None
    };
    let _memory = if bins.enabled {
        Some(bins::serve_latest(&session, &cell, bins.latest.clone()).await?)
    } else {
        None
    };
    let _config = urs_bus::announce_config(&session, &cell, ROLE, &id, &config, &counters).await?;
    let _presence = urs_bus::announce(&session, &cell, ROLE, &id).await?;

    let (recover_tx, mut recover_rx) = mpsc::channel::<(Key, Inbound)>(1024);
    let (done_tx, mut done_rx) = mpsc::unbounded_channel::<Outcome>();
    let shell = Shell {
        session: session.clone(),
        cell: cell.clone(),
        counters: counters.clone(),
        clock: clock.clone(),
        query_timeout: config.query_timeout(),
        recover_tx,
        done_tx,
        cancel: Arc::new(AtomicBool::new(false)),
        served,
    };
    let mut table = SessionTable::new(&cell, config.table(), clock, counters.clone());
    if !restored.is_empty() {
        info!(
            cell,
            sessions = restored.len(),
            "finished sessions restored from the record"
        );
    }
    table.restore(restored);
    if bins.enabled {
        if let Some(state) = bins.publishable(MemoryCause::Restored) {
            shell.publish_memory(&state).await;
        }
    }
    // Sessions already under way (this node restarted): their state, from camera-edge.
    shell.query_state(select::open_sessions(&cell));
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    info!(cell, "consensus ready");
    loop {
        let actions = tokio::select! {
            _ = shutdown.wait() => break,
            s = manifests.recv_async() => match s {
                Ok(s) => shell.inbound(&mut table, s.key_expr().as_str(), &s.payload().to_bytes()),
                Err(_) => break,
            },
            s = features.recv_async() => match s {
                Ok(s) => shell.inbound(&mut table, s.key_expr().as_str(), &s.payload().to_bytes()),
                Err(_) => break,
            },
            s = rejections.recv_async() => match s {
                Ok(s) => shell.inbound(&mut table, s.key_expr().as_str(), &s.payload().to_bytes()),
                Err(_) => break,
            },
            Some((key, message)) = recover_rx.recv() => {
                counters.incr(counters::RECOVERED);
                // Camera-edge serves the manifests, features and rejections of open sessions,
                // another consensus the manifests and decisions of decided ones (which close them
                // here too); the query takes nothing else.
                match key {
                    Key::Manifest { .. }
                    | Key::Features { .. }
                    | Key::FrameRejected { .. }
                    | Key::Decision { .. } => table.on_inbound(message).into_iter().collect(),
                    _ => Vec::new(),
                }
            }
            s = emptied.recv_async() => match s {
                Ok(s) => {
                    shell.on_emptied(&mut bins, s.key_expr().as_str(), &s.payload().to_bytes()).await;
                    Vec::new()
                }
                Err(_) => break,
            },
            Some(outcome) = done_rx.recv() => {
                shell.finish(&mut table, &mut bins, outcome).await;
                Vec::new()
            }
            _ = tick.tick() => table.tick(),
        };
        for action in actions {
            shell.act(action, &mut table, &mut bins).await;
        }
        // Every session's end is on disk before the next input is read.
        for finished in table.take_new_finished() {
            let Some(record) = record.as_mut() else {
                break;
            };
            if let Err(e) = record.append(&finished, || table.finished_all().collect()) {
                counters.incr(counters::RECORD_FAILURES);
                warn!(
                    session = finished.session,
                    "not recorded; a restart will not know this id: {e}"
                );
            }
        }
    }
    // Decisions under way give up at their next partition; a restarted consensus recovers their
    // sessions from camera-edge.
    shell.cancel.store(true, Ordering::Relaxed);
    info!(cell, "consensus stopped");
    Ok(())
}

/// What the event loop needs to act on the table's answers.
struct Shell {
    session: Session,
    cell: String,
    counters: Counters,
    clock: SharedClock,
    query_timeout: Duration,
    recover_tx: mpsc::Sender<(Key, Inbound)>,
    done_tx: mpsc::UnboundedSender<Outcome>,
    cancel: Arc<AtomicBool>,
    served: Served,
}

impl Shell {
    /// Decodes a (key, payload) pair and feeds it to the table.
    fn inbound(&self, table: &mut SessionTable, key: &str, payload: &[u8]) -> Vec<Action> {
        match decode_keyed(key, payload) {
            Ok((_, message)) => table.on_inbound(message).into_iter().collect(),
            Err(e) => {
                self.counters.incr(counters::MALFORMED);
                warn!("malformed message: {e}");
                Vec::new()
            }
        }
    }

    async fn act(&self, action: Action, table: &mut SessionTable, bins: &mut Bins) {
        match action {
            Action::Decide(ready) if bins.enabled => {
                self.decide_with_memory(table, bins, ready).await
            }
            Action::Decide(ready) => self.spawn_decision(ready),
            Action::Fail(error) | Action::Refuse(error) => self.publish_error(error).await,
            Action::Requery { session } => {
                info!(
                    session,
                    "inputs stopped; asking camera-edge for the session's state"
                );
                self.query_state(select::session_state(&self.cell, &session));
            }
        }
    }

    /// Decides on the blocking pool; the outcome comes back to the event loop on `done_tx`.
    fn spawn_decision(&self, ready: Ready) {
        self.spawn_decide(ready, |ready, cancel| {
            decide_cancellable(&ready.manifest, &ready.features, cancel)
        });
    }

    /// Runs `decide` on the blocking pool (with the node's cancel flag); the outcome comes back
    /// to the event loop on `done_tx`.
    fn spawn_decide(
        &self,
        ready: Ready,
        decide: impl FnOnce(&Ready, &AtomicBool) -> Result<Decision, DecideError> + Send + 'static,
    ) {
        let (tx, cancel, clock) = (
            self.done_tx.clone(),
            self.cancel.clone(),
            self.clock.clone(),
        );
        let session = ready.manifest.session.clone();
        tokio::spawn(async move {
            let started = clock.monotonic();
            let result = tokio::task::spawn_blocking(move || {
                let decision = decide(&ready, &cancel);
                (ready.manifest, ready.features, decision)
            })
            .await;
            let elapsed = clock.monotonic().saturating_sub(started);
            // The loop is gone only when the node stops; the outcome is not needed then.
            let _ = tx.send(Outcome {
                session,
                elapsed,
                result,
            });
        });
    }

    /// Publishes what a decision came to.
    async fn finish(&self, table: &mut SessionTable, bins: &mut Bins, outcome: Outcome) {
        let Outcome {
            session,
            elapsed,
            result,
        } = outcome;
        let (code, reason) = match result {
            Ok((manifest, features, Ok(decision))) => {
                if decision.memory.is_some() {
                    if let Err(reason) = self.remember(bins, &manifest, &features, &decision).await
                    {
                        let reason = format!("cannot remember the decision: {reason}");
                        let code = urs_protocol::ErrorCode::InvalidInput;
                        self.fail_session(table, &session, code, reason).await;
                        return;
                    }
                }
                self.counters.incr(counters::DECIDED);
                info!(
                    session,
                    method = %decision.method,
                    memory = decision.memory.as_ref().map(|m| m.version),
                    ms = elapsed.as_millis() as u64,
                    "decided"
                );
                self.publish_decision(&manifest, &decision).await;
                return;
            }
            Ok((_, _, Err(e))) if e.is_cancelled() => return,
            Ok((_, _, Err(e))) => (e.code(), e.to_string()),
            Err(e) => (
                urs_protocol::ErrorCode::ClusteringFailed,
                format!("decision task failed: {e}"),
            ),
        };
        let reason = format!("cannot decide: {reason}");
        self.fail_session(table, &session, code, reason).await;
    }

    /// Fails a session this node cannot decide: counted, closed in the table, and published.
    async fn fail_session(
        &self,
        table: &mut SessionTable,
        session: &str,
        code: urs_protocol::ErrorCode,
        reason: String,
    ) {
        self.counters.incr(counters::FAILED);
        table.decision_failed(session);
        warn!(session, "{reason}");
        self.publish_error(SessionError {
            session: session.to_string(),
            cell: self.cell.clone(),
            stage: "consensus".into(),
            code,
            reason: urs_protocol::limits::clip_text(reason),
            missing: Vec::new(),
        })
        .await;
    }

    async fn publish_error(&self, error: SessionError) {
        let key = Key::SessionError {
            cell: self.cell.clone(),
            session: error.session.clone(),
        };
        self.publish_or_warn(&key, &error, "").await;
    }

    /// Publishes `message` on `key` (with retries); says so when it cannot (`served`: what still
    /// reaches whoever asks).
    async fn publish_or_warn<M: urs_protocol::Message>(
        &self,
        key: &Key,
        message: &M,
        served: &str,
    ) -> bool {
        let ok = publish_with_retry(&self.session, key, message, &self.counters)
            .await
            .is_ok();
        if !ok {
            warn!("{key}: could not be published{served}");
        }
        ok
    }

    /// Publishes a decision and serves it (with its manifest) to whoever asks later.
    async fn publish_decision(&self, manifest: &SessionManifest, decision: &Decision) {
        let key = Key::Decision {
            cell: self.cell.clone(),
            session: decision.session.clone(),
        };
        let served = "; it is still served to whoever asks";
        self.publish_or_warn(&key, decision, served).await;
        self.keep_decided(manifest, decision);
    }

    fn keep_decided(&self, manifest: &SessionManifest, decision: &Decision) {
        let (cell, session) = (self.cell.clone(), manifest.session.clone());
        let manifest_key = Key::Manifest {
            cell: cell.clone(),
            session: session.clone(),
        };
        let decision_key = Key::Decision {
            cell,
            session: session.clone(),
        };
        match (encode(manifest), encode(decision)) {
            (Ok(m), Ok(d)) => self.served.insert(
                &session,
                (manifest_key.to_string(), m),
                (decision_key.to_string(), d),
            ),
            (Err(e), _) | (_, Err(e)) => warn!(session, "not served: {e}"),
        }
    }

    /// Asks camera-edge for the state of the sessions `selector` names; the answers come back on
    /// `recover_tx` as (key, encoded message), to go through the same checks as live messages.
    fn query_state(&self, selector: String) {
        self.counters.incr(counters::STATE_QUERIES);
        let (session, counters, tx) = (
            self.session.clone(),
            self.counters.clone(),
            self.recover_tx.clone(),
        );
        let bounds = urs_bus::QueryBounds {
            timeout: self.query_timeout,
            // Not our own decided sessions: they are finished here already.
            remote_only: true,
            ..urs_bus::QueryBounds::default()
        };
        tokio::spawn(async move {
            let got = urs_bus::query_remote(
                &session,
                &selector,
                &[
                    MessageKind::Manifest,
                    MessageKind::Features,
                    MessageKind::FrameRejected,
                    MessageKind::Decision,
                ],
                bounds,
                &counters,
            )
            .await;
            let n = got.replies.len();
            for item in got.replies {
                if tx.send(item).await.is_err() {
                    return;
                }
            }
            if n > 0 {
                info!(selector, messages = n, "session state recovered");
            }
        });
    }
}

/// Serves the manifest and the decision of recently decided sessions on
/// `urs/<cell>/session/*/{manifest,decision}`, to whoever asks but this node itself.
async fn serve_decided(
    session: &Session,
    cell: &str,
    served: Served,
) -> Result<urs_bus::zenoh::query::Queryable<()>, BusError> {
    use urs_bus::zenoh::key_expr::KeyExpr;
    use urs_bus::zenoh::sample::Locality;
    let key = select::open_sessions(cell);
    session
        .declare_queryable(&key)
        .allowed_origin(Locality::Remote)
        .callback(move |query| {
            let asked = query.key_expr().clone();
            let matches = |k: &str| KeyExpr::try_from(k).is_ok_and(|k| asked.intersects(&k));
            for (key, bytes) in served.matching(matches) {
                // Replies go out from Zenoh's own thread; nothing here blocks for long.
                if let Err(e) = urs_bus::zenoh::Wait::wait(query.reply(&key, bytes)) {
                    warn!("serving {key}: {e}");
                }
            }
        })
        .await
        .map_err(BusError::zenoh("declare queryable", key))
}

/// Opens a Zenoh session and runs consensus until `shutdown` (`urs node consensus`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    config: ConsensusConfig,
    shutdown: Shutdown,
) -> Result<(), ConsensusError> {
    let session = urs_bus::open(bus).await?;
    run(session, config, Counters::default(), shutdown).await
}
