//! What every urs state machine shares and no transport needs: the clock it reads (injected, so
//! that timeouts, re-queries and re-dispatch can be driven in simulated time) and the named event
//! counters it bumps. No zenoh, no tokio: the pure cores and the node shells both depend on it.

pub mod clock;
pub mod counters;

pub use clock::{Clock, ManualClock, SharedClock, SystemClock};
pub use counters::Counters;
