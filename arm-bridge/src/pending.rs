//! Decisions that came before their session's manifest wait here for it, a bounded time on the
//! injected clock; the manifests the bridge knows, the newest [`Manifests::new`]`(cap)`; and the
//! sessions whose manifest came without a decision yet ([`Awaiting`]), asked for again now and
//! then.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use urs_protocol::{Decision, SessionManifest};

/// The manifests seen, by session id: the FIRST manifest of a session is kept, never replaced;
/// the oldest forgotten beyond a count cap and a byte cap.
#[derive(Debug, Default)]
pub struct Manifests {
    /// Session -> (its first manifest, its bytes, whether a conflict was already reported).
    known: BTreeMap<String, (SessionManifest, usize, bool)>,
    order: VecDeque<String>,
    cap: usize,
    max_bytes: usize,
    bytes: usize,
}

/// What [`Manifests::insert`] made of a manifest.
#[derive(Debug, Clone, PartialEq)]
pub enum Learned {
    /// A session not known before: remembered.
    New,
    /// The same manifest again (a re-announcement, a recovery answer): nothing changes.
    Duplicate,
    /// A different manifest under a known session id: refused, the first one is kept. The
    /// first manifest's `created_ns` and the refused one's.
    Conflict {
        /// `created_ns` of the manifest kept.
        kept_ns: u64,
        /// `created_ns` of the manifest refused.
        refused_ns: u64,
        /// The first conflict of this session (the one to report).
        first: bool,
    },
}

/// Bytes a manifest holds in memory, roughly (its objects and strings).
pub fn manifest_bytes(m: &SessionManifest) -> usize {
    let objects: usize = m
        .objects
        .iter()
        .map(|o| std::mem::size_of_val(o) + o.label.as_ref().map_or(0, String::len))
        .sum();
    std::mem::size_of::<SessionManifest>()
        + m.session.len()
        + m.cell.len()
        + m.source.len()
        + objects
}

impl Manifests {
    /// Remembers at most `cap` manifests (and 64 MiB of them).
    pub fn new(cap: usize) -> Self {
        Self::with_bytes(cap, 64 << 20)
    }

    /// Remembers at most `cap` manifests and `max_bytes` of them ([`manifest_bytes`]).
    pub fn with_bytes(cap: usize, max_bytes: usize) -> Self {
        Self {
            cap: cap.max(1),
            max_bytes,
            ..Self::default()
        }
    }

    /// Remembers a manifest unless its session is known: the first manifest of a session is
    /// the one kept (a later, different one is a [`Learned::Conflict`], never a replacement).
    /// Returns the oldest sessions forgotten to stay within the caps with it.
    pub fn insert(&mut self, m: SessionManifest) -> (Learned, Vec<String>) {
        if let Some((kept, _, reported)) = self.known.get_mut(&m.session) {
            let learned = if *kept == m {
                Learned::Duplicate
            } else {
                let first = !*reported;
                *reported = true;
                Learned::Conflict {
                    kept_ns: kept.created_ns,
                    refused_ns: m.created_ns,
                    first,
                }
            };
            return (learned, Vec::new());
        }
        let id = m.session.clone();
        let size = manifest_bytes(&m);
        self.bytes += size;
        self.known.insert(id.clone(), (m, size, false));
        self.order.push_back(id.clone());
        let mut shed = Vec::new();
        while self.order.len() > self.cap || (self.bytes > self.max_bytes && self.order.len() > 1) {
            let Some(old) = self.order.pop_front() else {
                break;
            };
            if let Some((_, size, _)) = self.known.remove(&old) {
                self.bytes -= size;
            }
            shed.push(old);
        }
        (Learned::New, shed)
    }

    /// The manifest of a session.
    pub fn get(&self, session: &str) -> Option<&SessionManifest> {
        self.known.get(session).map(|(m, _, _)| m)
    }

    /// Whether the manifest of a session is known.
    pub fn contains(&self, session: &str) -> bool {
        self.known.contains_key(session)
    }

