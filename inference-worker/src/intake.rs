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

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::{mpsc, Notify};
use tracing::warn;
use urs_bus::Counters;
use urs_protocol::{decode_keyed, Frame, Inbound, InboundError, Key, SessionManifest};

use crate::counters;
use crate::lookup::Lookups;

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

/// How a frame stands against the manifests the worker has heard (see [`Manifests`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Standing {
    /// A view of a session whose manifest the worker holds: served first, never shed for an
    /// unknown one.
    Known,
    /// A session whose manifest the worker has not heard (it started after it, or the manifest
    /// is still on its way): served when no known frame waits, and the first shed.
    Unknown,
    /// A view the session's manifest does not have: never queued.
    NotInManifest,
}

/// The views of the sessions whose manifests the worker heard: the last [`MAX_MANIFESTS`]
/// sessions, and at most [`MAX_MANIFEST_OBJECTS`] objects over all of them (8 bytes each, so
/// about 2 MiB whatever the manifests declare), the oldest sessions forgotten first. The first
/// manifest of a session is the one kept, as every node keeps it.
#[derive(Clone, Default)]
pub(crate) struct Manifests {
    inner: Arc<Mutex<ManifestTable>>,
}

/// Sessions whose manifests a worker keeps.
pub(crate) const MAX_MANIFESTS: usize = 1024;

/// Objects a worker keeps over all the manifests it keeps (64 sessions of the largest manifest,
/// [`urs_protocol::limits::MAX_OBJECTS`] objects).
pub(crate) const MAX_MANIFEST_OBJECTS: usize = 64 * urs_protocol::limits::MAX_OBJECTS;

#[derive(Default)]
struct ManifestTable {
    /// Per session: (object id, views), sorted by id.
    views: HashMap<String, Vec<(u32, u32)>>,
    order: VecDeque<String>,
    objects: usize,
}

impl ManifestTable {
    fn forget_oldest(&mut self) -> bool {
        let Some(old) = self.order.pop_front() else {
            return false;
        };
        if let Some(v) = self.views.remove(&old) {
            self.objects -= v.len();
        }
        true
    }
}

impl Manifests {
    /// Keeps a manifest's views (a second manifest of a session changes nothing).
    pub(crate) fn insert(&self, manifest: &SessionManifest) {
        let Ok(mut t) = self.inner.lock() else { return };
        if t.views.contains_key(&manifest.session) {
            return;
        }
        let mut views: Vec<(u32, u32)> = manifest.objects.iter().map(|o| (o.id, o.views)).collect();
        views.sort_unstable();
        views.dedup_by_key(|(id, _)| *id);
        while t.order.len() >= MAX_MANIFESTS
            || (t.objects > 0 && t.objects + views.len() > MAX_MANIFEST_OBJECTS)
        {
            if !t.forget_oldest() {
                break;
            }
        }
        t.objects += views.len();
        t.views.insert(manifest.session.clone(), views);
        t.order.push_back(manifest.session.clone());
    }

    /// How `frame` stands against the manifests heard.
    pub(crate) fn standing(&self, frame: &Frame) -> Standing {
        let Ok(t) = self.inner.lock() else {
            return Standing::Unknown;
        };
        let Some(objects) = t.views.get(&frame.session) else {
            return Standing::Unknown;
        };
        match objects.binary_search_by_key(&frame.object, |(id, _)| *id) {
            Ok(i) if frame.view < objects[i].1 => Standing::Known,
            _ => Standing::NotInManifest,
        }
    }
}

/// The frames waiting for the network: known sessions' first, then unknown ones', each in
/// arrival order; one per frame key (a copy sent again while one waits adds nothing).
#[derive(Default)]
struct Waiting {
    known: VecDeque<Job>,
    unknown: VecDeque<Job>,
    keys: HashSet<Key>,
    bytes: usize,
}

impl Waiting {
    fn len(&self) -> usize {
        self.known.len() + self.unknown.len()
    }

    fn pop(&mut self) -> Option<Job> {
        let job = self
            .known
            .pop_front()
            .or_else(|| self.unknown.pop_front())?;
        self.forget(&job);
        Some(job)
    }

    fn forget(&mut self, job: &Job) {
        self.keys.remove(&job.key);
        self.bytes -= job.bytes;
    }
}

