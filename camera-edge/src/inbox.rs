//! Bounded inboxes: what camera-edge's subscriptions and queryable receive, held in queues bounded
//! in count and in bytes.
//!
//! Each subscription is a callback on Zenoh's receive path that never blocks: a sample that fails
//! the inbox's check (its size, then decoding what a small message claims to be) is dropped at once, and one that
//! does not fit is shed; both are counted ([`crate::counters::SHED`]) and logged (the first
//! time, then every 1000th). A flood on one key therefore costs at most its inbox's bound, and
//! never delays another inbox nor Zenoh's receive path (a blocking FIFO of 256 samples did: the
//! answers a node waited for queued behind garbage).

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

use tokio::sync::mpsc;
use tracing::warn;
use urs_bus::zenoh::query::Query;
use urs_bus::zenoh::sample::{Sample, SampleKind};
use urs_bus::zenoh::Session;
use urs_bus::{BusError, Counters};

use crate::counters;
use crate::EdgeError;

/// A sample's key, payload and kind (put or delete), copied off Zenoh's receive path.
#[derive(Debug, Clone)]
pub struct Msg {
    /// Its key.
    pub key: String,
    /// Its payload.
    pub bytes: Vec<u8>,
    /// Put or delete (a liveliness token appearing or going).
    pub kind: SampleKind,
}

/// An inbox's bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bounds {
    /// Items held at most.
    pub items: usize,
    /// Bytes held at most (payloads and keys).
    pub bytes: usize,
}

/// Samples shed by one receiving path: counted ([`crate::counters::SHED`]), and logged by the
/// caller the first time, then every 1000th.
struct Shedding {
    shed: AtomicU64,
    counters: Counters,
}

impl Shedding {
    fn new(counters: &Counters) -> Self {
        Shedding {
            shed: AtomicU64::new(0),
            counters: counters.clone(),
        }
    }

    /// Counts one shed sample; the number shed so far when this one is to be logged.
    fn count(&self) -> Option<u64> {
        self.counters.incr(counters::SHED);
        let n = self.shed.fetch_add(1, Ordering::Relaxed);
        n.is_multiple_of(1000).then_some(n + 1)
    }
}

/// The sending side of an inbox (lives in the Zenoh callback).
struct Feed<T> {
    name: &'static str,
    tx: mpsc::Sender<(T, usize)>,
    bytes: Arc<AtomicUsize>,
    max_bytes: usize,
    shed: Shedding,
}

impl<T> Feed<T> {
    fn offer(&self, item: T, size: usize) {
        let before = self.bytes.fetch_add(size, Ordering::AcqRel);
        let over = before > 0 && before + size > self.max_bytes;
        if over || self.tx.try_send((item, size)).is_err() {
            self.bytes.fetch_sub(size, Ordering::AcqRel);
            self.drop_one("full");
        }
    }

    fn drop_one(&self, why: &str) {
        if let Some(shed) = self.shed.count() {
            warn!(
                inbox = self.name,
                shed,
                max_bytes = self.max_bytes,
                "inbox {why}: sample shed"
            );
        }
    }
}

/// The receiving side of an inbox; holds the subscription (or queryable) it is fed by.
pub struct Inbox<T> {
    rx: mpsc::Receiver<(T, usize)>,
    bytes: Arc<AtomicUsize>,
    _source: Box<dyn std::any::Any + Send + Sync>,
}

impl<T> Inbox<T> {
    /// The next item (`None` once the subscription is gone).
    pub async fn recv(&mut self) -> Option<T> {
        let (item, size) = self.rx.recv().await?;
        self.bytes.fetch_sub(size, Ordering::AcqRel);
        Some(item)
    }
}

fn channel<T>(
    name: &'static str,
    bounds: Bounds,
    counters: &Counters,
) -> (Feed<T>, mpsc::Receiver<(T, usize)>, Arc<AtomicUsize>) {
    let (tx, rx) = mpsc::channel(bounds.items.max(1));
    let bytes = Arc::new(AtomicUsize::new(0));
    (
        Feed {
            name,
            tx,
            bytes: bytes.clone(),
            max_bytes: bounds.bytes,
            shed: Shedding::new(counters),
        },
        rx,
        bytes,
    )
}

