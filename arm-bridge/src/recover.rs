//! Asking for what the bridge missed: the manifests, decisions and errors of sessions, from
//! whoever serves them (consensus serves the sessions it decided for `serve_decided_ms`,
//! camera-edge the sessions it runs). Every query runs on its own task, bounded in time, replies
//! and bytes; its decoded replies come back to the bridge's loop as one `Recovered` batch once
//! the query is over, so that a session's error is seen with its decision.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, Semaphore};
use tracing::info;
use urs_bus::zenoh::Session;
use urs_bus::Counters;
use urs_protocol::{Decision, Inbound, MessageKind, SessionError, SessionManifest};

use crate::counters;

/// How long one recovery query waits for its replies.
pub const QUERY_TIMEOUT: Duration = Duration::from_secs(5);
/// Replies one query takes at most (the rest are dropped, counted).
pub const MAX_REPLIES: usize = 4096;
/// Bytes of replies one query takes at most (the rest are dropped, counted).
pub const MAX_REPLY_BYTES: usize = 64 << 20;
/// Sessions one batch carries at most (manifests and decisions each).
pub const MAX_SESSIONS: usize = 1024;
/// Recovery queries in flight at once, for each of the two kinds of [`Ask`]; a query beyond it
/// is not sent (asked again later).
pub const MAX_IN_FLIGHT: usize = 16;

/// What a recovery query is about, each kind with its own [`MAX_IN_FLIGHT`] slots, so that
/// decisions for sessions nobody announced (a consensus certificate can send any number, each
/// asking for its manifest) never take the slots of the sessions the bridge has a manifest of
/// (found in the 100 000-per-kind flood, 2026-12-25: the real session's decision, shed while it
/// waited for its manifest, could not be asked for again, every slot held by such queries).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Ask {
    /// The cell's open sessions, or the decision or error of a session whose manifest is known.
    Known,
    /// The manifest of a session a decision named and no manifest announced.
    Stranger,
}

/// The in-flight slots of the two kinds of [`Ask`].
#[derive(Clone)]
struct Slots {
    known: Arc<Semaphore>,
    stranger: Arc<Semaphore>,
}

impl Slots {
    fn new() -> Self {
        Self {
            known: Arc::new(Semaphore::new(MAX_IN_FLIGHT)),
            stranger: Arc::new(Semaphore::new(MAX_IN_FLIGHT)),
        }
    }

    /// A slot of `kind`'s, held as long as the permit; `None` when all are taken.
    fn take(&self, kind: Ask) -> Option<tokio::sync::OwnedSemaphorePermit> {
        let slots = match kind {
            Ask::Known => &self.known,
            Ask::Stranger => &self.stranger,
        };
        slots.clone().try_acquire_owned().ok()
    }
}

/// What one query brought back, decoded and checked by [`urs_protocol::decode_keyed`].
#[derive(Debug, Default)]
pub(crate) struct Recovered {
    /// The selector asked.
    pub selector: String,
    /// Manifests served.
    pub manifests: Vec<SessionManifest>,
    /// Decisions served.
    pub decisions: Vec<Decision>,
    /// Sessions with a [`urs_protocol::SessionError`] served that fails them (reuse refusals
    /// excluded: [`urs_protocol::SessionError::refused_reuse`]), the first error served of each:
    /// none of them is executed, and one the journal holds accepted and unfinished (interrupted
    /// by a crash, or held by the emergency stop) is given up, as for an error heard live.
    pub errors: BTreeMap<String, SessionError>,
}

/// Sends recovery queries and hands their batches to the bridge's loop.
#[derive(Clone)]
pub(crate) struct Asker {
    session: Session,
    counters: Counters,
    tx: mpsc::Sender<Recovered>,
    slots: Slots,
}

impl Asker {
    /// An asker on `session`, and the receiver of its batches.
    pub(crate) fn new(session: Session, counters: Counters) -> (Self, mpsc::Receiver<Recovered>) {
        let (tx, rx) = mpsc::channel(MAX_IN_FLIGHT);
        (
            Self {
                session,
                counters,
                tx,
                slots: Slots::new(),
            },
            rx,
        )
    }

    /// Sends a query of kind [`Ask::Known`] for `selector` on its own task; `false` when
    /// [`MAX_IN_FLIGHT`] of that kind are already out (nothing sent).
    pub(crate) fn ask(&self, selector: String) -> bool {
        self.ask_as(Ask::Known, selector)
    }