/// The frame queue's sender side: bounded in count and bytes, known sessions' frames first.
#[derive(Clone)]
pub(crate) struct FrameQueue {
    waiting: Arc<Mutex<Waiting>>,
    ready: Arc<Notify>,
    max_frames: usize,
    max_bytes: usize,
    manifests: Manifests,
    lookups: Lookups,
    shed: Arc<AtomicU64>,
    counters: Counters,
}

impl FrameQueue {
    /// A frame queue of at most `max_frames` frames and `max_bytes` bytes, ranking frames by
    /// `manifests`, and its receiver. The sessions of frames no manifest ranks go to `lookups`.
    pub(crate) fn new(
        max_frames: usize,
        max_bytes: usize,
        manifests: Manifests,
        lookups: Lookups,
        counters: Counters,
    ) -> (Self, FrameReceiver) {
        let waiting = Arc::new(Mutex::new(Waiting::default()));
        let ready = Arc::new(Notify::new());
        (
            FrameQueue {
                waiting: waiting.clone(),
                ready: ready.clone(),
                max_frames: max_frames.max(1),
                max_bytes,
                manifests,
                lookups,
                shed: Arc::new(AtomicU64::new(0)),
                counters,
            },
            FrameReceiver { waiting, ready },
        )
    }

    /// Queues a frame. When the queue is full (in count or bytes) a known session's frame takes
    /// the place of the newest unknown ones; otherwise the frame is shed. Every frame left out
    /// is counted and logged (the first time, then every 1000th).
    pub(crate) fn offer(&self, job: Job) {
        let standing = self.manifests.standing(&job.frame);
        if standing == Standing::NotInManifest {
            self.counters.incr(counters::NOT_IN_MANIFEST);
            self.log_shed(&job.key, "a view its session's manifest does not have");
            return;
        }
        if standing == Standing::Unknown {
            // Shed or not, the frame says the worker may have missed its session's manifest.
            self.lookups.note(&job.frame.session, &self.counters);
        }
        let Ok(mut w) = self.waiting.lock() else {
            return;
        };
        if w.keys.contains(&job.key) {
            self.counters.incr(counters::DUPLICATE);
            return;
        }
        let full = |w: &Waiting| {
            w.len() >= self.max_frames || (w.len() > 0 && w.bytes + job.bytes > self.max_bytes)
        };
        while full(&w) {
            if standing == Standing::Known {
                if let Some(old) = w.unknown.pop_back() {
                    w.forget(&old);
                    self.counters.incr(counters::FRAMES_SHED);
                    self.log_shed(&old.key, "frame queue full, for a known session's frame");
                    continue;
                }
            }
            drop(w);
            self.counters.incr(counters::FRAMES_SHED);
            self.log_shed(&job.key, "frame queue full");
            return;
        }
        w.bytes += job.bytes;
        w.keys.insert(job.key.clone());
        match standing {
            Standing::Known => w.known.push_back(job),
            _ => w.unknown.push_back(job),
        }
        drop(w);
        self.ready.notify_one();
    }

    /// Ranks the waiting frames of `session` (whose manifest was just learnt) again: its views
    /// move ahead of the unknown frames, in their order, and views the manifest lacks leave the
    /// queue (counted as [`counters::NOT_IN_MANIFEST`]); how many moved.
    pub(crate) fn promote(&self, session: &str) -> usize {
        let Ok(mut w) = self.waiting.lock() else {
            return 0;
        };
        let (theirs, others): (VecDeque<Job>, VecDeque<Job>) = std::mem::take(&mut w.unknown)
            .into_iter()
            .partition(|j| j.frame.session == session);
        w.unknown = others;
        let mut moved = 0;
        for job in theirs {
            if self.manifests.standing(&job.frame) == Standing::Known {
                w.known.push_back(job);
                moved += 1;
            } else {
                w.forget(&job);
                self.counters.incr(counters::NOT_IN_MANIFEST);
            }
        }
        moved
    }

    fn log_shed(&self, key: &Key, why: &str) {
        let n = self.shed.fetch_add(1, Ordering::Relaxed);
        if n.is_multiple_of(1000) {
            warn!(
                left_out = n + 1,
                max_frames = self.max_frames,
                max_bytes = self.max_bytes,
                "shedding {key}: {why} (camera-edge sends a frame again when no answer comes)"
            );
        }
    }
}

