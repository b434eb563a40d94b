//! What arrives on the worker's frame key, sorted before anything waits on it.
//!
//! The frame subscription is a callback on Zenoh's receive path that never blocks: each sample is
//! decoded there (a copy of its bytes, no image decoding) and goes to one of two bounded queues.
//! Frames that decode go to the frame queue ([`Intake::frames`]), bounded in count and in bytes;
//! samples that do not (garbage, a frame damaged in transit) go to the damaged queue, which
//! holds only their keys, is small, and feeds the re-fetch task ([`crate::refetch`]). Garbage
//! therefore never takes a frame's place, and nothing it sends can hold up Zenoh's receive path:
//! the answer to a re-fetch is never queued behind it (the stall of issue 14: a 256-sample FIFO
//! that blocked the receive path while the loop waited for a re-fetch reply behind it).
//!
//! What does not fit is shed, counted ([`crate::counters::FRAMES_SHED`],
//! [`crate::counters::DAMAGED_SHED`]) and logged (the first time, then every 1000th): camera-edge
//! dispatches a frame again when its acknowledgement does not come.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

use tokio::sync::mpsc;
use tracing::warn;
use urs_bus::Counters;
use urs_protocol::{decode_keyed, Frame, Inbound, InboundError, Key};

use crate::counters;

/// A frame to embed.
pub(crate) struct Job {
    pub(crate) key: Key,
    pub(crate) frame: Frame,
    /// Already asked for again once: a second failure is final.
    pub(crate) refetched: bool,
    /// Bytes it counts against the frame queue's byte bound.
    pub(crate) bytes: usize,
}

/// A frame key whose sample could not be used, for the re-fetch task.
pub(crate) struct Damaged {
    pub(crate) key: Key,
    pub(crate) reason: String,
    /// The image data of the copy that failed to embed (`None`: the message itself did not
    /// decode): a copy sent again only helps if it differs.
    pub(crate) failed_data: Option<Vec<u8>>,
}

/// The frame queue's sender side, with its byte accounting.
#[derive(Clone)]
pub(crate) struct FrameQueue {
    tx: mpsc::Sender<Job>,
    bytes: Arc<AtomicUsize>,
    max_bytes: usize,
    shed: Arc<AtomicU64>,
    counters: Counters,
}

impl FrameQueue {
    /// A frame queue of at most `max_frames` frames and `max_bytes` bytes, and its receiver.
    pub(crate) fn new(
        max_frames: usize,
        max_bytes: usize,
        counters: Counters,
    ) -> (Self, FrameReceiver) {
        let (tx, rx) = mpsc::channel(max_frames.max(1));
        let bytes = Arc::new(AtomicUsize::new(0));
        (
            FrameQueue {
                tx,
                bytes: bytes.clone(),
                max_bytes,
                shed: Arc::new(AtomicU64::new(0)),
                counters,
            },
            FrameReceiver { rx, bytes },
        )
    }

    /// Queues a frame, or sheds it (counted, logged) when the queue is full in count or bytes.
    pub(crate) fn offer(&self, job: Job) {
        let size = job.bytes;
        let before = self.bytes.fetch_add(size, Ordering::AcqRel);
        let over = before + size > self.max_bytes && before > 0;
        let key = job.key.to_string();
        if over || self.tx.try_send(job).is_err() {
            self.bytes.fetch_sub(size, Ordering::AcqRel);
            self.counters.incr(counters::FRAMES_SHED);
            let n = self.shed.fetch_add(1, Ordering::Relaxed);
            if n.is_multiple_of(1000) {
                warn!(
                    shed = n + 1,
                    queued_bytes = before,
                    max_bytes = self.max_bytes,
                    "frame queue full: shedding {key} (camera-edge sends it again)"
                );
            }
        }
    }
}

/// The frame queue's receiver side.
pub(crate) struct FrameReceiver {
    rx: mpsc::Receiver<Job>,
    bytes: Arc<AtomicUsize>,
}

impl FrameReceiver {
    /// The next frame (`None` once every sender is gone).
    pub(crate) async fn recv(&mut self) -> Option<Job> {
        let job = self.rx.recv().await?;
        self.bytes.fetch_sub(job.bytes, Ordering::AcqRel);
        Some(job)
    }

    /// A frame already waiting, if any.
    pub(crate) fn try_recv(&mut self) -> Option<Job> {
        let job = self.rx.try_recv().ok()?;
        self.bytes.fetch_sub(job.bytes, Ordering::AcqRel);
        Some(job)
    }
}

/// The damaged queue's sender side.
#[derive(Clone)]
pub(crate) struct DamagedQueue {
    tx: mpsc::Sender<Damaged>,
    shed: Arc<AtomicU64>,
    counters: Counters,
}

impl DamagedQueue {
    /// A damaged queue of at most `max` entries (each a key, a clipped reason and, for a frame
    /// whose image failed, that image: at most `max` × the largest frame), and its receiver.
    pub(crate) fn new(max: usize, counters: Counters) -> (Self, mpsc::Receiver<Damaged>) {
        let (tx, rx) = mpsc::channel(max.max(1));
        (
            DamagedQueue {
                tx,
                shed: Arc::new(AtomicU64::new(0)),
                counters,
            },
            rx,
        )
    }

    /// Queues a damaged frame's key for the re-fetch task; false (counted, logged) when full.
    pub(crate) fn offer(&self, damaged: Damaged) -> bool {
        let key = damaged.key.to_string();
        if self.tx.try_send(damaged).is_ok() {
            return true;
        }
        self.counters.incr(counters::DAMAGED_SHED);
        let n = self.shed.fetch_add(1, Ordering::Relaxed);
        if n.is_multiple_of(1000) {
            warn!(
                shed = n + 1,
                "damaged-frame queue full: dropping {key} (camera-edge sends it again)"
            );
        }
        false
    }
}

/// Sorts one sample of the frame subscription (on Zenoh's receive path: never blocks).
pub(crate) fn on_sample(
    key_text: &str,
    payload: &[u8],
    frames: &FrameQueue,
    damaged: &DamagedQueue,
    counters: &Counters,
) {
    let reason = match decode_keyed(key_text, payload) {
        Ok((key @ Key::Frame { .. }, Inbound::Frame(frame))) => {
            frames.offer(Job {
                key,
                frame,
                refetched: false,
                bytes: payload.len(),
            });
            return;
        }
        Err(InboundError::Decode { source, .. }) => format!("malformed frame: {source}"),
        Err(e @ InboundError::Mismatch { .. }) => {
            format!("frame contents do not match its key: {e}")
        }
        _ => {
            counters.incr(counters::BAD_KEY);
            return;
        }
    };
    let Ok(key @ Key::Frame { .. }) = Key::parse(key_text) else {
        counters.incr(counters::BAD_KEY);
        return;
    };
    counters.incr(counters::MALFORMED);
    damaged.offer(Damaged {
        key,
        reason: urs_protocol::limits::clip_text(reason),
        failed_data: None,
    });
}
