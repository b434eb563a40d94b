//! Manifests a worker missed: a worker that starts, or whose link to the router comes back, after
//! a session's manifest went out never hears it, so that session's frames wait with the unknown
//! ones ([`crate::intake::Standing::Unknown`]) and, under a flood of frames of made-up sessions,
//! are shed dispatch after dispatch. The worker asks camera-edge's session state for such a
//! session's manifest (`urs/<cell>/session/<s>/manifest`, the same queryable that serves a
//! restarting consensus), keeps it as if heard, and moves the session's waiting frames up.
//!
//! Who is asked for, under attack: a session becomes a candidate at its [`MIN_FRAMES`]th frame
//! (its second view, or a frame camera-edge dispatched again), so one-shot frames of made-up
//! sessions never are; candidates are asked for most frames first, one at a time, at most
//! [`LOOKUPS_PER_SEC`] per second, and a session asked for is not asked again for
//! [`LOOKUP_RETRY`]. Everything is bounded in count: the sessions seen once
//! ([`MAX_SEEN_ONCE`]), the candidates ([`MAX_CANDIDATES`], the fewest frames shed first) and the
//! sessions asked for ([`MAX_ASKED`]). A reply is kept only if it is a manifest of that very
//! session and cell; a forged one is no worse than a forged manifest put on the bus (the first
//! manifest of a session is the one every node keeps).

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::Notify;
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{Clock, Counters};
use urs_protocol::{Inbound, Key};

use crate::counters;
use crate::intake::{FrameQueue, Manifests};
use crate::outbox::first_reply;

/// Frames of a session of unknown manifest before it is asked for.
pub const MIN_FRAMES: u32 = 2;
/// Manifest lookups per second at most (one at a time).
pub const LOOKUPS_PER_SEC: u32 = 4;
/// A session asked for is not asked for again before this.
pub const LOOKUP_RETRY: Duration = Duration::from_secs(5);
/// Sessions seen with one frame, remembered (the oldest forgotten first).
pub(crate) const MAX_SEEN_ONCE: usize = 4096;
/// Sessions waiting to be asked for (the one with the fewest frames is dropped beyond).
pub(crate) const MAX_CANDIDATES: usize = 64;
/// Sessions remembered as asked for (the oldest forgotten first).
pub(crate) const MAX_ASKED: usize = 1024;

/// The sessions whose manifests the worker lacks, and when it asked for them.
#[derive(Clone)]
pub(crate) struct Lookups {
    inner: Arc<Mutex<Table>>,
    ready: Arc<Notify>,
    clock: Arc<dyn Clock>,
}

/// Sessions remembered with a value, at most `cap`, the first remembered forgotten first (a
/// value set again keeps the session's place).
struct Recent<V> {
    values: HashMap<String, V>,
    order: VecDeque<String>,
    cap: usize,
}

impl<V> Recent<V> {
    fn new(cap: usize) -> Self {
        Recent {
            values: HashMap::new(),
            order: VecDeque::new(),
            cap,
        }
    }

    fn get(&self, session: &str) -> Option<&V> {
        self.values.get(session)
    }

    fn set(&mut self, session: &str, value: V) {
        if self.values.insert(session.to_string(), value).is_some() {
            return;
        }
        self.order.push_back(session.to_string());
        while self.order.len() > self.cap {
            if let Some(old) = self.order.pop_front() {
                self.values.remove(&old);
            }
        }
    }
}

struct Table {
    /// Sessions seen with one frame.
    once: Recent<()>,
    /// Candidate -> frames seen.
    candidates: HashMap<String, u32>,
    /// Session -> when it was asked for (monotonic).
    asked: Recent<Duration>,
}

impl Default for Table {
    fn default() -> Self {
        Table {
            once: Recent::new(MAX_SEEN_ONCE),
            candidates: HashMap::new(),
            asked: Recent::new(MAX_ASKED),
        }
    }
}

impl Table {
    fn asked_recently(&self, session: &str, now: Duration) -> bool {
        self.asked
            .get(session)
            .is_some_and(|t| now.saturating_sub(*t) < LOOKUP_RETRY)
    }
}

impl Lookups {
    /// An empty table on `clock`.
    pub(crate) fn new(clock: Arc<dyn Clock>) -> Self {
        Lookups {
            inner: Arc::new(Mutex::new(Table::default())),
            ready: Arc::new(Notify::new()),
            clock,
        }
    }

    /// A frame of `session`, whose manifest the worker lacks, arrived (on Zenoh's receive path:
    /// never blocks).
    pub(crate) fn note(&self, session: &str, counters: &Counters) {
        let now = self.clock.monotonic();
        let Ok(mut t) = self.inner.lock() else { return };
        if t.asked_recently(session, now) {
            return;
        }
        if let Some(n) = t.candidates.get_mut(session) {
            *n = n.saturating_add(1);
            return;
        }
        if t.once.get(session).is_none() {
            t.once.set(session, ());
            return;
        }
        if t.candidates.len() >= MAX_CANDIDATES {
            // The one with the fewest frames makes room (made-up sessions seen twice go first).
            let fewest = t
                .candidates
                .iter()
                .min_by(|(a, n), (b, m)| n.cmp(m).then_with(|| a.cmp(b)))
                .map(|(s, _)| s.clone());
            if let Some(s) = fewest {
                t.candidates.remove(&s);
                counters.incr(counters::LOOKUP_CANDIDATES_SHED);
            }
        }
        t.candidates.insert(session.to_string(), MIN_FRAMES);
        drop(t);
        self.ready.notify_one();
    }

