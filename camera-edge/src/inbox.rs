//! Bounded inboxes: what camera-edge's subscriptions and queryable receive, held in queues bounded
//! in count and in bytes.
//!
//! Each subscription is a callback on Zenoh's receive path that never blocks: a sample that fails
//! the inbox's cheap check (its key, its size: no decoding) is dropped at once, and one that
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

/// The sending side of an inbox (lives in the Zenoh callback).
struct Feed<T> {
    name: &'static str,
    tx: mpsc::Sender<(T, usize)>,
    bytes: Arc<AtomicUsize>,
    max_bytes: usize,
    shed: AtomicU64,
    counters: Counters,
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
        self.counters.incr(counters::SHED);
        let n = self.shed.fetch_add(1, Ordering::Relaxed);
        if n.is_multiple_of(1000) {
            warn!(
                inbox = self.name,
                shed = n + 1,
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
            shed: AtomicU64::new(0),
            counters: counters.clone(),
        },
        rx,
        bytes,
    )
}

fn msg_of(sample: &Sample) -> Msg {
    Msg {
        key: sample.key_expr().as_str().to_string(),
        bytes: sample.payload().to_bytes().to_vec(),
        kind: sample.kind(),
    }
}

/// Subscriptions to `keys` (`liveliness`: to their tokens, with their history) into one inbox
/// of `bounds`; `accept(key, payload_len)` is the cheap check a sample passes before it is
/// queued.
pub async fn subscribe(
    session: &Session,
    name: &'static str,
    keys: &[String],
    liveliness: bool,
    bounds: Bounds,
    counters: &Counters,
    accept: impl Fn(&str, usize) -> bool + Send + Sync + 'static,
) -> Result<Inbox<Msg>, EdgeError> {
    let (feed, rx, bytes) = channel(name, bounds, counters);
    let feed = Arc::new(feed);
    let accept = Arc::new(accept);
    let mut sources: Vec<Box<dyn std::any::Any + Send + Sync>> = Vec::new();
    for key in keys {
        let (feed, accept) = (feed.clone(), accept.clone());
        let callback = move |sample: Sample| {
            let k = sample.key_expr().as_str();
            let len = sample.payload().len();
            if !accept(k, len) {
                feed.drop_one("refused");
                return;
            }
            let size = len + k.len();
            feed.offer(msg_of(&sample), size);
        };
        if liveliness {
            sources.push(Box::new(
                session
                    .liveliness()
                    .declare_subscriber(key)
                    .history(true)
                    .callback(callback)
                    .await
                    .map_err(BusError::zenoh("liveliness subscribe", key.as_str()))?,
            ));
        } else {
            sources.push(Box::new(
                session
                    .declare_subscriber(key)
                    .callback(callback)
                    .await
                    .map_err(BusError::zenoh("subscribe", key.as_str()))?,
            ));
        }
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
