//! Publishing: back-pressure instead of drops, and one retry policy for every node.

use std::time::Duration;

use tracing::warn;
use urs_core::Counters;
use urs_protocol::{encode, Key, Message};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Session;

use crate::BusError;

/// Publishes a message on its key (Zenoh links are reliable by default) with back-pressure instead of drops (Zenoh's
/// default congestion control drops under load, which loses frames and end markers).
pub async fn publish<M: Message>(
    session: &Session,
    key: &Key,
    message: &M,
) -> Result<(), BusError> {
    let bytes = encode(message)?;
    publish_bytes(session, &key.to_string(), bytes).await
}

/// Publishes already-encoded bytes (replay, forwarding) with the same guarantees as [`publish`].
pub async fn publish_bytes(session: &Session, key: &str, bytes: Vec<u8>) -> Result<(), BusError> {
    session
        .put(key, bytes)
        .congestion_control(CongestionControl::Block)
        .priority(Priority::Data)
        .await
        .map_err(|source| BusError::Zenoh {
            op: "put",
            key: key.to_string(),
            source,
        })
}

/// How a node retries a publish that Zenoh refused (a session closing, a link being rebuilt): the
/// one policy of every node. Encoding errors are not retried (the message is wrong, not the bus).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetryPolicy {
    /// Attempts in all, the first included.
    pub attempts: u32,
    /// Wait before the second attempt; doubled after each failure.
    pub first_backoff: Duration,
    /// Longest wait between two attempts.
    pub max_backoff: Duration,
}

impl Default for RetryPolicy {
    /// 6 attempts over ~3 s (50, 100, 200, 400, 800 ms... capped at 1 s).
    fn default() -> Self {
        Self {
            attempts: 6,
            first_backoff: Duration::from_millis(50),
            max_backoff: Duration::from_secs(1),
        }
    }
}

/// Counter names of the publish policy, the same in every node.
pub mod counters {
    /// Publishes that failed once and were tried again.
    pub const PUBLISH_RETRIES: &str = "publish_retries";
    /// Publishes given up after every attempt failed (the caller logs what was lost).
    pub const PUBLISH_FAILURES: &str = "publish_failures";
}

/// Publishes `message` on `key` like [`publish`], retrying with exponential backoff under the
/// default [`RetryPolicy`]; every retry and a final failure are counted in `counters`. The caller
/// decides what a final failure means for its work (the node itself goes on).
pub async fn publish_with_retry<M: Message>(
    session: &Session,
    key: &Key,
    message: &M,
    counters: &Counters,
) -> Result<(), BusError> {
    let bytes = encode(message)?;
    publish_bytes_with_retry(
        session,
        &key.to_string(),
        bytes,
        counters,
        RetryPolicy::default(),
    )
    .await
}

/// [`publish_with_retry`] for bytes already encoded, under an explicit policy.
pub async fn publish_bytes_with_retry(
    session: &Session,
    key: &str,
    bytes: Vec<u8>,
    counters: &Counters,
    policy: RetryPolicy,
) -> Result<(), BusError> {
    let mut backoff = policy.first_backoff;
    let mut attempt = 1;
    loop {
        match publish_bytes(session, key, bytes.clone()).await {
            Ok(()) => return Ok(()),
            Err(e) if attempt >= policy.attempts.max(1) => {
                counters.incr(counters::PUBLISH_FAILURES);
                warn!(key, attempts = attempt, "publish given up: {e}");
                return Err(e);
            }
            Err(e) => {
                counters.incr(counters::PUBLISH_RETRIES);
                warn!(key, attempt, "publish failed, retrying in {backoff:?}: {e}");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(policy.max_backoff);
                attempt += 1;
            }
        }
    }
}
