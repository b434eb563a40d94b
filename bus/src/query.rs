//! Asking the cell for what a node missed: one bounded remote query, its replies decoded and
//! checked by [`urs_protocol::decode_keyed`]. The one query of every node (consensus's state
//! query, the arm-bridge's recovery, camera-edge's end-of-session questions).

use std::time::Duration;

use tracing::{debug, warn};
use urs_core::Counters;
use urs_protocol::{decode_keyed, Inbound, Key, MessageKind};
use zenoh::query::{ConsolidationMode, QueryTarget};
use zenoh::sample::Locality;
use zenoh::Session;

/// Counter names of [`query_remote`].
pub mod counters {
    /// Queries sent.
    pub const QUERIES: &str = "remote_queries";
    /// Replies decoded, checked and returned.
    pub const REPLIES: &str = "remote_query_replies";
    /// Replies that did not decode or whose key and body disagree (skipped).
    pub const BAD_REPLIES: &str = "remote_query_bad_replies";
    /// Replies over a query's count or byte bound (skipped).
    pub const DROPPED: &str = "remote_query_dropped";
    /// Error replies, and queries Zenoh refused.
    pub const ERRORS: &str = "remote_query_errors";
}

/// The bounds of one query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueryBounds {
    /// How long the query waits for its replies.
    pub timeout: Duration,
    /// Replies taken at most; the rest are skipped and counted.
    pub max_replies: usize,
    /// Payload bytes taken at most, all replies together; the rest are skipped and counted.
    pub max_bytes: usize,
    /// Ask only the other nodes (never this node's own queryables).
    pub remote_only: bool,
}

impl Default for QueryBounds {
    /// 2 s, 4096 replies, 64 MiB, remote only.
    fn default() -> Self {
        Self {
            timeout: Duration::from_secs(2),
            max_replies: 4096,
            max_bytes: 64 << 20,
            remote_only: true,
        }
    }
}

/// What one query brought back.
#[derive(Debug, Default)]
pub struct QueryReplies {
    /// The decoded, checked replies of the kinds asked for, in arrival order.
    pub replies: Vec<(Key, Inbound)>,
    /// Replies that did not decode or disagreed with their key.
    pub bad: usize,
    /// Replies skipped over the bounds.
    pub dropped: usize,
    /// Error replies (and 1 when Zenoh refused the query itself).
    pub errors: usize,
}

/// Queries `selector` (target all, no consolidation), waits at most `bounds.timeout`, and returns
/// the replies whose key names one of `kinds` (every kind when `kinds` is empty) decoded by
/// [`decode_keyed`]; a reply of another kind is skipped before it is decoded. Bad replies,
/// replies over the bounds and error replies are counted in `counters` ([`counters`]) and skipped:
/// a hostile replier costs at most the bounds, and never hides the good replies before it.
pub async fn query_remote(
    session: &Session,
    selector: &str,
    kinds: &[MessageKind],
    bounds: QueryBounds,
    counters: &Counters,
) -> QueryReplies {
    counters.incr(counters::QUERIES);
    let mut out = QueryReplies::default();
    let get = session
        .get(selector)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(bounds.timeout);
    let get = if bounds.remote_only {
        get.allowed_destination(Locality::Remote)
    } else {
        get
    };
    let replies = match get.await {
        Ok(r) => r,
        Err(e) => {
            counters.incr(counters::ERRORS);
            out.errors += 1;
            warn!("query {selector}: {e}");
            return out;
        }
    };
    let (mut taken, mut bytes) = (0usize, 0usize);
    while let Ok(reply) = replies.recv_async().await {
        let sample = match reply.result() {
            Ok(s) => s,
            Err(e) => {
                counters.incr(counters::ERRORS);
                out.errors += 1;
                debug!("query {selector}: an error reply: {e:?}");
                continue;
            }
        };
        let key = sample.key_expr().as_str();
        if !kinds.is_empty() {
            let kind = Key::parse(key).ok().and_then(|k| k.message_kind());
            if !kind.is_some_and(|k| kinds.contains(&k)) {
                continue;
            }
        }
        let len = sample.payload().len();
        if taken >= bounds.max_replies || bytes.saturating_add(len) > bounds.max_bytes {
            counters.incr(counters::DROPPED);
            out.dropped += 1;
            continue;
        }
        taken += 1;
        bytes += len;
        match decode_keyed(key, &sample.payload().to_bytes()) {
            Ok(decoded) => {
                counters.incr(counters::REPLIES);
                out.replies.push(decoded);
            }
            Err(e) => {
                counters.incr(counters::BAD_REPLIES);
                out.bad += 1;
                warn!("query {selector}: a bad reply: {e}");
            }
        }
    }
    if out.dropped > 0 {
        warn!(
            selector,
            dropped = out.dropped,
            "query replies over the bounds were skipped"
        );
    }
    out
}
