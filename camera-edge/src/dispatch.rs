//! The dispatcher as a pure state machine: which worker gets which frame, acknowledgements, and
//! re-dispatch when a worker is lost or an ack does not come in time. Time comes from an injected
//! monotonic [`Clock`](urs_core::Clock), so every rule is tested in simulated time; the session loop
//! ([`crate::session`]) only feeds it the bus's events and publishes what it assigns.
//!
//! Against a peer that holds a worker's certificate (issue 14):
//! - only the session's own views can be acknowledged, and only by a worker the frame was sent
//!   to ([`Ack`]): a forged rejection for a view the manifest lacks, or from a worker that was
//!   never sent that frame, is refused and never counts;
//! - a worker's announced capacity is clamped to [`MAX_WORKER_CAPACITY`], and a worker that has
//!   not answered yet gets at most [`PROBATION_FRAMES`] frames in flight (one more per answer, up
//!   to its capacity), so a ghost token cannot draw every frame;
//! - a worker whose frames time out [`MAX_STRIKES`] times without an answer in between is taken
//!   out of dispatch (benched) and its frames go to the others. When no other is left, the
//!   benched come back on probation (slow behind a flood, or a real worker whose first frames
//!   were lost, say); while one that came back has answered no frame of the session, its
//!   timeouts are not charged as attempts (up to `max_attempts` such refunds per frame, shared
//!   with departures), so a ghost that takes frames and never answers cannot spend a frame's
//!   attempts while the real workers are away. A late answer puts a benched worker back;
//! - a worker is known by its id, and may hold several tokens (one per announced capacity, at
//!   most [`MAX_TOKENS_PER_WORKER`]): it leaves only when its last token goes, so a forged token
//!   under a real worker's id that comes and goes does not take the worker's frames away;
//! - a frame lost to a worker that leaves is not charged as an attempt (up to `max_attempts`
//!   such refunds per frame), but the worker is charged a strike; strikes and the bench outlive
//!   a worker's departure ([`MAX_WORKERS`] gone workers remembered), so a token that comes and
//!   goes cannot wash them away, and a benched worker that comes back stays out until it
//!   answers;
//! - a worker that answers in another feature space than the session's (another model or
//!   recipe: misconfigured, or a peer holding a worker's certificate) is taken out of the
//!   session's dispatch for good ([`Dispatcher::wrong_space`]): the view stays open and goes to
//!   another worker, its other frames go back uncharged, and its tokens are refused.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::Duration;

use urs_core::SharedClock;
use urs_protocol::ViewRef;

/// The dispatcher's limits (from [`crate::CameraConfig`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DispatchLimits {
    /// A frame not acknowledged after this long goes to another worker.
    pub ack_timeout: Duration,
    /// Dispatches of one frame before the session gives up on it.
    pub max_attempts: u32,
    /// Give up when no worker is alive for this long.
    pub worker_wait: Duration,
}

/// The largest capacity a worker's liveliness token may announce; more is clamped to it.
pub const MAX_WORKER_CAPACITY: u32 = urs_protocol::limits::MAX_WORKER_CAPACITY;

/// Frames in flight to a worker that has not answered any yet.
pub const PROBATION_FRAMES: u32 = 4;

/// Timed-out frames without an answer in between after which a worker is taken out of dispatch.
pub const MAX_STRIKES: u32 = 2;

/// The longest wait for a frame's answer, in ack timeouts: each dispatch of a frame waits twice
/// as long as the one before (1x, 2x, 4x, 4x, ...), so a congested or briefly cut-off cell is
/// not given up on after `max_attempts` short waits, while a first loss is still retried after
/// one ack timeout.
pub const MAX_BACKOFF: u32 = 4;

/// How long the `attempt`th dispatch of a frame waits for its answer.
pub fn ack_wait(ack_timeout: Duration, attempt: u32) -> Duration {
    let factor = 1u32
        .checked_shl(attempt.saturating_sub(1))
        .unwrap_or(MAX_BACKOFF)
        .min(MAX_BACKOFF);
    ack_timeout.saturating_mul(factor)
}

/// What to do with a worker's request for a frame again ([`Dispatcher::resend`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resend {
    /// Send it.
    Send,
    /// Refused: not a view of the session.
    Unknown,
    /// Refused: the worker has had it again `max_attempts` times.
    Enough,
}

/// Workers (live and benched) the dispatcher keeps at most; more tokens are refused.
pub const MAX_WORKERS: usize = 256;

/// Liveliness tokens (distinct announced capacities) one worker id may hold at once; more are
/// refused.
pub const MAX_TOKENS_PER_WORKER: usize = 16;

/// What an acknowledgement did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ack {
    /// The frame is done now.
    Accepted,
    /// It already was (a duplicate, e.g. after a re-dispatch).
    Duplicate,
    /// The view is not one of the session's: refused.
    UnknownView,
    /// The frame was never sent to the worker that answers: refused.
    NotSent,
}

/// Why the dispatcher gave up on a session.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DispatchError {
    /// A frame went out `attempts` times and was never acknowledged.
    #[error("frame {}/{} was dispatched {attempts} times without an answer", .view.object, .view.view)]
    GaveUp {
        /// The frame.
        view: ViewRef,
        /// Dispatches made.
        attempts: u32,
    },
    /// No worker was alive for longer than the limit.
    #[error(
        "no inference worker alive for {} ms ({done} of {total} frames done){}",
        .waited.as_millis(),
        excluded_note(*.excluded)
    )]
    NoWorker {
        /// How long no worker was seen.
        waited: Duration,
        /// Frames acknowledged.
        done: usize,
        /// Frames of the session.
        total: usize,
        /// Workers taken out for answering in another feature space.
        excluded: usize,
    },
}