    /// Sends a query of kind `kind` for `selector` on its own task; `false` when
    /// [`MAX_IN_FLIGHT`] of that kind are already out (nothing sent).
    pub(crate) fn ask_as(&self, kind: Ask, selector: String) -> bool {
        let Some(slot) = self.slots.take(kind) else {
            return false;
        };
        self.counters.incr(counters::RECOVERY_QUERIES);
        let (session, counters, tx) =
            (self.session.clone(), self.counters.clone(), self.tx.clone());
        tokio::spawn(async move {
            let batch = query(&session, &counters, selector).await;
            drop(slot);
            // The bridge is gone when this fails: nothing left to recover for.
            let _ = tx.send(batch).await;
        });
        true
    }
}

/// One query ([`urs_bus::query_remote`]): its replies decoded, the manifests, decisions and
/// errors kept, within the bounds.
async fn query(session: &Session, counters: &Counters, selector: String) -> Recovered {
    let mut batch = Recovered {
        selector: selector.clone(),
        ..Recovered::default()
    };
    let bounds = urs_bus::QueryBounds {
        timeout: QUERY_TIMEOUT,
        max_replies: MAX_REPLIES,
        max_bytes: MAX_REPLY_BYTES,
        remote_only: false,
    };
    // Only what can end or start a session is decoded; the features and frames camera-edge
    // also serves for an open session are not the bridge's.
    let got = urs_bus::query_remote(
        session,
        &selector,
        &[
            MessageKind::Manifest,
            MessageKind::Decision,
            MessageKind::SessionError,
        ],
        bounds,
        counters,
    )
    .await;
    counters.add(counters::RECOVERY_DROPPED, got.dropped as u64);
    counters.add(counters::MALFORMED, got.bad as u64);
    for (_, message) in got.replies {
        match message {
            Inbound::Manifest(m) if batch.manifests.len() < MAX_SESSIONS => {
                batch.manifests.push(m);
            }
            Inbound::Decision(d) if batch.decisions.len() < MAX_SESSIONS => {
                batch.decisions.push(d);
            }
            // A reuse refusal names a later manifest under a decided session's id: the session
            // stands, and its decision is still executed.
            Inbound::SessionError(e) if e.refused_reuse().is_some() => {}
            Inbound::SessionError(e) if batch.errors.len() < MAX_SESSIONS => {
                batch.errors.entry(e.session.clone()).or_insert(e);
            }
            _ => counters.incr(counters::RECOVERY_DROPPED),
        }
    }
    if !(batch.manifests.is_empty() && batch.decisions.is_empty() && batch.errors.is_empty()) {
        info!(
            selector,
            manifests = batch.manifests.len(),
            decisions = batch.decisions.len(),
            errors = batch.errors.len(),
            "recovered"
        );
    }
    batch
}

/// The ids of sessions a [`urs_protocol::SessionError`] failed (heard live or served), the
/// oldest forgotten first beyond its bound: their decisions are not executed.
#[derive(Debug)]
pub struct FailedSessions {
    ids: BTreeSet<String>,
    order: std::collections::VecDeque<String>,
    cap: usize,
}

impl FailedSessions {
    /// An empty memory of at most `cap` ids.
    pub fn new(cap: usize) -> Self {
        Self {
            ids: BTreeSet::new(),
            order: std::collections::VecDeque::new(),
            cap,
        }
    }

    /// Remembers a failed session; returns whether it was new.
    pub fn insert(&mut self, session: &str) -> bool {
        if !self.ids.insert(session.to_string()) {
            return false;
        }
        self.order.push_back(session.to_string());
        while self.order.len() > self.cap {
            if let Some(old) = self.order.pop_front() {
                self.ids.remove(&old);
            }
        }
        true
    }

    /// Whether a session is remembered as failed.
    pub fn contains(&self, session: &str) -> bool {
        self.ids.contains(session)
    }

    /// How many ids are remembered.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// Whether none is.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

#[cfg(test)]
mod failed_tests {
    use super::{Ask, FailedSessions, Slots, MAX_IN_FLIGHT};

    #[test]
    fn strangers_manifests_never_take_the_known_sessions_slots() {
        let slots = Slots::new();
        let held: Vec<_> = (0..MAX_IN_FLIGHT)
            .map(|_| slots.take(Ask::Stranger).unwrap())
            .collect();
        assert!(
            slots.take(Ask::Stranger).is_none(),
            "the strangers' slots are full"
        );
        let known = slots.take(Ask::Known);
        assert!(known.is_some(), "a known session's query still goes out");
        drop(held);
        assert!(
            slots.take(Ask::Stranger).is_some(),
            "freed when the queries end"
        );
    }

    #[test]
    fn failed_sessions_are_bounded() {
        let mut f = FailedSessions::new(2);
        assert!(f.insert("a") && !f.insert("a"));
        f.insert("b");
        f.insert("c");
        assert!(!f.contains("a") && f.contains("b") && f.contains("c"));
        assert_eq!(f.len(), 2);
    }
}