    /// Manifests remembered.
    pub fn len(&self) -> usize {
        self.known.len()
    }

    /// Whether none is.
    pub fn is_empty(&self) -> bool {
        self.known.is_empty()
    }

    /// Bytes remembered ([`manifest_bytes`] of each).
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}

/// Bytes a decision holds in memory, roughly (its assignments and strings).
pub fn decision_bytes(d: &Decision) -> usize {
    std::mem::size_of::<Decision>()
        + d.session.len()
        + d.cell.len()
        + d.model_sha256.len()
        + d.assignments.len() * std::mem::size_of::<urs_protocol::Assignment>()
}

/// Bytes of decisions that may wait for their manifest at once (16 MiB).
pub const PENDING_BYTES: usize = 16 << 20;

/// Decisions waiting for their manifest, each since a [`urs_bus::Clock::monotonic`] instant.
#[derive(Debug)]
pub struct Pending {
    waiting: Vec<(Decision, Duration)>,
    wait: Duration,
    cap: usize,
    max_bytes: usize,
}

impl Pending {
    /// Decisions wait at most `wait` for their manifest, at most `cap` of them (and
    /// [`PENDING_BYTES`] of them) at once.
    pub fn new(wait: Duration, cap: usize) -> Self {
        Self {
            waiting: Vec::new(),
            wait,
            cap,
            max_bytes: PENDING_BYTES,
        }
    }

    /// Bytes of the decisions waiting ([`decision_bytes`]).
    pub fn bytes(&self) -> usize {
        self.waiting.iter().map(|(d, _)| decision_bytes(d)).sum()
    }

    /// Parks a decision that came at `now`. When `cap` already wait, or it would take the
    /// waiting decisions over their byte bound, the decisions that have waited longest make room
    /// and are returned (a real session's decision waits only while its manifest is on its way,
    /// so the longest waiting are the least likely ever to have one: decisions of sessions
    /// nobody announced, sent before it, cannot keep it out). A decision over the byte bound
    /// alone is returned itself, not parked.
    pub fn push(&mut self, decision: Decision, now: Duration) -> Vec<Decision> {
        let bytes = decision_bytes(&decision);
        if bytes > self.max_bytes {
            return vec![decision];
        }
        let mut shed = Vec::new();
        while !self.waiting.is_empty()
            && (self.waiting.len() >= self.cap.max(1) || self.bytes() + bytes > self.max_bytes)
        {
            shed.push(self.waiting.remove(0).0);
        }
        self.waiting.push((decision, now));
        shed
    }

    /// The decisions whose manifest is now known, in the order they came.
    pub fn ready(&mut self, known: &Manifests) -> Vec<Decision> {
        self.take(|d, _| known.contains(&d.session))
    }

    /// The decisions that have waited longer than the limit at `now`, in the order they came.
    pub fn expire(&mut self, now: Duration) -> Vec<Decision> {
        let wait = self.wait;
        self.take(|_, since| now.saturating_sub(since) > wait)
    }

    /// Whether a decision of a session waits.
    pub fn contains(&self, session: &str) -> bool {
        self.waiting.iter().any(|(d, _)| d.session == session)
    }

    /// Decisions waiting.
    pub fn len(&self) -> usize {
        self.waiting.len()
    }

    /// Whether none waits.
    pub fn is_empty(&self) -> bool {
        self.waiting.is_empty()
    }

    fn take(&mut self, pick: impl Fn(&Decision, Duration) -> bool) -> Vec<Decision> {
        let (taken, kept): (Vec<_>, Vec<_>) = self
            .waiting
            .drain(..)
            .partition(|(d, since)| pick(d, *since));
        self.waiting = kept;
        taken.into_iter().map(|(d, _)| d).collect()
    }
}

