//! The re-fetch task: asks camera-edge again for the frames that arrived damaged, off the frame
//! path ([`crate::intake`]), one at a time, at most [`REFETCH_BURST`] at once and
//! [`REFETCH_PER_SEC`] per second per session (a token bucket per session, on the worker's
//! monotonic clock). A re-fetch over the rate is dropped (counted: camera-edge dispatches the
//! frame again when its acknowledgement does not come), so garbage on one session's keys can
//! neither grow a queue nor take the re-fetches of another session.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tracing::warn;
use urs_bus::{Clock, Counters};

use crate::counters;
use crate::intake::{Damaged, FrameQueue, Job};
use crate::outbox::Outbox;

/// Re-fetches one session may make at once (the bucket's size).
pub const REFETCH_BURST: f64 = 8.0;
/// Re-fetches per second one session may make once its burst is spent.
pub const REFETCH_PER_SEC: f64 = 4.0;
/// Sessions whose buckets are kept (the oldest is forgotten beyond).
const MAX_BUCKETS: usize = 64;

/// Token buckets per session.
pub(crate) struct Rate {
    buckets: BTreeMap<String, (f64, Duration)>,
}

impl Rate {
    pub(crate) fn new() -> Self {
        Rate {
            buckets: BTreeMap::new(),
        }
    }

    /// Whether `session` may make one more re-fetch at `now` (and takes its token).
    pub(crate) fn allow(&mut self, session: &str, now: Duration) -> bool {
        if !self.buckets.contains_key(session) && self.buckets.len() >= MAX_BUCKETS {
            let oldest = self
                .buckets
                .iter()
                .min_by_key(|(_, (_, t))| *t)
                .map(|(k, _)| k.clone());
            if let Some(k) = oldest {
                self.buckets.remove(&k);
            }
        }
        let (tokens, last) = self
            .buckets
            .entry(session.to_string())
            .or_insert((REFETCH_BURST, now));
        let refill = now.saturating_sub(*last).as_secs_f64() * REFETCH_PER_SEC;
        *tokens = (*tokens + refill).min(REFETCH_BURST);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// Runs until the damaged queue closes: each damaged frame is asked for again (within the rate),
/// a usable copy goes to the frame queue, and a frame that cannot be had is rejected.
pub(crate) async fn run(
    mut damaged: mpsc::Receiver<Damaged>,
    out: Outbox,
    frames: FrameQueue,
    clock: Arc<dyn Clock>,
    counters: Counters,
) {
    let mut rate = Rate::new();
    while let Some(d) = damaged.recv().await {
        let urs_protocol::Key::Frame { session, .. } = &d.key else {
            continue;
        };
        if !rate.allow(session, clock.monotonic()) {
            counters.incr(counters::REFETCH_LIMITED);
            if d.failed_data.is_some() {
                // A frame that decoded but whose image failed: a final answer, not a drop.
                counters.incr(counters::REJECTED);
                out.reject(&d.key, d.reason).await;
            }
            continue;
        }
        match out.refetch(&d.key).await {
            Some(frame)
                if d.failed_data
                    .as_ref()
                    .is_none_or(|failed| *failed != frame.data) =>
            {
                let bytes = frame.data.len();
                frames.offer(Job {
                    key: d.key,
                    frame,
                    refetched: true,
                    bytes,
                });
            }
            _ => {
                if d.failed_data.is_some() {
                    counters.incr(counters::REJECTED);
                }
                warn!("rejecting {}: {}", d.key, d.reason);
                out.reject(&d.key, d.reason).await;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_session_gets_its_burst_then_its_rate() {
        let mut rate = Rate::new();
        let t0 = Duration::from_secs(10);
        let allowed = (0..20).filter(|_| rate.allow("s1", t0)).count();
        assert_eq!(allowed, REFETCH_BURST as usize);
        // Another session is not starved by the first.
        assert!(rate.allow("s2", t0));
        // A second later: REFETCH_PER_SEC more.
        let t1 = t0 + Duration::from_secs(1);
        let allowed = (0..20).filter(|_| rate.allow("s1", t1)).count();
        assert_eq!(allowed, REFETCH_PER_SEC as usize);
        // The buckets are bounded.
        for i in 0..200 {
            rate.allow(&format!("x{i}"), t1);
        }
        assert!(rate.buckets.len() <= MAX_BUCKETS);
    }
}