/// A sample that passed its inbox's check: its key and payload, and what the check made of it.
#[derive(Debug, Clone)]
pub struct Received<T> {
    /// Its key.
    pub key: String,
    /// Its payload, as it came.
    pub bytes: Vec<u8>,
    /// What `decode` made of it.
    pub item: T,
}

/// Subscriptions to `keys` into one inbox of `bounds`; `decode(key, payload)` is the check a
/// sample passes before it is queued, on Zenoh's receive path (worker tokens have their own:
/// [`subscribe_tokens`]), and what it returns travels with the sample, so the loop never
/// decodes it again. What it refuses (`None`) is counted as shed and never takes a place in the
/// queue, so garbage cannot push a real message out of a full inbox: it should decode what a
/// small message claims to be (a few microseconds) rather than leave that to the loop.
pub async fn subscribe<T: Send + 'static>(
    session: &Session,
    name: &'static str,
    keys: &[String],
    bounds: Bounds,
    counters: &Counters,
    decode: impl Fn(&str, &[u8]) -> Option<T> + Send + Sync + 'static,
) -> Result<Inbox<Received<T>>, EdgeError> {
    let (feed, rx, bytes) = channel(name, bounds, counters);
    let feed = Arc::new(feed);
    let decode = Arc::new(decode);
    let mut sources: Vec<Box<dyn std::any::Any + Send + Sync>> = Vec::new();
    for key in keys {
        let (feed, decode) = (feed.clone(), decode.clone());
        let callback = move |sample: Sample| {
            let k = sample.key_expr().as_str();
            let payload = sample.payload().to_bytes();
            let Some(item) = decode(k, &payload) else {
                feed.drop_one("refused");
                return;
            };
            let size = payload.len() + k.len();
            feed.offer(
                Received {
                    key: k.to_string(),
                    bytes: payload.into_owned(),
                    item,
                },
                size,
            );
        };
        sources.push(Box::new(
            session
                .declare_subscriber(key)
                .callback(callback)
                .await
                .map_err(BusError::zenoh("subscribe", key.as_str()))?,
        ));
    }
    Ok(Inbox {
        rx,
        bytes,
        _source: Box::new(sources),
    })
}

/// A queryable on `key` whose queries go to an inbox of `bounds`.
pub async fn queryable(
    session: &Session,
    name: &'static str,
    key: &str,
    bounds: Bounds,
    counters: &Counters,
) -> Result<Inbox<Query>, EdgeError> {
    let (feed, rx, bytes) = channel(name, bounds, counters);
    let q = session
        .declare_queryable(key)
        .callback(move |query: Query| {
            let size = query.key_expr().as_str().len() + query.parameters().as_str().len();
            feed.offer(query, size);
        })
        .await
        .map_err(BusError::zenoh("queryable", key))?;
    Ok(Inbox {
        rx,
        bytes,
        _source: Box::new(q),
    })
}

/// Bounds of a [`TokenInbox`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenBounds {
    /// Token keys of one worker id waiting at most: more are shed (that id's only).
    pub per_worker: usize,
    /// Worker ids with tokens waiting at most: a new id beyond is shed.
    pub workers: usize,
}

/// The latest state (put or delete) of each worker token key not yet taken, grouped by worker
/// id, so a token that comes and goes costs one entry however often it flips.
#[derive(Default)]
struct Board {
    pending: std::collections::BTreeMap<String, std::collections::BTreeMap<String, SampleKind>>,
    /// The id the next [`Board::pop`] starts from (ids take turns).
    cursor: String,
}

