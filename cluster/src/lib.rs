//! Clustering for unsupervised robotic sorting (Guérin et al.).
//!
//! * [`agglomerative`] clusters one feature vector per object, like
//!   scikit-learn's `AgglomerativeClustering` (Ward linkage, Euclidean metric
//!   by default).
//! * [`mvec`] is multi-view ensemble clustering: many single-view Ward
//!   partitions, each using one randomly chosen view per object, are combined
//!   through a co-association matrix into a consensus partition with a
//!   per-object confidence.
//! * [`nmi`], [`purity`] and [`adjusted_rand_index`] score a partition
//!   against ground truth, matching scikit-learn.
//!
//! Everything is deterministic: the same input (and seed) gives bit-identical
//! output, and labels are canonical (see [`canonical_labels`]), so that
//! replayed recordings decide exactly as the live run did.

mod agglomerative;
mod constrained;
mod distance;
mod error;
mod labels;
mod linkage;
mod metrics;
mod mvec;

pub mod fixtures;

pub use agglomerative::{agglomerative, agglomerative_precomputed, condensed_index};
pub use constrained::{
    assign_to_bins, assign_to_bins_cancellable, Anchor, BinAssignment, ConstrainedConfig,
    DEFAULT_NEW_KIND_DISTANCE,
};
pub use distance::{agglomerative_blocked, pairwise_distances};
pub use error::{ClusterError, Location};
pub use labels::canonical_labels;
pub use linkage::Linkage;
pub use metrics::{adjusted_rand_index, nmi, purity};
pub use mvec::{mvec, mvec_cancellable, MvecConfig, MvecResult, BLOCKED_FROM_VIEWS};
