//! Decided sessions served for a while: an arm-bridge that was down when a decision went out
//! asks `urs/<cell>/session/<s>/**` (or just `.../decision`) and gets the session's manifest and
//! decision from here, as camera-edge serves the sessions it still runs; and the first error
//! published for such a session afterwards (camera-edge gave up on it, a conflicting manifest),
//! so that a bridge that was down then gives the session up instead of resuming it.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use urs_core::SharedClock;

/// Most decided sessions kept, whatever their age.
pub const SERVED_LIMIT: usize = 1024;

/// One decided session, encoded as it went out: (key, bytes) of its manifest and its decision,
/// then of the first error heard for it, if any.
#[derive(Debug, Clone)]
struct Entry {
    at: Duration,
    items: Vec<(String, Vec<u8>)>,
}

/// The decided sessions of the last `retention`, shared with the queryable's callback.
#[derive(Debug, Clone)]
pub struct Served {
    inner: Arc<Mutex<Inner>>,
    clock: SharedClock,
    retention: Duration,
}

#[derive(Debug, Default)]
struct Inner {
    entries: BTreeMap<String, Entry>,
    order: VecDeque<String>,
}

impl Served {
    /// An empty store keeping sessions for `retention` (by `clock`'s monotonic time).
    pub fn new(clock: SharedClock, retention: Duration) -> Self {
        Self {
            inner: Arc::default(),
            clock,
            retention,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A poisoned lock only means a panic elsewhere mid-update; the map is still usable.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Keeps a decided session's manifest and decision (keys and encoded bytes).
    pub fn insert(&self, session: &str, manifest: (String, Vec<u8>), decision: (String, Vec<u8>)) {
        let now = self.clock.monotonic();
        let mut inner = self.lock();
        if inner
            .entries
            .insert(
                session.to_string(),
                Entry {
                    at: now,
                    items: vec![manifest, decision],
                },
            )
            .is_none()
        {
            inner.order.push_back(session.to_string());
        }
        self.prune(&mut inner, now);
    }

    /// Keeps the first error heard for a session still served (key and encoded bytes);
    /// returns whether it was kept. An error of a session not served, or a second one, is not.
    pub fn insert_error(&self, session: &str, error: (String, Vec<u8>)) -> bool {
        let now = self.clock.monotonic();
        let mut inner = self.lock();
        self.prune(&mut inner, now);
        match inner.entries.get_mut(session) {
            Some(e) if e.items.len() == 2 => {
                e.items.push(error);
                true
            }
            _ => false,
        }
    }

    fn prune(&self, inner: &mut Inner, now: Duration) {
        while let Some(oldest) = inner.order.front() {
            let expired = inner
                .entries
                .get(oldest)
                .is_none_or(|e| now.saturating_sub(e.at) > self.retention);
            if !expired && inner.order.len() <= SERVED_LIMIT {
                break;
            }
            if let Some(old) = inner.order.pop_front() {
                inner.entries.remove(&old);
            }
        }
    }

    /// Every (key, bytes) still served whose key `matches` accepts.
    pub fn matching(&self, matches: impl Fn(&str) -> bool) -> Vec<(String, Vec<u8>)> {
        let now = self.clock.monotonic();
        let mut inner = self.lock();
        self.prune(&mut inner, now);
        inner
            .entries
            .values()
            .flat_map(|e| e.items.iter())
            .filter(|(key, _)| matches(key))
            .cloned()
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_core::ManualClock;

    fn item(key: &str) -> (String, Vec<u8>) {
        (key.to_string(), key.as_bytes().to_vec())
    }

    #[test]
    fn sessions_are_served_for_their_retention_then_forgotten() {
        let clock = Arc::new(ManualClock::new(0));
        let served = Served::new(clock.clone(), Duration::from_secs(10));
        served.insert("a", item("a/manifest"), item("a/decision"));
        clock.advance(Duration::from_secs(6));
        served.insert("b", item("b/manifest"), item("b/decision"));
        assert_eq!(served.matching(|_| true).len(), 4);
        assert_eq!(
            served.matching(|k| k.ends_with("decision")),
            vec![item("a/decision"), item("b/decision")]
        );
        clock.advance(Duration::from_secs(5));
        assert_eq!(
            served.matching(|_| true),
            vec![item("b/manifest"), item("b/decision")]
        );
        clock.advance(Duration::from_secs(6));
        assert!(served.matching(|_| true).is_empty());
    }

    #[test]
    fn the_first_error_of_a_served_session_is_served_with_it() {
        let clock = Arc::new(ManualClock::new(0));
        let served = Served::new(clock.clone(), Duration::from_secs(10));
        assert!(!served.insert_error("a", item("a/error")));
        served.insert("a", item("a/manifest"), item("a/decision"));
        assert!(served.insert_error("a", item("a/error")));
        assert!(!served.insert_error("a", item("a/error2")));
        assert_eq!(
            served.matching(|k| k.starts_with("a/")),
            vec![item("a/manifest"), item("a/decision"), item("a/error")]
        );
        clock.advance(Duration::from_secs(11));
        assert!(!served.insert_error("a", item("a/error")));
        assert!(served.matching(|_| true).is_empty());
    }
}