impl Board {
    /// Takes the state of one token key, the worker ids in turn.
    fn pop(&mut self) -> Option<Msg> {
        let id = self
            .pending
            .range::<String, _>((
                std::ops::Bound::Excluded(&self.cursor),
                std::ops::Bound::Unbounded,
            ))
            .next()
            .or_else(|| self.pending.iter().next())
            .map(|(id, _)| id.clone())?;
        let keys = self.pending.get_mut(&id)?;
        let (key, kind) = keys.pop_first()?;
        if keys.is_empty() {
            self.pending.remove(&id);
        }
        self.cursor = id;
        Some(Msg {
            key,
            bytes: Vec::new(),
            kind,
        })
    }
}

/// The worker liveliness tokens of a cell, as the latest state of each token key (a
/// [`Board`]): unlike a queue, a flood of tokens of one worker id (declared and dropped again
/// and again, or under ever new capacities) fills only that id's share, and never sheds
/// another worker's token (a shed token was a worker camera-edge never saw, or never saw go).
pub struct TokenInbox {
    board: Arc<std::sync::Mutex<Board>>,
    ready: Arc<tokio::sync::Notify>,
    _source: Box<dyn std::any::Any + Send + Sync>,
}

impl TokenInbox {
    /// The next token change (never `None`: the subscription lives as long as the inbox).
    pub async fn recv(&mut self) -> Option<Msg> {
        loop {
            let next = self
                .board
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .pop();
            if next.is_some() {
                return next;
            }
            self.ready.notified().await;
        }
    }
}

/// A liveliness subscription (with history) to the worker tokens on `key` into a
/// [`TokenInbox`] of `bounds`; keys that do not parse as a worker token are refused.
pub async fn subscribe_tokens(
    session: &Session,
    name: &'static str,
    key: &str,
    bounds: TokenBounds,
    counters: &Counters,
) -> Result<TokenInbox, EdgeError> {
    let board = Arc::new(std::sync::Mutex::new(Board::default()));
    let ready = Arc::new(tokio::sync::Notify::new());
    let shedding = Shedding::new(counters);
    let drop_one = move |why: &str| {
        if let Some(shed) = shedding.count() {
            warn!(
                inbox = name,
                shed,
                per_worker = bounds.per_worker,
                workers = bounds.workers,
                "worker token change shed: {why}"
            );
        }
    };
    let (b, r) = (board.clone(), ready.clone());
    let subscriber = session
        .liveliness()
        .declare_subscriber(key)
        .history(true)
        .callback(move |sample: Sample| {
            let k = sample.key_expr().as_str();
            let Ok(urs_protocol::Key::Worker { worker, .. }) = urs_protocol::Key::parse(k) else {
                drop_one("not a worker token key");
                return;
            };
            let mut board = b.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            let known = board.pending.contains_key(&worker);
            if !known && board.pending.len() >= bounds.workers {
                drop(board);
                drop_one("too many worker ids waiting");
                return;
            }
            let keys = board.pending.entry(worker).or_default();
            if !keys.contains_key(k) && keys.len() >= bounds.per_worker {
                drop(board);
                drop_one("too many token keys of one worker waiting");
                return;
            }
            keys.insert(k.to_string(), sample.kind());
            drop(board);
            r.notify_one();
        })
        .await
        .map_err(BusError::zenoh("liveliness subscribe", key))?;
    Ok(TokenInbox {
        board,
        ready,
        _source: Box::new(subscriber),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_board_keeps_the_latest_state_per_key_and_ids_take_turns() {
        let mut b = Board::default();
        let mut put = |id: &str, key: &str, kind| {
            b.pending
                .entry(id.to_string())
                .or_default()
                .insert(key.to_string(), kind);
        };
        for c in 0..5 {
            put("w2", &format!("w2/{c}"), SampleKind::Put);
            put("w2", &format!("w2/{c}"), SampleKind::Delete);
        }
        put("w1", "w1/4", SampleKind::Put);
        let order: Vec<(String, SampleKind)> = std::iter::from_fn(|| b.pop())
            .map(|m| (m.key, m.kind))
            .collect();
        assert_eq!(order.len(), 6, "one entry per key");
        assert_eq!(order[0], ("w1/4".to_string(), SampleKind::Put));
        assert!(order[1..].iter().all(|(_, k)| *k == SampleKind::Delete));
    }
}