/// Sessions whose manifest is known and whose decision has not come: each is due to be asked for
/// again `first` after its manifest came, then after twice as long each time up to `max`, and is
/// given up `give_up` after its manifest came; at most `cap` at once (the oldest given up first).
#[derive(Debug)]
pub struct Awaiting {
    /// Session -> (manifest seen at, next ask at, interval).
    sessions: BTreeMap<String, (Duration, Duration, Duration)>,
    order: VecDeque<String>,
    first: Duration,
    max: Duration,
    give_up: Duration,
    cap: usize,
}

impl Awaiting {
    /// Asks first after `first`, then backs off to `max`, gives up after `give_up`; `cap` sessions.
    pub fn new(first: Duration, max: Duration, give_up: Duration, cap: usize) -> Self {
        Self {
            sessions: BTreeMap::new(),
            order: VecDeque::new(),
            first,
            max: max.max(first),
            give_up,
            cap: cap.max(1),
        }
    }

    /// A session whose manifest came at `now` (a session already awaited keeps its times).
    pub fn insert(&mut self, session: &str, now: Duration) {
        if self.sessions.contains_key(session) {
            return;
        }
        self.sessions
            .insert(session.to_string(), (now, now + self.first, self.first));
        self.order.push_back(session.to_string());
        while self.order.len() > self.cap {
            if let Some(old) = self.order.pop_front() {
                self.sessions.remove(&old);
            }
        }
    }

    /// The session's decision (or its end) came: no more asking.
    pub fn remove(&mut self, session: &str) {
        if self.sessions.remove(session).is_some() {
            self.order.retain(|s| s != session);
        }
    }

    /// The sessions due to be asked for at `now`, at most `max_n` (each then due again after
    /// its doubled interval); the sessions past `give_up` are forgotten.
    pub fn due(&mut self, now: Duration, max_n: usize) -> Vec<String> {
        let give_up = self.give_up;
        let expired: Vec<String> = self
            .sessions
            .iter()
            .filter(|(_, (since, _, _))| now.saturating_sub(*since) > give_up)
            .map(|(s, _)| s.clone())
            .collect();
        for s in &expired {
            self.remove(s);
        }
        let mut due = Vec::new();
        for s in &self.order {
            if due.len() >= max_n {
                break;
            }
            if let Some((_, next, interval)) = self.sessions.get_mut(s) {
                if now >= *next {
                    *interval = (*interval * 2).min(self.max);
                    *next = now + *interval;
                    due.push(s.clone());
                }
            }
        }
        due
    }

    /// Sessions awaited.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    /// Whether none is awaited.
    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_core::{Clock, ManualClock};
    use urs_protocol::{ClusteringSpec, Method};

    fn decision(session: &str) -> Decision {
        Decision {
            memory: None,
            session: session.into(),
            cell: "c".into(),
            method: Method::SingleView,
            clustering: ClusteringSpec::default(),
            bins: 1,
            seed: 1,
            model_sha256: "m".into(),
            features_used: 0,
            assignments: Vec::new(),
        }
    }

    fn manifest(session: &str) -> SessionManifest {
        SessionManifest {
            session: session.into(),
            cell: "c".into(),
            created_ns: 1,
            source: "test".into(),
            bins: 1,
            seed: 1,
            clustering: ClusteringSpec::default(),
            objects: Vec::new(),
            feature_space: None,
        }
    }

    #[test]
    fn a_decision_waits_for_its_manifest_exactly_the_configured_time() {
        let clock = ManualClock::new(0);
        let mut p = Pending::new(Duration::from_millis(5_000), 64);
        assert!(p.push(decision("a"), clock.monotonic()).is_empty());
        clock.advance(Duration::from_millis(2_000));
        assert!(p.push(decision("b"), clock.monotonic()).is_empty());
        clock.advance(Duration::from_millis(3_000));
        assert!(
            p.expire(clock.monotonic()).is_empty(),
            "a waited 5 s: not more"
        );
        clock.advance(Duration::from_millis(1));
        let gone: Vec<String> = p
            .expire(clock.monotonic())
            .into_iter()
            .map(|d| d.session)
            .collect();
        assert_eq!(gone, ["a"]);
        // b's manifest comes in time.
        let mut known = Manifests::new(8);
        known.insert(manifest("b"));
        let ready: Vec<String> = p.ready(&known).into_iter().map(|d| d.session).collect();
        assert_eq!(ready, ["b"]);
        assert!(p.is_empty());
        clock.advance(Duration::from_secs(60));
        assert!(p.expire(clock.monotonic()).is_empty());
    }

