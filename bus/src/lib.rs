//! What every urs node does with Zenoh: open a session from one shared set of options, publish a
//! message so that it is never silently dropped (and retry when Zenoh refuses), announce its
//! presence and its configuration, and stop on a signal. The clock and the counters live in
//! `urs-core` (no transport needed) and are re-exported here for the node shells.

pub mod announce_config;
pub mod config;
pub mod error;
pub mod log;
pub mod presence;
pub mod publish;
pub mod query;
pub mod signal;
pub mod task;

pub use announce_config::{announce_config, node_config, ConfigAnnouncement};
pub use config::{free_loopback_port, open, BusConfig, Mode, DEFAULT_LEASE_MS};
pub use error::BusError;
pub use log::{init_tracing, init_tracing_with};
pub use presence::{announce, roles, wait_for_roles};
pub use publish::{
    publish, publish_bytes, publish_bytes_with_retry, publish_with_retry, RetryPolicy,
};
pub use query::{query_remote, QueryBounds, QueryReplies};
pub use signal::{
    close_within, ctrl_c_or_term, shutdown_pair, stop_on_signal, Shutdown, ShutdownTrigger,
    CLOSE_WITHIN,
};
pub use task::AbortOnDrop;
pub use urs_core::{Clock, Counters, ManualClock, SharedClock, SystemClock};
pub use zenoh;
