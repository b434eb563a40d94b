//! The event loop's hands: what consensus does with the session table's answers (decide on the
//! blocking pool, publish decisions and errors, ask camera-edge for a session's state) and the
//! queryable that serves decided sessions.

use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{publish_with_retry, BusError, Counters, SharedClock};
use urs_decide::{decide_cancellable, Action, DecideError, Ready, SessionTable};
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, encode, Decision, Features, Inbound, Key, MessageKind, SessionError,
    SessionManifest, ViewRef,
};

use crate::bins::Bins;
use crate::{counters, Served};

/// What a decision on the blocking pool gives back: its inputs and its result.
pub(crate) type Decided = (
    SessionManifest,
    BTreeMap<ViewRef, Features>,
    Result<Decision, DecideError>,
);

/// A decision that finished on the blocking pool.
pub(crate) struct Outcome {
    pub(crate) session: String,
    pub(crate) elapsed: Duration,
    pub(crate) result: Result<Decided, tokio::task::JoinError>,
}

/// What the event loop needs to act on the table's answers.
pub(crate) struct Shell {
    pub(crate) session: Session,
    pub(crate) cell: String,
    pub(crate) counters: Counters,
    pub(crate) clock: SharedClock,
    pub(crate) query_timeout: Duration,
    pub(crate) recover_tx: mpsc::Sender<(Key, Inbound)>,
    pub(crate) done_tx: mpsc::UnboundedSender<Outcome>,
    pub(crate) cancel: Arc<AtomicBool>,
    pub(crate) served: Served,
}

impl Shell {
    /// Decodes a (key, payload) pair and feeds it to the table.
    pub(crate) fn inbound(
        &self,
        table: &mut SessionTable,
        key: &str,
        payload: &[u8],
    ) -> Vec<Action> {
        match decode_keyed(key, payload) {
            Ok((_, message)) => table.on_inbound(message).into_iter().collect(),
            Err(e) => {
                self.counters.incr(counters::MALFORMED);
                warn!("malformed message: {e}");
                Vec::new()
            }
        }
    }

    pub(crate) async fn act(&self, action: Action, table: &mut SessionTable, bins: &mut Bins) {
        match action {
            Action::Decide(ready) if bins.enabled => {
                self.decide_with_memory(table, bins, ready).await
            }
            Action::Decide(ready) => self.spawn_decision(ready),
            Action::Fail(error) | Action::Refuse(error) => self.publish_error(error).await,
            Action::Requery { session } => {
                info!(
                    session,
                    "inputs stopped, or its decision asked for and its manifest missing; asking camera-edge for the session's state"
                );
                self.query_state(select::session_state(&self.cell, &session));
            }
        }
    }

    /// Decides on the blocking pool; the outcome comes back to the event loop on `done_tx`.
    pub(crate) fn spawn_decision(&self, ready: Ready) {
        self.spawn_decide(ready, |ready, cancel| {
            decide_cancellable(&ready.manifest, &ready.features, cancel)
        });
    }

    /// Runs `decide` on the blocking pool (with the node's cancel flag); the outcome comes back
    /// to the event loop on `done_tx`.
    pub(crate) fn spawn_decide(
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
    pub(crate) async fn finish(&self, table: &mut SessionTable, bins: &mut Bins, outcome: Outcome) {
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
    pub(crate) async fn fail_session(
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

    pub(crate) async fn publish_error(&self, error: SessionError) {
        let key = Key::SessionError {
            cell: self.cell.clone(),
            session: error.session.clone(),
        };
        self.publish_or_warn(&key, &error, "").await;
    }

    /// Publishes `message` on `key` (with retries); says so when it cannot (`served`: what still
    /// reaches whoever asks).
    pub(crate) async fn publish_or_warn<M: urs_protocol::Message>(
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
    pub(crate) async fn publish_decision(&self, manifest: &SessionManifest, decision: &Decision) {
        let key = Key::Decision {
            cell: self.cell.clone(),
            session: decision.session.clone(),
        };
        let served = "; it is still served to whoever asks";
        self.publish_or_warn(&key, decision, served).await;
        self.keep_decided(manifest, decision);
    }

    pub(crate) fn keep_decided(&self, manifest: &SessionManifest, decision: &Decision) {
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
    pub(crate) fn query_state(&self, selector: String) {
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
                    MessageKind::Accepted,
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

/// Keeps, for each session [`Served`] still serves, the first error published for it that fails
/// it (a reuse refusal fails nothing: [`SessionError::refused_reuse`]); served with the session
/// from then on. A callback subscriber: it decodes, checks and stores, nothing more.
pub(crate) async fn keep_errors(
    session: &Session,
    cell: &str,
    served: Served,
    counters: Counters,
) -> Result<urs_bus::zenoh::pubsub::Subscriber<()>, BusError> {
    let key = select::session_errors(cell);
    session
        .declare_subscriber(&key)
        .callback(move |sample| {
            let key = sample.key_expr().as_str().to_string();
            let bytes = sample.payload().to_bytes().to_vec();
            match decode_keyed(&key, &bytes) {
                Ok((_, Inbound::SessionError(e))) if e.refused_reuse().is_none() => {
                    if served.insert_error(&e.session, (key, bytes)) {
                        counters.incr(counters::ERRORS_SERVED);
                    }
                }
                Ok(_) => {}
                Err(_) => counters.incr(counters::MALFORMED),
            }
        })
        .await
        .map_err(BusError::zenoh("declare subscriber", key))
}

/// Serves the manifest and the decision of recently decided sessions on
/// `urs/<cell>/session/*/{manifest,decision}`, to whoever asks but this node itself.
pub(crate) async fn serve_decided(
    session: &Session,
    cell: &str,
    served: Served,
    asked: mpsc::Sender<String>,
) -> Result<urs_bus::zenoh::query::Queryable<()>, BusError> {
    use urs_bus::zenoh::key_expr::KeyExpr;
    use urs_bus::zenoh::sample::Locality;
    let key = select::open_sessions(cell);
    session
        .declare_queryable(&key)
        .allowed_origin(Locality::Remote)
        .callback(move |query| {
            let asked_key = query.key_expr().clone();
            let matches = |k: &str| KeyExpr::try_from(k).is_ok_and(|k| asked_key.intersects(&k));
            let mut answered = false;
            for (key, bytes) in served.matching(matches) {
                answered = true;
                // Replies go out from Zenoh's own thread; nothing here blocks for long.
                if let Err(e) = urs_bus::zenoh::Wait::wait(query.reply(&key, bytes)) {
                    warn!("serving {key}: {e}");
                }
            }
            // The decision of one session, not served: the event loop checks whether the table
            // lacks its manifest (and then asks camera-edge for the session's state).
            if !answered {
                if let Ok(Key::Decision { session, .. }) = Key::parse(asked_key.as_str()) {
                    let _ = asked.try_send(session);
                }
            }
        })
        .await
        .map_err(BusError::zenoh("declare queryable", key))
}