    #[test]
    fn the_queue_and_the_manifest_cache_are_bounded() {
        let mut p = Pending::new(Duration::from_secs(1), 2);
        assert!(p.push(decision("a"), Duration::ZERO).is_empty());
        assert!(p.push(decision("b"), Duration::ZERO).is_empty());
        // Full: the decision that waited longest makes room for the newest.
        let shed = p.push(decision("c"), Duration::ZERO);
        assert_eq!(
            shed.iter().map(|d| d.session.as_str()).collect::<Vec<_>>(),
            ["a"]
        );
        assert_eq!(p.len(), 2);
        assert!(p.contains("b") && p.contains("c"));
        let mut known = Manifests::new(2);
        for s in ["a", "b", "c"] {
            known.insert(manifest(s));
        }
        assert!(!known.contains("a") && known.contains("b") && known.contains("c"));
    }

    #[test]
    fn the_first_manifest_is_kept_and_a_different_one_is_a_conflict_reported_once() {
        let mut known = Manifests::new(8);
        assert_eq!(known.insert(manifest("s")).0, Learned::New);
        assert_eq!(known.insert(manifest("s")).0, Learned::Duplicate);
        let mut forged = manifest("s");
        forged.created_ns = 2;
        forged.source = "forged".into();
        assert_eq!(
            known.insert(forged.clone()).0,
            Learned::Conflict {
                kept_ns: 1,
                refused_ns: 2,
                first: true
            }
        );
        assert!(matches!(
            known.insert(forged).0,
            Learned::Conflict { first: false, .. }
        ));
        assert_eq!(known.get("s").map(|m| m.source.as_str()), Some("test"));
    }

    #[test]
    fn the_manifest_memory_is_bounded_in_bytes() {
        let size = manifest_bytes(&manifest("a"));
        let mut known = Manifests::with_bytes(100, 3 * size);
        let mut shed = Vec::new();
        for s in ["a", "b", "c", "d", "e"] {
            shed.extend(known.insert(manifest(s)).1);
        }
        assert_eq!(shed, ["a", "b"]);
        assert_eq!(known.len(), 3);
        assert!(known.bytes() <= 3 * size);
    }

    #[test]
    fn awaited_sessions_are_asked_with_backoff_then_given_up() {
        let clock = ManualClock::new(0);
        let s = Duration::from_secs;
        let mut a = Awaiting::new(s(10), s(40), s(100), 8);
        a.insert("x", clock.monotonic());
        assert!(a.due(clock.monotonic(), 8).is_empty());
        clock.advance(s(10));
        assert_eq!(a.due(clock.monotonic(), 8), ["x"]);
        assert!(a.due(clock.monotonic(), 8).is_empty());
        clock.advance(s(19));
        assert!(a.due(clock.monotonic(), 8).is_empty(), "backed off to 20 s");
        clock.advance(s(1));
        assert_eq!(a.due(clock.monotonic(), 8), ["x"]);
        clock.advance(s(40));
        assert_eq!(a.due(clock.monotonic(), 8), ["x"], "at most 40 s apart");
        clock.advance(s(40));
        assert!(
            a.due(clock.monotonic(), 8).is_empty(),
            "given up after 100 s"
        );
        assert!(a.is_empty());
        a.insert("y", clock.monotonic());
        a.remove("y");
        clock.advance(s(10));
        assert!(a.due(clock.monotonic(), 8).is_empty());
        for i in 0..10 {
            a.insert(&format!("z{i}"), clock.monotonic());
        }
        assert_eq!(a.len(), 8);
        clock.advance(s(10));
        assert_eq!(a.due(clock.monotonic(), 3), ["z2", "z3", "z4"]);
    }
}
