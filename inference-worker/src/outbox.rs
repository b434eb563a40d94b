//! What the worker sends besides its features: every publish under the bus's retry policy,
//! rejections, and the re-fetch of a damaged frame.

use std::time::Duration;

use tracing::{error, info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{publish_with_retry, Counters};
use urs_protocol::{decode_keyed, Frame, FrameRejected, Inbound, InboundError, Key};

use crate::counters;

/// What the worker sends besides its features' computation: publishes, rejections, re-fetches.
#[derive(Clone)]
pub(crate) struct Outbox {
    pub(crate) session: Session,
    pub(crate) worker: String,
    pub(crate) counters: Counters,
    pub(crate) refetch_timeout: Duration,
}

impl Outbox {
    /// Publishes with the bus's retry policy; a message lost after every retry is logged (and
    /// counted by the bus) and the worker goes on with the next frame: camera-edge re-dispatches
    /// what is never answered.
    pub(crate) async fn publish<M: urs_protocol::Message>(&self, key: &Key, message: &M) -> bool {
        match publish_with_retry(&self.session, key, message, &self.counters).await {
            Ok(()) => true,
            Err(e) => {
                error!("lost {key} after every retry: {e}");
                false
            }
        }
    }

    /// Asks camera-edge once for `key`'s frame again (it keeps the frames of a running session);
    /// `None` when refetching is off, nobody answers in time, or the answer is no usable frame.
    pub(crate) async fn refetch(&self, key: &Key) -> Option<Frame> {
        if self.refetch_timeout.is_zero() {
            return None;
        }
        let selector = key.to_string();
        let frame = first_reply(
            &self.session,
            &selector,
            self.refetch_timeout,
            |reply| match reply {
                Ok((_, Inbound::Frame(frame))) => Some(frame),
                Ok(_) => {
                    warn!("{selector}: the answer is not a frame");
                    None
                }
                Err(e) => {
                    warn!("{selector}: the frame sent again is unusable too: {e}");
                    None
                }
            },
        )
        .await;
        match frame {
            Some(frame) => {
                self.counters.incr(counters::REFETCHED);
                info!("{selector}: got the frame again from camera-edge");
                Some(frame)
            }
            None => {
                warn!("{selector}: nobody sent the frame again");
                None
            }
        }
    }

    /// Tells camera-edge and consensus that a frame cannot be used, so it is neither retried
    /// forever nor waited for.
    pub(crate) async fn reject(&self, frame_key: &Key, reason: String) {
        let Key::Frame {
            cell,
            session: sid,
            object,
            view,
            ..
        } = frame_key
        else {
            return;
        };
        let msg = FrameRejected {
            session: sid.clone(),
            object: *object,
            view: *view,
            worker: self.worker.to_string(),
            reason: urs_protocol::limits::clip_text(reason),
        };
        let key = Key::FrameRejected {
            cell: cell.clone(),
            session: sid.clone(),
            worker: Some(msg.worker.clone()),
            object: *object,
            view: *view,
        };
        self.publish(&key, &msg).await;
    }
}

/// Asks `selector` once (a `get`, waiting at most `timeout`) and gives the first reply `take`
/// accepts; each reply is decoded against the selector itself (its key and its body must agree,
/// [`decode_keyed`]) before `take` sees it. `None` when the get fails or nothing is accepted in
/// time. The worker's re-fetches and manifest lookups ask this way.
pub(crate) async fn first_reply<T>(
    session: &Session,
    selector: &str,
    timeout: Duration,
    mut take: impl FnMut(Result<(Key, Inbound), InboundError>) -> Option<T>,
) -> Option<T> {
    let replies = match session.get(selector).timeout(timeout).await {
        Ok(r) => r,
        Err(e) => {
            warn!("asking for {selector}: {e}");
            return None;
        }
    };
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else {
            continue;
        };
        if let Some(t) = take(decode_keyed(selector, &sample.payload().to_bytes())) {
            return Some(t);
        }
    }
    None
}
