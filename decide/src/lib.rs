//! The decision of a sorting session, without I/O: what consensus runs live and `urs verify`
//! re-runs from a recording.
//!
//! * [`decide`] turns a manifest and its features into a [`urs_protocol::Decision`]: single-view
//!   agglomerative clustering or MVEC, seeded from the manifest, deterministic bit for bit.
//! * [`SessionTable`] gathers a session's inputs as they arrive (manifest, features, acceptances,
//!   in any order, with duplicates and late messages) and says, as [`Action`]s, when a session is
//!   ready to decide, has timed out, or should be asked for again. It reads an injected
//!   [`urs_core::Clock`], so its timeouts are tested in simulated time. Session ids are unique
//!   per cell: a different manifest under a finished session's id is refused ([`refused_reuse`]
//!   tells such a refusal from a failure), and the finished ids ([`Finished`]) can be kept on
//!   disk by the node so that the memory survives a restart.
//! * [`SessionLimits`] bound what one session may ask (objects, views, partitions, the work and
//!   memory of its decision, [`DecisionCost`]); a manifest over them fails up front.
//! * [`shift::Shift`]: a cell's bin memory across sessions (a shift, not a session), and
//!   [`shift::decide_with_anchors`], the decision of a session together with it.

mod decision;
mod limits;
pub mod memory;
pub mod shift;
mod table;

pub use decision::{decide, decide_cancellable, DecideError, InvalidInput};
pub use limits::{DecisionCost, OverLimit, SessionLimits};
pub use table::{
    counters, feature_bytes, manifest_digest, refused_reuse, Action, Finished, Outcome, Ready,
    SessionTable, TableConfig, ASKED_INTERVAL, ASKED_PER_INTERVAL, DEFAULT_MAX_FEATURE_BYTES,
    DEFAULT_MAX_ORPHAN_BYTES, FINISHED_MEMORY, IDLE_MANIFEST_GRACE, MAX_CANDIDATES, MAX_SPACES,
    ORPHAN_FEATURES_LIMIT, REUSED_ID_PREFIX,
};