fn excluded_note(excluded: usize) -> String {
    if excluded == 0 {
        String::new()
    } else {
        format!("; {excluded} worker(s) taken out for answering in another feature space")
    }
}

/// One frame to publish now, to one worker.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Assignment {
    /// The frame.
    pub view: ViewRef,
    /// The worker it goes to.
    pub worker: String,
    /// Its dispatches so far, this one included (more than 1: a re-dispatch).
    pub attempt: u32,
}

/// A frame that was not acknowledged in time and goes back to the queue.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Late {
    /// The frame.
    pub view: ViewRef,
    /// The worker that did not answer.
    pub worker: String,
    /// Its dispatches so far.
    pub attempt: u32,
    /// The worker was taken out of dispatch by this timeout ([`MAX_STRIKES`]).
    pub benched: bool,
}

#[derive(Debug)]
struct WorkerSlot {
    capacity: u32,
    in_flight: BTreeSet<ViewRef>,
    /// Frames it answered.
    answered: u32,
    /// Timed-out frames (and departures with frames in flight) since its last answer.
    strikes: u32,
    /// The capacities its live tokens announce (raw, as announced).
    tokens: BTreeSet<u32>,
}

impl WorkerSlot {
    fn new(capacity: u32) -> Self {
        WorkerSlot {
            capacity: capacity.clamp(1, MAX_WORKER_CAPACITY),
            in_flight: BTreeSet::new(),
            answered: 0,
            strikes: 0,
            tokens: BTreeSet::from([capacity]),
        }
    }

    /// Frames it may have in flight now: its capacity, less while it is on probation.
    fn room(&self) -> u32 {
        self.capacity
            .min(PROBATION_FRAMES.saturating_add(self.answered))
    }
}

/// A worker out of dispatch: its capacity kept, for a late answer to restore it, and its live
/// tokens (none: it is gone, remembered so that its return does not clear the bench).
#[derive(Debug)]
struct Benched {
    capacity: u32,
    tokens: BTreeSet<u32>,
}

#[derive(Debug)]
struct InFlight {
    worker: String,
    sent: Duration,
    attempts: u32,
}

/// The bookkeeping of one session's frames (see the module documentation).
pub struct Dispatcher {
    clock: SharedClock,
    limits: DispatchLimits,
    total: usize,
    workers: BTreeMap<String, WorkerSlot>,
    /// Workers taken out of dispatch.
    benched: BTreeMap<String, Benched>,
    /// Strikes of workers that left, not benched (at most [`MAX_WORKERS`]).
    gone: BTreeMap<String, u32>,
    /// Workers that answered in another feature space: out of the session for good (at most
    /// [`MAX_WORKERS`]: only workers frames were sent to get here).
    excluded: BTreeSet<String>,
    /// The session's views.
    known: BTreeSet<ViewRef>,
    /// The workers each frame was sent to.
    sent_to: BTreeMap<ViewRef, BTreeSet<String>>,
    /// The workers that answered a frame of the session (at most those frames were sent to).
    answered: BTreeSet<String>,
    /// The workers that came back from the bench because no other was left (at most
    /// [`MAX_WORKERS`]): their timeouts are refunded until they answer.
    returned: BTreeSet<String>,
    /// Times each worker was sent a frame again on its request ([`Dispatcher::resend`]; at
    /// most the session's views x the workers that asked, each at most `max_attempts`).
    resent: BTreeMap<(ViewRef, String), u32>,
    pending: VecDeque<ViewRef>,
    in_flight: BTreeMap<ViewRef, InFlight>,
    attempts: BTreeMap<ViewRef, u32>,
    /// Dispatches not charged, per frame: lost to a worker that left.
    refunded: BTreeMap<ViewRef, u32>,
    done: BTreeSet<ViewRef>,
    no_worker_since: Option<Duration>,
}

impl std::fmt::Debug for Dispatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dispatcher")
            .field("limits", &self.limits)
            .field("total", &self.total)
            .field("workers", &self.workers)
            .field("pending", &self.pending)
            .field("in_flight", &self.in_flight)
            .field("done", &self.done.len())
            .finish()
    }
}

impl Dispatcher {
    /// A dispatcher of `views`, in that order, with no worker known yet (the wait for one starts
    /// now).
    pub fn new(
        views: impl IntoIterator<Item = ViewRef>,
        limits: DispatchLimits,
        clock: SharedClock,
    ) -> Self {
        let mut known = BTreeSet::new();
        let pending: VecDeque<ViewRef> = views.into_iter().filter(|v| known.insert(*v)).collect();
        let now = clock.monotonic();
        Dispatcher {
            clock,
            limits,
            total: pending.len(),
            workers: BTreeMap::new(),
            benched: BTreeMap::new(),
            gone: BTreeMap::new(),
            excluded: BTreeSet::new(),
            known,
            sent_to: BTreeMap::new(),
            answered: BTreeSet::new(),
            returned: BTreeSet::new(),
            resent: BTreeMap::new(),
            pending,
            in_flight: BTreeMap::new(),
            attempts: BTreeMap::new(),
            refunded: BTreeMap::new(),
            done: BTreeSet::new(),
            no_worker_since: Some(now),
        }
    }

    /// Whether every frame is acknowledged.
    pub fn is_done(&self) -> bool {
        self.done.len() >= self.total
    }

    /// Frames acknowledged.
    pub fn done_count(&self) -> usize {
        self.done.len()
    }

