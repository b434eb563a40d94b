//! Decisions that came before their session's manifest wait here for it, a bounded time on the
//! injected clock; and the manifests the bridge knows, the newest [`Manifests::new`]`(cap)`.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use urs_protocol::{Decision, SessionManifest};

/// The manifests seen, by session id, forgetting the oldest beyond a cap.
#[derive(Debug, Default)]
pub struct Manifests {
    known: BTreeMap<String, SessionManifest>,
    order: VecDeque<String>,
    cap: usize,
}

impl Manifests {
    /// Remembers at most `cap` manifests.
    pub fn new(cap: usize) -> Self {
        Self {
            cap: cap.max(1),
            ..Self::default()
        }
    }

    /// Remembers a manifest (a newer copy replaces the older one).
    pub fn insert(&mut self, m: SessionManifest) {
        let id = m.session.clone();
        if self.known.insert(id.clone(), m).is_none() {
            self.order.push_back(id);
        }
        while self.order.len() > self.cap {
            if let Some(old) = self.order.pop_front() {
                self.known.remove(&old);
            }
        }
    }

    /// The manifest of a session.
    pub fn get(&self, session: &str) -> Option<&SessionManifest> {
        self.known.get(session)
    }

    /// Whether the manifest of a session is known.
    pub fn contains(&self, session: &str) -> bool {
        self.known.contains_key(session)
    }
}

/// Decisions waiting for their manifest, each since a [`urs_bus::Clock::monotonic`] instant.
#[derive(Debug)]
pub struct Pending {
    waiting: Vec<(Decision, Duration)>,
    wait: Duration,
    cap: usize,
}

impl Pending {
    /// Decisions wait at most `wait` for their manifest, at most `cap` of them at once.
    pub fn new(wait: Duration, cap: usize) -> Self {
        Self {
            waiting: Vec::new(),
            wait,
            cap,
        }
    }

    /// Parks a decision that came at `now`; `false` (not parked) when `cap` already wait.
    pub fn push(&mut self, decision: Decision, now: Duration) -> bool {
        if self.waiting.len() >= self.cap {
            return false;
        }
        self.waiting.push((decision, now));
        true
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

#[cfg(test)]
mod tests {
    use super::*;
    use urs_core::{Clock, ManualClock};
    use urs_protocol::{ClusteringSpec, Method};

    fn decision(session: &str) -> Decision {
        Decision {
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
        }
    }

    #[test]
    fn a_decision_waits_for_its_manifest_exactly_the_configured_time() {
        let clock = ManualClock::new(0);
        let mut p = Pending::new(Duration::from_millis(5_000), 64);
        assert!(p.push(decision("a"), clock.monotonic()));
        clock.advance(Duration::from_millis(2_000));
        assert!(p.push(decision("b"), clock.monotonic()));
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
        assert!(p.push(decision("a"), Duration::ZERO));
        assert!(p.push(decision("b"), Duration::ZERO));
        assert!(!p.push(decision("c"), Duration::ZERO));
        assert_eq!(p.len(), 2);
        let mut known = Manifests::new(2);
        for s in ["a", "b", "c"] {
            known.insert(manifest(s));
        }
        assert!(!known.contains("a") && known.contains("b") && known.contains("c"));
    }
}
