use std::fmt;

/// Where in the input a bad feature value was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Location {
    /// Index of the object.
    pub object: usize,
    /// Index of the view within the object, for multi-view input.
    pub view: Option<usize>,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.view {
            Some(view) => write!(f, "object {}, view {}", self.object, view),
            None => write!(f, "object {}", self.object),
        }
    }
}

/// Everything that can be wrong with the input of this crate's functions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClusterError {
    /// There is nothing to cluster or score.
    #[error("empty input: {what}")]
    EmptyInput {
        /// What was empty.
        what: &'static str,
    },
    /// The requested number of clusters is 0 or larger than the number of objects.
    #[error(
        "invalid number of clusters k = {k}: it must be between 1 and the number of objects ({n})"
    )]
    InvalidK {
        /// Requested number of clusters.
        k: usize,
        /// Number of objects.
        n: usize,
    },
    /// A feature vector's length differs from the first one's.
    #[error("feature dimension mismatch at {location}: expected {expected} (the dimension of the first feature vector), found {found}")]
    DimensionMismatch {
        /// The offending feature vector.
        location: Location,
        /// Dimension of the first feature vector.
        expected: usize,
        /// Dimension of the offending one.
        found: usize,
    },
    /// Feature vectors have no components at all.
    #[error("feature vectors have dimension 0 (at {location})")]
    ZeroDimension {
        /// The first feature vector.
        location: Location,
    },
    /// A feature component is NaN or infinite.
    #[error("non-finite feature value {value} at {location}, component {component}")]
    NonFinite {
        /// The offending feature vector.
        location: Location,
        /// Index of the component within the vector.
        component: usize,
        /// The value itself.
        value: f32,
    },
    /// An object has no views, so MVEC cannot pick one.
    #[error("object {object} has no views")]
    NoViews {
        /// Index of the object.
        object: usize,
    },
    /// The two labelings of a metric cover a different number of objects.
    #[error(
        "label length mismatch: labels_true has {true_len} entries, labels_pred has {pred_len}"
    )]
    LabelLengthMismatch {
        /// Length of `labels_true`.
        true_len: usize,
        /// Length of `labels_pred`.
        pred_len: usize,
    },
    /// MVEC was asked for zero partitions.
    #[error("MVEC needs at least one partition (partitions = 0)")]
    ZeroPartitions,
    /// A condensed distance matrix has the wrong length for `n`.
    #[error(
        "condensed distance matrix has {len} entries, expected n*(n-1)/2 = {expected} for n = {n}"
    )]
    CondensedLength {
        /// Actual length.
        len: usize,
        /// Expected length.
        expected: usize,
        /// Number of objects.
        n: usize,
    },
    /// A precomputed distance is NaN, infinite, negative or too large.
    #[error("invalid distance {value} between objects {i} and {j}: distances must be finite, >= 0 and <= 1e100")]
    InvalidDistance {
        /// First object (the smaller index).
        i: usize,
        /// Second object.
        j: usize,
        /// The value itself.
        value: f64,
    },
    /// The computation was cancelled by its caller (see [`crate::mvec_cancellable`]).
    #[error("cancelled")]
    Cancelled,
    /// A bin of [`crate::assign_to_bins`] is out of range, given twice, holds no items or has
    /// another dimension than the features.
    #[error("invalid bin anchor {bin}: bins are 0..{k}, each at most once, with at least one item of the features' dimension")]
    InvalidAnchor {
        /// The anchor's bin.
        bin: usize,
        /// Number of bins.
        k: usize,
    },
}