    /// Frames waiting for a worker, in the order they will go.
    pub fn pending(&self) -> Vec<ViewRef> {
        self.pending.iter().copied().collect()
    }

    /// The worker a frame is in flight to.
    pub fn worker_of(&self, view: ViewRef) -> Option<&str> {
        self.in_flight.get(&view).map(|f| f.worker.as_str())
    }

    /// Whether worker `id` is in dispatch now (a token of it is up; not benched).
    pub fn is_dispatching(&self, id: &str) -> bool {
        self.workers.contains_key(id)
    }

    /// Workers taken out of dispatch for not answering.
    pub fn benched(&self) -> Vec<String> {
        self.benched.keys().cloned().collect()
    }

    /// A worker's liveliness token appeared, announcing `capacity` (a known worker keeps its
    /// frames and its first token's capacity, clamped to [`MAX_WORKER_CAPACITY`]; a benched one
    /// stays out until it answers; one that left comes back with its strikes).
    /// Returns false when the token is refused: a benched or excluded worker, a new one beyond
    /// [`MAX_WORKERS`], or one token more than [`MAX_TOKENS_PER_WORKER`].
    pub fn worker_joined(&mut self, id: &str, capacity: u32) -> bool {
        if self.excluded.contains(id) {
            return false;
        }
        if let Some(b) = self.benched.get_mut(id) {
            if b.tokens.len() < MAX_TOKENS_PER_WORKER {
                b.tokens.insert(capacity);
            }
            return false;
        }
        if let Some(w) = self.workers.get_mut(id) {
            if w.tokens.len() >= MAX_TOKENS_PER_WORKER && !w.tokens.contains(&capacity) {
                return false;
            }
            w.tokens.insert(capacity);
            self.no_worker_since = None;
            return true;
        }
        if self.workers.len() + self.benched.len() >= MAX_WORKERS && !self.forget_a_gone_benched() {
            return false;
        }
        let mut slot = WorkerSlot::new(capacity);
        slot.strikes = self.gone.remove(id).unwrap_or(0);
        self.workers.insert(id.to_string(), slot);
        self.no_worker_since = None;
        true
    }

    /// Makes room for a new worker by forgetting a benched one that is gone (the lowest id).
    fn forget_a_gone_benched(&mut self) -> bool {
        let gone = self
            .benched
            .iter()
            .find(|(_, b)| b.tokens.is_empty())
            .map(|(id, _)| id.clone());
        gone.is_some_and(|id| self.benched.remove(&id).is_some())
    }

    /// The token of worker `id` announcing `capacity` disappeared. When it was the worker's last,
    /// the worker leaves: its frames go back to the front of the queue, in their order, without
    /// being charged as attempts, and it is charged one strike (benched at [`MAX_STRIKES`]) if it
    /// had any. Returns the frames it lost.
    pub fn worker_left(&mut self, id: &str, capacity: u32) -> Vec<ViewRef> {
        if let Some(b) = self.benched.get_mut(id) {
            b.tokens.remove(&capacity);
            return Vec::new();
        }
        let Some(w) = self.workers.get_mut(id) else {
            return Vec::new();
        };
        w.tokens.remove(&capacity);
        if !w.tokens.is_empty() {
            return Vec::new();
        }
        let Some(w) = self.workers.remove(id) else {
            return Vec::new();
        };
        let lost: Vec<ViewRef> = w.in_flight.iter().copied().collect();
        self.give_back(&lost, true);
        let strikes = w.strikes + u32::from(!lost.is_empty());
        if strikes >= MAX_STRIKES {
            self.gone.remove(id);
            self.benched.insert(
                id.to_string(),
                Benched {
                    capacity: w.capacity,
                    tokens: BTreeSet::new(),
                },
            );
        } else if strikes > 0 {
            if self.gone.len() >= MAX_WORKERS && !self.gone.contains_key(id) {
                self.gone.pop_first();
            }
            self.gone.insert(id.to_string(), strikes);
        }
        if self.workers.is_empty() {
            self.no_worker_since = Some(self.clock.monotonic());
        }
        lost
    }

    /// Frames in flight to a worker taken out of dispatch go back to the front of the queue, in
    /// their order; `refund`: their dispatch is not charged (up to `max_attempts` per frame).
    fn give_back(&mut self, lost: &[ViewRef], refund: bool) {
        for v in lost.iter().rev() {
            self.requeue(*v);
            if refund {
                self.refund(*v);
            }
        }
    }

    /// One dispatch of `view` not charged (at most `max_attempts` per frame).
    fn refund(&mut self, view: ViewRef) {
        if self.done.contains(&view) {
            return;
        }
        let r = self.refunded.entry(view).or_insert(0);
        if *r < self.limits.max_attempts {
            *r += 1;
        }
    }

    /// Puts a benched worker back into dispatch, with its tokens and a fresh probation slot
    /// (none if it is gone: no token up). Returns whether it is back.
    fn unbench(&mut self, id: &str, b: Benched) -> bool {
        if b.tokens.is_empty() {
            return false;
        }
        let mut slot = WorkerSlot::new(b.capacity);
        slot.tokens = b.tokens;
        self.workers.insert(id.to_string(), slot);
        self.no_worker_since = None;
        true
    }

    /// Takes worker `id` out of dispatch (its frames go to the others), keeping its tokens.
    fn bench(&mut self, id: &str) {
        let Some(w) = self.workers.remove(id) else {
            return;
        };
        let lost: Vec<ViewRef> = w.in_flight.iter().copied().collect();
        self.give_back(&lost, false);
        self.benched.insert(
            id.to_string(),
            Benched {
                capacity: w.capacity,
                tokens: w.tokens,
            },
        );
        if self.workers.is_empty() {
            self.no_worker_since = Some(self.clock.monotonic());
        }
    }

