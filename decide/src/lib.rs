//! The decision of a sorting session, without I/O: what consensus runs live and `urs verify`
//! re-runs from a recording.
//!
//! * [`decide`] turns a manifest and its features into a [`urs_protocol::Decision`]: single-view
//!   agglomerative clustering or MVEC, seeded from the manifest, deterministic bit for bit.
//! * [`SessionTable`] gathers a session's inputs as they arrive (manifest, features, rejections,
//!   in any order, with duplicates and late messages) and says, as [`Action`]s, when a session is
//!   ready to decide, has timed out, or should be asked for again. It reads an injected
//!   [`urs_core::Clock`], so its timeouts are tested in simulated time.

mod decision;
mod table;

pub use decision::{decide, decide_cancellable, DecideError, InvalidInput};
pub use table::{
    counters, Action, Ready, SessionTable, TableConfig, FINISHED_MEMORY, ORPHAN_FEATURES_LIMIT,
};
