//! The time source of a state machine: the system clocks in production, a clock that moves only
//! when told to in tests and replays.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// A clock: wall time (for timestamps that travel in messages) and monotonic time (for every
/// timeout and deadline; it never goes backwards).
pub trait Clock: Send + Sync + std::fmt::Debug {
    /// Nanoseconds since the Unix epoch.
    fn now_ns(&self) -> u64;
    /// Time since an arbitrary, fixed origin of this clock; never decreases.
    fn monotonic(&self) -> Duration;
}

/// A clock shared by the tasks of a node.
pub type SharedClock = Arc<dyn Clock>;

/// The system's real-time and monotonic clocks.
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemClock;

fn origin() -> Instant {
    static ORIGIN: OnceLock<Instant> = OnceLock::new();
    *ORIGIN.get_or_init(Instant::now)
}

impl SystemClock {
    /// The system clock, shared.
    pub fn shared() -> SharedClock {
        Arc::new(SystemClock)
    }
}

impl Clock for SystemClock {
    fn now_ns(&self) -> u64 {
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0)
    }

    fn monotonic(&self) -> Duration {
        origin().elapsed()
    }
}

/// A clock that only moves when told to (tests, deterministic replays). Wall and monotonic time
/// move together.
#[derive(Debug, Default)]
pub struct ManualClock {
    wall_ns: AtomicU64,
    mono_ns: AtomicU64,
}

impl ManualClock {
    /// A clock whose wall time reads `start_ns` and whose monotonic time reads zero.
    pub fn new(start_ns: u64) -> Self {
        Self {
            wall_ns: AtomicU64::new(start_ns),
            mono_ns: AtomicU64::new(0),
        }
    }

    /// Moves the clock forward.
    pub fn advance(&self, by: Duration) {
        let ns = u64::try_from(by.as_nanos()).unwrap_or(u64::MAX);
        self.wall_ns.fetch_add(ns, Ordering::Relaxed);
        self.mono_ns.fetch_add(ns, Ordering::Relaxed);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.wall_ns.load(Ordering::Relaxed)
    }

    fn monotonic(&self) -> Duration {
        Duration::from_nanos(self.mono_ns.load(Ordering::Relaxed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::new(1_000);
        assert_eq!(c.now_ns(), 1_000);
        assert_eq!(c.monotonic(), Duration::ZERO);
        c.advance(Duration::from_millis(5));
        assert_eq!(c.now_ns(), 1_000 + 5_000_000);
        assert_eq!(c.monotonic(), Duration::from_millis(5));
    }

    #[test]
    fn system_monotonic_never_decreases() {
        let c = SystemClock;
        let a = c.monotonic();
        let b = c.monotonic();
        assert!(b >= a);
        assert!(c.now_ns() > 1_600_000_000_000_000_000);
    }
}