    /// The worker with the most free capacity (ties: the lowest id), if any has room.
    fn pick_worker(&self) -> Option<String> {
        self.workers
            .iter()
            .filter(|(_, w)| (w.in_flight.len() as u32) < w.room())
            .max_by(|(ia, a), (ib, b)| {
                let fa = a.room() - a.in_flight.len() as u32;
                let fb = b.room() - b.in_flight.len() as u32;
                fa.cmp(&fb).then_with(|| ib.cmp(ia))
            })
            .map(|(id, _)| id.clone())
    }

    /// The next frame to publish and its worker, marked in flight from now; `None` when no frame
    /// waits or no worker has room. A frame past its dispatches is an error.
    pub fn assign(&mut self) -> Option<Result<Assignment, DispatchError>> {
        let view = self.pending.front().copied()?;
        let worker = self.pick_worker()?;
        self.pending.pop_front();
        let attempts = self.attempts.entry(view).or_insert(0);
        *attempts += 1;
        let attempt = *attempts;
        let charged = attempt - self.refunded.get(&view).copied().unwrap_or(0).min(attempt);
        if charged > self.limits.max_attempts {
            return Some(Err(DispatchError::GaveUp {
                view,
                attempts: self.limits.max_attempts,
            }));
        }
        if let Some(w) = self.workers.get_mut(&worker) {
            w.in_flight.insert(view);
        }
        self.sent_to.entry(view).or_default().insert(worker.clone());
        self.in_flight.insert(
            view,
            InFlight {
                worker: worker.clone(),
                sent: self.clock.monotonic(),
                attempts: attempt,
            },
        );
        Some(Ok(Assignment {
            view,
            worker,
            attempt,
        }))
    }

    /// An answer (features or a rejection) for `view` from `worker`: the frame is done if the
    /// view is the session's and the frame was sent to that worker (see [`Ack`]). An answer also
    /// clears the worker's strikes, and puts a benched worker back into dispatch.
    pub fn ack(&mut self, view: ViewRef, worker: &str) -> Ack {
        if !self.known.contains(&view) {
            return Ack::UnknownView;
        }
        if !self.sent_to.get(&view).is_some_and(|w| w.contains(worker)) {
            return Ack::NotSent;
        }
        if let Some(b) = self.benched.remove(worker) {
            // Back into dispatch if its tokens are up; a gone one is just forgiven.
            self.unbench(worker, b);
        }
        self.gone.remove(worker);
        if !self.answered.contains(worker) {
            self.answered.insert(worker.to_string());
        }
        if let Some(w) = self.workers.get_mut(worker) {
            w.strikes = 0;
            w.answered = w.answered.saturating_add(1);
        }
        if !self.done.insert(view) {
            return Ack::Duplicate;
        }
        if let Some(f) = self.in_flight.remove(&view) {
            if let Some(w) = self.workers.get_mut(&f.worker) {
                w.in_flight.remove(&view);
            }
        }
        self.pending.retain(|v| *v != view);
        Ack::Accepted
    }

    /// An answer for `view` from `worker` in another feature space than the session's: not an
    /// answer. The view stays open (a dispatch charged: the worker had its chance); the worker is
    /// taken out of the session for good, its other frames going back to the front of the queue
    /// uncharged, and its tokens refused from now on. Refused like [`Dispatcher::ack`] when the
    /// view is not the session's or was never sent to that worker; [`Ack::Duplicate`] when the
    /// worker is out already; [`Ack::Accepted`]: taken out now.
    pub fn wrong_space(&mut self, view: ViewRef, worker: &str) -> Ack {
        if !self.known.contains(&view) {
            return Ack::UnknownView;
        }
        if !self.sent_to.get(&view).is_some_and(|w| w.contains(worker)) {
            return Ack::NotSent;
        }
        if !self.excluded.insert(worker.to_string()) {
            return Ack::Duplicate;
        }
        if let Some(w) = self.workers.remove(worker) {
            let lost: Vec<ViewRef> = w.in_flight.iter().copied().collect();
            self.give_back(&lost, false);
            // The answered frame's dispatch is spent; the others' were never used.
            for v in lost.iter().filter(|v| **v != view) {
                self.refund(*v);
            }
            if self.workers.is_empty() && self.no_worker_since.is_none() {
                self.no_worker_since = Some(self.clock.monotonic());
            }
        }
        self.benched.remove(worker);
        self.gone.remove(worker);
        self.returned.remove(worker);
        Ack::Accepted
    }

    /// Workers taken out for answering in another feature space.
    pub fn excluded(&self) -> Vec<String> {
        self.excluded.iter().cloned().collect()
    }

    /// A worker asks for frame `view` again (it received it damaged): whether to send it. At
    /// most `max_attempts` times per frame and worker in a session, so a worker's certificate
    /// cannot have camera-edge send frames again and again (each request is a few bytes, each
    /// answer a whole frame). A frame not dispatched to that worker yet is answered too (within
    /// the bound): only a forger can have sent it a copy, and the good one keeps the worker from
    /// rejecting the view (consensus would take the rejection for the view's result). Under the
    /// ACL a worker may ask only on its own frame keys, so the worker in the key is the asker.
    pub fn resend(&mut self, view: ViewRef, worker: &str) -> Resend {
        if !self.known.contains(&view) {
            return Resend::Unknown;
        }
        let key = (view, worker.to_string());
        let resent = self.resent.get(&key).copied().unwrap_or(0);
        if resent >= self.limits.max_attempts {
            return Resend::Enough;
        }
        self.resent.insert(key, resent + 1);
        Resend::Send
    }