/// The frame queue's receiver side (one receiver).
pub(crate) struct FrameReceiver {
    waiting: Arc<Mutex<Waiting>>,
    ready: Arc<Notify>,
}

impl FrameReceiver {
    /// The next frame: a known session's first.
    pub(crate) async fn recv(&mut self) -> Job {
        loop {
            if let Some(job) = self.try_recv() {
                return job;
            }
            // A notification sent while nothing waited is kept for this call.
            self.ready.notified().await;
        }
    }

    /// A frame already waiting, if any.
    pub(crate) fn try_recv(&mut self) -> Option<Job> {
        self.waiting.lock().ok()?.pop()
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

#[cfg(test)]
mod tests {
    use super::*;
    use urs_protocol::{ClusteringSpec, ImageEncoding, ObjectSpec, Pose};

    fn manifest(session: &str, objects: u32, views: u32) -> SessionManifest {
        let object = |id| ObjectSpec {
            label: None,
            pose: Pose::default(),
            views,
            id,
        };
        SessionManifest {
            objects: (0..objects).map(object).collect(),
            clustering: ClusteringSpec::default(),
            session: session.into(),
            cell: "c".into(),
            source: "test".into(),
            created_ns: 1,
            seed: 0,
            bins: 2,
            feature_space: None,
        }
    }

    fn job(session: &str, object: u32, view: u32, bytes: usize) -> Job {
        Job {
            key: Key::Frame {
                cell: "c".into(),
                session: session.into(),
                worker: "w1".into(),
                object,
                view,
            },
            frame: Frame {
                session: session.into(),
                object,
                view,
                capture_ns: 1,
                encoding: ImageEncoding::Jpeg,
                width: 1,
                height: 1,
                data: vec![0; bytes],
                roi: None,
            },
            refetched: false,
            bytes,
        }
    }

    fn order(rx: &mut FrameReceiver) -> Vec<(String, u32, u32)> {
        std::iter::from_fn(|| rx.try_recv())
            .map(|j| (j.frame.session, j.frame.object, j.frame.view))
            .collect()
    }

    fn queue(frames: usize, bytes: usize) -> (FrameQueue, FrameReceiver, Manifests, Counters) {
        let (manifests, counters) = (Manifests::default(), Counters::default());
        let lookups = Lookups::new(Arc::new(urs_bus::ManualClock::default()));
        let (q, rx) = FrameQueue::new(frames, bytes, manifests.clone(), lookups, counters.clone());
        (q, rx, manifests, counters)
    }

    #[test]
    fn a_manifest_learnt_late_moves_its_sessions_waiting_frames_up() {
        let (q, mut rx, manifests, counters) = queue(8, 1 << 20);
        q.offer(job("u1", 0, 0, 10));
        q.offer(job("late", 0, 0, 10));
        q.offer(job("u2", 0, 0, 10));
        q.offer(job("late", 5, 0, 10));
        q.offer(job("late", 1, 0, 10));
        manifests.insert(&manifest("late", 2, 1));
        // Its views go first; a view the manifest lacks leaves the queue.
        assert_eq!(q.promote("late"), 2);
        assert_eq!(counters.get(counters::NOT_IN_MANIFEST), 1);
        assert_eq!(
            order(&mut rx),
            [("late", 0, 0), ("late", 1, 0), ("u1", 0, 0), ("u2", 0, 0)].map(|(s, o, v)| (
                s.to_string(),
                o,
                v
            ))
        );
    }

    #[test]
    fn a_known_sessions_frame_takes_the_place_of_the_newest_unknown_one() {
        let (q, mut rx, manifests, counters) = queue(3, 1 << 20);
        manifests.insert(&manifest("real", 2, 2));
        q.offer(job("u1", 0, 0, 10));
        q.offer(job("u2", 0, 0, 10));
        q.offer(job("u3", 0, 0, 10));
        q.offer(job("real", 1, 1, 10));
        q.offer(job("real", 0, 0, 10));
        // Full of known frames: an unknown one is shed on arrival.
        q.offer(job("real", 0, 1, 10));
        q.offer(job("u4", 0, 0, 10));
        assert_eq!(counters.get(counters::FRAMES_SHED), 4);
        assert_eq!(
            order(&mut rx),
            [("real", 1, 1), ("real", 0, 0), ("real", 0, 1)].map(|(s, o, v)| (s.to_string(), o, v))
        );
        // Served known first, then unknown in arrival order.
        q.offer(job("u5", 0, 0, 10));
        q.offer(job("real", 1, 0, 10));
        assert_eq!(
            order(&mut rx),
            [("real", 1, 0), ("u5", 0, 0)].map(|(s, o, v)| (s.to_string(), o, v))
        );
    }

    #[test]
    fn views_the_manifest_lacks_and_copies_of_a_waiting_frame_are_left_out() {
        let (q, mut rx, manifests, counters) = queue(8, 1 << 20);
        manifests.insert(&manifest("real", 2, 2));
        // A second manifest of the session changes nothing.
        manifests.insert(&manifest("real", 9, 9));
        q.offer(job("real", 2, 0, 10));
        q.offer(job("real", 0, 2, 10));
        q.offer(job("real", 5, 5, 10));
        assert_eq!(counters.get(counters::NOT_IN_MANIFEST), 3);
        q.offer(job("real", 0, 0, 10));
        q.offer(job("real", 0, 0, 10));
        assert_eq!(counters.get(counters::DUPLICATE), 1);
        assert_eq!(order(&mut rx).len(), 1);
        // Once served, the same key is taken again (camera-edge's re-dispatch).
        q.offer(job("real", 0, 0, 10));
        assert_eq!(order(&mut rx).len(), 1);
    }

    #[test]
    fn the_byte_bound_holds_and_a_known_frame_makes_room_in_bytes() {
        let (q, mut rx, manifests, counters) = queue(100, 100);
        manifests.insert(&manifest("real", 4, 1));
        q.offer(job("u1", 0, 0, 40));
        q.offer(job("u2", 0, 0, 40));
        q.offer(job("u3", 0, 0, 40));
        assert_eq!(counters.get(counters::FRAMES_SHED), 1, "over 100 bytes");
        q.offer(job("real", 0, 0, 60));
        assert_eq!(counters.get(counters::FRAMES_SHED), 2);
        assert_eq!(
            order(&mut rx),
            [("real", 0, 0), ("u1", 0, 0)].map(|(s, o, v)| (s.to_string(), o, v))
        );
        // An oversized frame alone is taken (the byte bound counts what waits).
        q.offer(job("real", 1, 0, 500));
        assert_eq!(order(&mut rx).len(), 1);
    }

    #[test]
    fn the_manifests_kept_are_bounded_in_objects_too() {
        let m = Manifests::default();
        let largest = urs_protocol::limits::MAX_OBJECTS as u32;
        for i in 0..70 {
            m.insert(&manifest(&format!("big{i}"), largest, 1));
        }
        let t = m.inner.lock().unwrap();
        assert_eq!(t.views.len(), 64);
        assert_eq!(t.objects, MAX_MANIFEST_OBJECTS);
        assert!(!t.views.contains_key("big5") && t.views.contains_key("big6"));
    }

    #[test]
    fn the_manifests_kept_are_bounded() {
        let m = Manifests::default();
        for i in 0..MAX_MANIFESTS + 10 {
            m.insert(&manifest(&format!("s{i}"), 1, 1));
        }
        let first = job("s0", 0, 0, 1);
        let last = job(&format!("s{}", MAX_MANIFESTS + 9), 0, 0, 1);
        assert_eq!(m.standing(&first.frame), Standing::Unknown);
        assert_eq!(m.standing(&last.frame), Standing::Known);
        assert_eq!(m.inner.lock().unwrap().views.len(), MAX_MANIFESTS);
    }

    #[tokio::test]
    async fn recv_waits_for_a_frame() {
        let (q, mut rx, _, _) = queue(4, 1 << 20);
        let waiter = tokio::spawn(async move { rx.recv().await.frame.session });
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        q.offer(job("u1", 0, 0, 1));
        let got = tokio::time::timeout(std::time::Duration::from_secs(2), waiter)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(got, "u1");
    }
}