    /// The candidate with the most frames (ties: the smallest id), marked as asked for.
    fn take(&self) -> Option<String> {
        let now = self.clock.monotonic();
        let mut t = self.inner.lock().ok()?;
        let best = t
            .candidates
            .iter()
            .max_by(|(a, n), (b, m)| n.cmp(m).then_with(|| b.cmp(a)))
            .map(|(s, _)| s.clone())?;
        t.candidates.remove(&best);
        t.asked.set(&best, now);
        Some(best)
    }

    /// The next session to ask for, waiting for one.
    async fn next(&self) -> String {
        loop {
            if let Some(s) = self.take() {
                return s;
            }
            self.ready.notified().await;
        }
    }
}

/// Runs until aborted: asks for the candidates' manifests, one at a time, at most
/// [`LOOKUPS_PER_SEC`] per second, each waiting at most `timeout` for its reply.
pub(crate) async fn run(
    lookups: Lookups,
    session: Session,
    cell: String,
    manifests: Manifests,
    frames: FrameQueue,
    timeout: Duration,
    counters: Counters,
) {
    let spacing = Duration::from_secs(1) / LOOKUPS_PER_SEC;
    loop {
        let sid = lookups.next().await;
        let started = tokio::time::Instant::now();
        counters.incr(counters::MANIFEST_LOOKUPS);
        let key = Key::Manifest {
            cell: cell.clone(),
            session: sid.clone(),
        }
        .to_string();
        if let Some(m) = ask(&session, &key, &sid, timeout).await {
            manifests.insert(&m);
            counters.incr(counters::MANIFESTS_LOOKED_UP);
            let moved = frames.promote(&sid);
            info!(
                session = %sid,
                moved,
                "asked camera-edge for a manifest this worker missed: its frames go first now"
            );
        } else {
            counters.incr(counters::LOOKUPS_UNANSWERED);
        }
        tokio::time::sleep_until(started + spacing).await;
    }
}

/// The manifest of `sid` from whoever serves `key`, if a reply is one: the key must be the
/// manifest's own, and the body a manifest of that session.
async fn ask(
    session: &Session,
    key: &str,
    sid: &str,
    timeout: Duration,
) -> Option<urs_protocol::SessionManifest> {
    first_reply(session, key, timeout, |reply| match reply {
        Ok((_, Inbound::Manifest(m))) if m.session == sid => Some(m),
        Ok(_) => {
            warn!("{key}: the answer is not this session's manifest");
            None
        }
        Err(e) => {
            warn!("{key}: unusable answer: {e}");
            None
        }
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_bus::ManualClock;

    fn lookups() -> (Lookups, Arc<ManualClock>, Counters) {
        let clock = Arc::new(ManualClock::default());
        (Lookups::new(clock.clone()), clock, Counters::default())
    }

    #[test]
    fn a_session_is_asked_for_from_its_second_frame_most_frames_first() {
        let (l, _, c) = lookups();
        l.note("one-shot", &c);
        assert_eq!(l.take(), None, "one frame makes no candidate");
        l.note("a", &c);
        l.note("b", &c);
        for _ in 0..3 {
            l.note("b", &c);
        }
        l.note("a", &c);
        assert_eq!(l.take().as_deref(), Some("b"));
        assert_eq!(l.take().as_deref(), Some("a"));
        assert_eq!(l.take(), None);
    }

    #[test]
    fn a_session_asked_for_waits_before_it_is_asked_again() {
        let (l, clock, c) = lookups();
        l.note("s", &c);
        l.note("s", &c);
        assert_eq!(l.take().as_deref(), Some("s"));
        l.note("s", &c);
        l.note("s", &c);
        assert_eq!(l.take(), None);
        clock.advance(LOOKUP_RETRY);
        l.note("s", &c);
        assert_eq!(l.take().as_deref(), Some("s"));
    }

    #[test]
    fn made_up_sessions_seen_twice_make_room_for_a_sessions_many_frames() {
        let (l, _, c) = lookups();
        for _ in 0..5 {
            l.note("real", &c);
        }
        for i in 0..10 * MAX_CANDIDATES {
            let s = format!("u{i}");
            l.note(&s, &c);
            l.note(&s, &c);
        }
        let t = l.inner.lock().unwrap();
        assert_eq!(t.candidates.len(), MAX_CANDIDATES);
        assert!(t.candidates.contains_key("real"));
        drop(t);
        assert_eq!(l.take().as_deref(), Some("real"));
        assert!(c.get(counters::LOOKUP_CANDIDATES_SHED) > 0);
    }

    #[test]
    fn the_tables_are_bounded() {
        let (l, _, c) = lookups();
        for i in 0..3 * MAX_SEEN_ONCE {
            l.note(&format!("x{i}"), &c);
        }
        for i in 0..3 * MAX_ASKED {
            let s = format!("y{i}");
            l.note(&s, &c);
            l.note(&s, &c);
            l.take();
        }
        let t = l.inner.lock().unwrap();
        assert!(t.once.values.len() <= MAX_SEEN_ONCE && t.once.order.len() <= MAX_SEEN_ONCE);
        assert!(t.asked.values.len() <= MAX_ASKED && t.asked.order.len() <= MAX_ASKED);
    }
}