    fn requeue(&mut self, view: ViewRef) {
        if let Some(f) = self.in_flight.remove(&view) {
            if let Some(w) = self.workers.get_mut(&f.worker) {
                w.in_flight.remove(&view);
            }
        }
        if !self.done.contains(&view) && !self.pending.contains(&view) {
            self.pending.push_front(view);
        }
    }

    /// What time has done: frames in flight longer than their wait ([`ack_wait`]) go back to the
    /// front of the queue (returned); no worker for longer than the wait is an error.
    pub fn tick(&mut self) -> Result<Vec<Late>, DispatchError> {
        let now = self.clock.monotonic();
        let timeout = self.limits.ack_timeout;
        let late: Vec<Late> = self
            .in_flight
            .iter()
            .filter(|(_, f)| now.saturating_sub(f.sent) > ack_wait(timeout, f.attempts))
            .map(|(v, f)| Late {
                view: *v,
                worker: f.worker.clone(),
                attempt: f.attempts,
                benched: false,
            })
            .collect();
        let mut late = late;
        for l in &mut late {
            self.requeue(l.view);
            if self.returned.contains(&l.worker) && !self.answered.contains(&l.worker) {
                self.refund(l.view);
            }
            let Some(w) = self.workers.get_mut(&l.worker) else {
                continue;
            };
            w.strikes += 1;
            if w.strikes >= MAX_STRIKES {
                // Out of dispatch: its other frames go to the others too.
                self.bench(&l.worker);
                l.benched = true;
            }
        }
        // Benching only prefers the workers that answer: with none of them left (every worker
        // slow behind a flood, say), the benched ones whose tokens are up come back on
        // probation rather than the session waiting for a worker that is there (their timeouts
        // refunded until they answer).
        if self.workers.is_empty() {
            let alive: Vec<String> = self
                .benched
                .iter()
                .filter(|(_, b)| !b.tokens.is_empty())
                .map(|(id, _)| id.clone())
                .collect();
            for id in alive {
                if let Some(b) = self.benched.remove(&id) {
                    if self.unbench(&id, b)
                        && !self.answered.contains(&id)
                        && self.returned.len() < MAX_WORKERS
                    {
                        self.returned.insert(id);
                    }
                }
            }
        }
        if let Some(since) = self.no_worker_since {
            let waited = now.saturating_sub(since);
            if waited > self.limits.worker_wait {
                return Err(DispatchError::NoWorker {
                    waited: self.limits.worker_wait,
                    done: self.done.len(),
                    total: self.total,
                    excluded: self.excluded.len(),
                });
            }
        }
        Ok(late)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use std::sync::Arc;

    use urs_core::ManualClock;

    use super::*;

    fn v(object: u32, view: u32) -> ViewRef {
        ViewRef { object, view }
    }

    const LIMITS: DispatchLimits = DispatchLimits {
        ack_timeout: Duration::from_millis(100),
        max_attempts: 3,
        worker_wait: Duration::from_millis(1000),
    };

    fn dispatcher(views: &[ViewRef], workers: &[(&str, u32)]) -> (Dispatcher, Arc<ManualClock>) {
        let clock = Arc::new(ManualClock::new(0));
        let mut d = Dispatcher::new(views.iter().copied(), LIMITS, clock.clone());
        for (id, cap) in workers {
            d.worker_joined(id, *cap);
        }
        (d, clock)
    }

    /// The views of `assigned` that went to `worker`.
    fn views_of(assigned: &[(ViewRef, String)], worker: &str) -> Vec<ViewRef> {
        assigned
            .iter()
            .filter(|(_, w)| w == worker)
            .map(|(v, _)| *v)
            .collect()
    }

    fn drain(d: &mut Dispatcher) -> Vec<(ViewRef, String)> {
        std::iter::from_fn(|| d.assign().map(|a| a.unwrap()))
            .map(|a| (a.view, a.worker))
            .collect()
    }

    #[test]
    fn work_is_spread_and_bounded_by_capacity() {
        let views: Vec<ViewRef> = (0..5).map(|i| v(i, 0)).collect();
        let (mut d, _) = dispatcher(&views, &[("a", 2), ("b", 2)]);
        let got: Vec<String> = drain(&mut d).into_iter().map(|(_, w)| w).collect();
        assert_eq!(got, ["a", "b", "a", "b"], "both are full after four");
        assert!(d.assign().is_none());
        assert_eq!(d.ack(v(1, 0), "b"), Ack::Accepted);
        assert_eq!(drain(&mut d), vec![(v(4, 0), "b".to_string())]);
        assert_eq!(d.ack(v(1, 0), "b"), Ack::Duplicate);
    }

    #[test]
    fn frames_of_a_lost_worker_go_back_first() {
        let views: Vec<ViewRef> = (0..4).map(|i| v(i, 0)).chain([v(9, 0)]).collect();
        let (mut d, _) = dispatcher(&views, &[("a", 2), ("b", 2)]);
        assert_eq!(drain(&mut d).len(), 4);
        let lost = d.worker_left("a", 2);
        assert_eq!(lost, vec![v(0, 0), v(2, 0)]);
        assert_eq!(d.pending(), vec![v(0, 0), v(2, 0), v(9, 0)]);
        assert!(d.assign().is_none(), "b is full");
        assert_eq!(d.ack(v(1, 0), "b"), Ack::Accepted);
        let again = d.assign().unwrap().unwrap();
        assert_eq!(
            (again.view, again.worker.as_str(), again.attempt),
            (v(0, 0), "b", 2)
        );
    }

    #[test]
    fn an_acked_frame_is_never_requeued() {
        let (mut d, clock) = dispatcher(&[v(0, 0)], &[("a", 1)]);
        drain(&mut d);
        assert_eq!(d.ack(v(0, 0), "a"), Ack::Accepted);
        clock.advance(Duration::from_secs(5));
        d.worker_joined("a", 1);
        assert!(d.tick().unwrap().is_empty());
        d.worker_left("a", 1);
        assert!(d.pending().is_empty());
        assert!(d.is_done());
    }

    #[test]
    fn a_late_ack_redispatches_after_the_timeout_in_simulated_time() {
        let (mut d, clock) = dispatcher(&[v(0, 0), v(1, 0)], &[("a", 1), ("b", 1)]);
        assert_eq!(drain(&mut d).len(), 2);
        clock.advance(Duration::from_millis(100));
        assert!(
            d.tick().unwrap().is_empty(),
            "exactly the timeout is not late yet"
        );
        d.ack(v(1, 0), "b");
        clock.advance(Duration::from_millis(1));
        let late = d.tick().unwrap();
        assert_eq!(
            late,
            vec![Late {
                view: v(0, 0),
                worker: "a".into(),
                attempt: 1,
                benched: false,
            }]
        );
        // The freed worker with the most room takes it again (ties: the lowest id).
        let a = d.assign().unwrap().unwrap();
        assert_eq!((a.view, a.attempt), (v(0, 0), 2));
    }

    #[test]
    fn a_frame_is_sent_again_at_most_max_attempts_times_per_worker() {
        let (mut d, _clock) = dispatcher(&[v(0, 0), v(1, 0)], &[("a", 1)]);
        assert_eq!(d.resend(v(9, 0), "a"), Resend::Unknown);
        for _ in 0..LIMITS.max_attempts {
            assert_eq!(d.resend(v(0, 0), "a"), Resend::Send);
        }
        assert_eq!(d.resend(v(0, 0), "a"), Resend::Enough);
        // Another worker, another frame: their own bounds.
        assert_eq!(d.resend(v(0, 0), "b"), Resend::Send);
        assert_eq!(d.resend(v(1, 0), "a"), Resend::Send);
    }

    #[test]
    fn a_frame_gives_up_after_max_attempts() {
        let (mut d, clock) = dispatcher(&[v(3, 1)], &[("a", 1), ("b", 1), ("c", 1)]);
        for attempt in 1..=3 {
            let a = d.assign().unwrap().unwrap();
            assert_eq!(a.attempt, attempt);
            // Each dispatch waits twice as long as the one before.
            let wait = ack_wait(LIMITS.ack_timeout, attempt);
            clock.advance(wait);
            assert!(
                d.tick().unwrap().is_empty(),
                "attempt {attempt} waits {wait:?}"
            );
            clock.advance(Duration::from_millis(1));
            assert_eq!(d.tick().unwrap().len(), 1);
        }
        assert_eq!(
            d.assign().unwrap(),
            Err(DispatchError::GaveUp {
                view: v(3, 1),
                attempts: 3
            })
        );
    }

    #[test]
    fn the_wait_for_an_answer_doubles_up_to_its_cap() {
        let t = Duration::from_millis(1500);
        let waits: Vec<u128> = (1..=6).map(|a| ack_wait(t, a).as_millis()).collect();
        assert_eq!(waits, [1500, 3000, 6000, 6000, 6000, 6000]);
        assert_eq!(ack_wait(t, 0), t);
        assert_eq!(ack_wait(t, u32::MAX), t * MAX_BACKOFF);
    }

    #[test]
    fn only_the_sessions_views_from_the_worker_sent_them_count() {
        let (mut d, _) = dispatcher(&[v(0, 0), v(1, 0)], &[("a", 1), ("b", 1)]);
        assert_eq!(drain(&mut d).len(), 2);
        // Forged answers: views the manifest lacks, and a frame another worker was sent.
        for object in 2..100 {
            assert_eq!(d.ack(v(object, 0), "a"), Ack::UnknownView);
        }
        assert_eq!(d.ack(v(0, 7), "a"), Ack::UnknownView);
        assert_eq!(d.ack(v(1, 0), "a"), Ack::NotSent);
        assert_eq!(d.ack(v(0, 0), "ghost"), Ack::NotSent);
        assert!(!d.is_done() && d.done_count() == 0);
        assert_eq!(d.ack(v(0, 0), "a"), Ack::Accepted);
        assert_eq!(d.ack(v(1, 0), "b"), Ack::Accepted);
        assert!(d.is_done());
    }

    #[test]
    fn an_absurd_capacity_is_clamped_and_a_new_worker_is_on_probation() {
        let views: Vec<ViewRef> = (0..28).map(|i| v(i, 0)).collect();
        let (mut d, _) = dispatcher(&views, &[("ghost", 4_000_000_000), ("w", 8)]);
        let got = drain(&mut d);
        let ghost = got.iter().filter(|(_, w)| w == "ghost").count();
        assert_eq!(ghost as u32, PROBATION_FRAMES, "{got:?}");
        // Each answer lets a worker take one more, up to its (clamped) capacity.
        let (mut d, _) = dispatcher(&views, &[("big", 4_000_000_000)]);
        let mut answered = 0;
        while let Some(a) = d.assign() {
            let a = a.unwrap();
            assert_eq!(d.ack(a.view, "big"), Ack::Accepted);
            answered += 1;
        }
        assert_eq!(answered, 28);
        let (mut d, _) = dispatcher(&(0..200).map(|i| v(i, 0)).collect::<Vec<_>>(), &[]);
        d.worker_joined("big", u32::MAX);
        for _ in 0..100 {
            if let Some(a) = d.assign() {
                d.ack(a.unwrap().view, "big");
            }
        }
        let in_flight = drain(&mut d).len() as u32;
        assert_eq!(in_flight, MAX_WORKER_CAPACITY);
    }

    #[test]
    fn a_worker_that_never_answers_is_taken_out_and_back_on_a_late_answer() {
        let views: Vec<ViewRef> = (0..6).map(|i| v(i, 0)).collect();
        let (mut d, clock) = dispatcher(&views, &[("silent", 8), ("w", 2)]);
        let first = drain(&mut d);
        let silent = views_of(&first, "silent");
        assert_eq!(silent.len() as u32, PROBATION_FRAMES);
        for (view, w) in &first {
            if w == "w" {
                d.ack(*view, "w");
            }
        }
        clock.advance(Duration::from_millis(101));
        let late = d.tick().unwrap();
        assert!(
            late.iter().any(|l| l.benched && l.worker == "silent"),
            "{late:?}"
        );
        assert_eq!(d.benched(), vec!["silent".to_string()]);
        // Its token coming again does not bring it back; everything goes to w now.
        d.worker_joined("silent", 8);
        let next = drain(&mut d);
        assert!(next.iter().all(|(_, w)| w == "w"), "{next:?}");
        // A late answer does.
        assert_eq!(d.ack(silent[0], "silent"), Ack::Accepted);
        assert!(d.benched().is_empty());
    }

    #[test]
    fn when_every_worker_is_benched_they_come_back_on_probation() {
        let views: Vec<ViewRef> = (0..6).map(|i| v(i, 0)).collect();
        let (mut d, clock) = dispatcher(&views, &[("a", 8), ("b", 8)]);
        let first = drain(&mut d);
        assert!(!first.is_empty());
        clock.advance(Duration::from_millis(101));
        let late = d.tick().unwrap();
        assert!(late.iter().any(|l| l.benched), "{late:?}");
        // Both were late: neither stays out, and the frames go to them again.
        assert!(d.benched().is_empty());
        let again = drain(&mut d);
        assert!(!again.is_empty(), "dispatch goes on");
        // And the wait for a worker does not run out while they are there.
        clock.advance(Duration::from_millis(50));
        assert!(d.tick().is_ok());
    }

    #[test]
    fn a_ghost_back_from_the_bench_spends_no_attempts_while_the_real_worker_is_away() {
        let views: Vec<ViewRef> = (0..6).map(|i| v(i, 0)).collect();
        let (mut d, clock) = dispatcher(&views, &[("ghost", 64), ("real", 1)]);
        let first = drain(&mut d);
        let to_real = views_of(&first, "real");
        assert_eq!(to_real.len(), 1, "{first:?}");
        assert_eq!(d.ack(to_real[0], "real"), Ack::Accepted);
        // The ghost's frames time out: benched; the real worker takes the next frame, then
        // leaves.
        clock.advance(Duration::from_millis(101));
        d.tick().unwrap();
        assert_eq!(d.benched(), vec!["ghost".to_string()]);
        assert_eq!(drain(&mut d).len(), 1);
        d.worker_left("real", 1);
        // The ghost comes back on probation and times out twice more: charged, that would spend
        // the first frame's 3 attempts (ghost, real, ghost, ghost: the real worker's departure
        // was refunded), and its next dispatch would give up (`drain` unwraps).
        for _ in 0..2 {
            d.tick().unwrap();
            let got = drain(&mut d);
            assert!(got.iter().all(|(_, w)| w == "ghost"), "{got:?}");
            clock.advance(Duration::from_millis(401));
        }
        d.tick().unwrap();
        // The real worker comes back: the ghost is benched again and the real one gets the
        // frames until every one is done.
        d.worker_joined("real", 1);
        for _ in 0..50 {
            for (view, worker) in drain(&mut d) {
                if worker == "real" {
                    d.ack(view, "real");
                }
            }
            if d.is_done() {
                break;
            }
            clock.advance(Duration::from_millis(401));
            d.tick().unwrap();
        }
        assert!(d.is_done(), "{d:?}");
    }

    #[test]
    fn no_worker_for_too_long_is_an_error_and_a_join_resets_the_wait() {
        let (mut d, clock) = dispatcher(&[v(0, 0)], &[]);
        clock.advance(Duration::from_millis(900));
        assert!(d.tick().is_ok());
        d.worker_joined("a", 1);
        clock.advance(Duration::from_millis(900));
        assert!(d.tick().is_ok(), "a worker is alive");
        d.worker_left("a", 1);
        clock.advance(Duration::from_millis(1000));
        assert!(d.tick().is_ok());
        clock.advance(Duration::from_millis(1));
        assert!(matches!(
            d.tick(),
            Err(DispatchError::NoWorker {
                done: 0,
                total: 1,
                ..
            })
        ));
    }

    #[test]
    fn a_worker_answering_in_another_feature_space_is_out_and_its_frames_go_to_the_others() {
        let views: Vec<ViewRef> = (0..4).map(|i| v(i, 0)).collect();
        let (mut d, _) = dispatcher(&views, &[("good", 1), ("other", 2)]);
        let first = drain(&mut d);
        let theirs = views_of(&first, "other");
        assert_eq!(theirs.len(), 2);
        // Refused like an ack: a view not sent to it, a view the session lacks.
        assert_eq!(
            d.wrong_space(views_of(&first, "good")[0], "other"),
            Ack::NotSent
        );
        assert_eq!(d.wrong_space(v(9, 0), "other"), Ack::UnknownView);
        assert_eq!(d.wrong_space(theirs[0], "other"), Ack::Accepted);
        assert_eq!(d.wrong_space(theirs[1], "other"), Ack::Duplicate);
        assert_eq!(d.excluded(), vec!["other".to_string()]);
        assert!(!d.is_dispatching("other"));
        assert_eq!(
            d.done_count(),
            0,
            "no frame is done by an answer in another space"
        );
        // Both its frames wait at the front, in their order, then the rest.
        assert_eq!(&d.pending()[..2], &theirs[..]);
        // Its tokens are refused: it gets no frame of the session again, even alone.
        assert!(!d.worker_joined("other", 2));
        d.ack(views_of(&first, "good")[0], "good");
        let mut sent = Vec::new();
        while !d.is_done() {
            let a = d.assign().unwrap().unwrap();
            assert_eq!(a.worker, "good");
            sent.push(a.view);
            d.ack(a.view, "good");
        }
        assert_eq!(sent.len(), 3);
        // With no other worker, the session ends saying why.
        let (mut e, clock2) = dispatcher(&[v(0, 0)], &[("other", 1)]);
        drain(&mut e);
        assert_eq!(e.wrong_space(v(0, 0), "other"), Ack::Accepted);
        clock2.advance(LIMITS.worker_wait + Duration::from_millis(1));
        let err = e.tick().unwrap_err();
        assert!(matches!(err, DispatchError::NoWorker { excluded: 1, .. }));
        assert!(
            err.to_string()
                .contains("1 worker(s) taken out for answering in another feature space"),
            "{err}"
        );
    }

    #[test]
    fn a_worker_leaves_with_its_last_token_only() {
        let views: Vec<ViewRef> = (0..4).map(|i| v(i, 0)).collect();
        let (mut d, _) = dispatcher(&views, &[("w", 2)]);
        // A second token under the same id (a forged one, say) that comes and goes.
        assert!(d.worker_joined("w", 4_000_000_000));
        let first = drain(&mut d);
        assert_eq!(first.len(), 2, "the first token's capacity stands");
        for _ in 0..50 {
            assert!(d.worker_left("w", 4_000_000_000).is_empty());
            assert!(d.worker_joined("w", 4_000_000_000));
        }
        assert_eq!(d.worker_of(v(0, 0)), Some("w"), "its frames stay with it");
        assert!(d.pending() == vec![v(2, 0), v(3, 0)]);
        // More distinct tokens than a worker may hold are refused.
        let refused = (0..100u32)
            .filter(|c| !d.worker_joined("w", 10 + c))
            .count();
        assert_eq!(refused, 100 - (MAX_TOKENS_PER_WORKER - 2));
        // Its last token going takes it away.
        for c in (10..).take(MAX_TOKENS_PER_WORKER - 2) {
            assert!(d.worker_left("w", c).is_empty());
        }
        assert!(d.worker_left("w", 4_000_000_000).is_empty());
        assert_eq!(d.worker_left("w", 2), vec![v(0, 0), v(1, 0)]);
        assert_eq!(d.pending(), vec![v(0, 0), v(1, 0), v(2, 0), v(3, 0)]);
    }

    #[test]
    fn a_token_that_comes_and_goes_costs_no_attempts_then_is_benched() {
        let (mut d, _) = dispatcher(&[v(0, 0), v(1, 0)], &[("churn", 1), ("w", 1)]);
        // "churn" takes frame 0/0 (ties go to the lowest id) and leaves with it, twice.
        assert_eq!(
            drain(&mut d),
            vec![(v(0, 0), "churn".into()), (v(1, 0), "w".into())]
        );
        assert_eq!(d.worker_left("churn", 1), vec![v(0, 0)]);
        assert_eq!(d.ack(v(1, 0), "w"), Ack::Accepted);
        assert!(d.worker_joined("churn", 1), "one strike: back in dispatch");
        assert_eq!(drain(&mut d), vec![(v(0, 0), "churn".into())]);
        assert_eq!(d.worker_left("churn", 1), vec![v(0, 0)]);
        // Two departures with frames in flight: benched, and coming back keeps it out.
        assert_eq!(d.benched(), vec!["churn".to_string()]);
        assert!(
            !d.worker_joined("churn", 1),
            "the bench outlives its departure"
        );
        // The frame goes to w, its third dispatch, the departures not charged (max 3).
        let a = d.assign().unwrap().unwrap();
        assert_eq!((a.view, a.worker.as_str(), a.attempt), (v(0, 0), "w", 3));
        assert_eq!(d.ack(a.view, "w"), Ack::Accepted);
        assert!(d.is_done());
    }

    #[test]
    fn churning_the_only_worker_ends_in_give_up_not_a_loop() {
        // Refunds are bounded: a frame lost to departures again and again still gives up.
        let (mut d, _) = dispatcher(&[v(0, 0)], &[("w", 1)]);
        let mut dispatches = 0;
        let outcome = loop {
            match d.assign() {
                Some(Ok(a)) => {
                    dispatches += 1;
                    assert_eq!(d.worker_left(&a.worker, 1), vec![v(0, 0)]);
                    d.worker_joined("w", 1);
                    d.tick().unwrap();
                }
                Some(Err(e)) => break e,
                None => d.tick().map(|_| ()).unwrap(),
            }
            assert!(dispatches < 100, "no end");
        };
        assert!(matches!(outcome, DispatchError::GaveUp { .. }));
        assert_eq!(dispatches, 2 * LIMITS.max_attempts);
    }
}
