//! Named event counters of a node (`frames_rejected`, `unknown_session`, ...), shared between its
//! tasks and readable by tests, `urs watch` and the demo.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// A set of named counters; clones share the same values.
#[derive(Debug, Clone, Default)]
pub struct Counters {
    inner: Arc<Mutex<BTreeMap<&'static str, Arc<AtomicU64>>>>,
}

impl Counters {
    fn slot(&self, name: &'static str) -> Arc<AtomicU64> {
        // A poisoned lock only means another thread panicked mid-insert; the map is still usable.
        let mut map = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        map.entry(name).or_default().clone()
    }

    /// Adds one to a counter.
    pub fn incr(&self, name: &'static str) {
        self.add(name, 1);
    }

    /// Adds `n` to a counter.
    pub fn add(&self, name: &'static str, n: u64) {
        self.slot(name).fetch_add(n, Ordering::Relaxed);
    }

    /// The value of a counter (0 if never touched).
    pub fn get(&self, name: &'static str) -> u64 {
        self.slot(name).load(Ordering::Relaxed)
    }

    /// All counters, sorted by name.
    pub fn snapshot(&self) -> BTreeMap<String, u64> {
        let map = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        map.iter()
            .map(|(k, v)| (k.to_string(), v.load(Ordering::Relaxed)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_values() {
        let a = Counters::default();
        let b = a.clone();
        a.incr("x");
        b.add("x", 2);
        assert_eq!(a.get("x"), 3);
        assert_eq!(b.snapshot().get("x"), Some(&3));
        assert_eq!(a.get("never"), 0);
    }
}
