//! Why a message breaks a rule of its type: the error of [`crate::Message::validate`], one
//! variant per kind of check, with the offending numbers as fields.

use crate::limits::{
    MAX_BINS, MAX_CONFIG_JSON_BYTES, MAX_FEATURE_DIM, MAX_IMAGE_BYTES, MAX_IMAGE_SIDE, MAX_OBJECTS,
    MAX_PARTITIONS, MAX_TEXT_LEN, MAX_VIEWS,
};
use crate::messages::{Pose, Roi, MAX_COMMAND_WAYPOINTS};
use crate::KeyError;

/// A rule of a message type that a value breaks (a limit, a consistency check). Wrapped, with
/// the message kind, in [`crate::ProtocolError::Invalid`] by [`crate::encode`] and
/// [`crate::decode`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Invalid {
    /// An identifier (session, cell, worker, arm, ...) that cannot be a key segment.
    #[error(transparent)]
    Id(#[from] KeyError),
    /// A free-text field longer than [`MAX_TEXT_LEN`] bytes.
    #[error("{what} is {len} bytes (limit {MAX_TEXT_LEN})")]
    TextTooLong {
        /// The field.
        what: &'static str,
        /// Its length, bytes.
        len: usize,
    },
    /// A pose with a NaN or infinite coordinate.
    #[error("{what} has a non-finite coordinate: {pose:?}")]
    NonFinitePose {
        /// The pose (`pick pose`, `camera pose`, ...).
        what: &'static str,
        /// Its value.
        pose: Pose,
    },
    /// An object of a manifest whose pick pose has a NaN or infinite coordinate.
    #[error("pose of object {object} has a non-finite coordinate: {pose:?}")]
    NonFiniteObjectPose {
        /// Object id.
        object: u32,
        /// Its pose.
        pose: Pose,
    },
    /// A manifest with no object or more than [`MAX_OBJECTS`].
    #[error("{count} objects (1 to {MAX_OBJECTS} allowed)")]
    ObjectCount {
        /// Objects listed.
        count: usize,
    },
    /// A manifest asking for no bin or more than [`MAX_BINS`]. (More bins than objects is fine: a
    /// small batch of a shift goes into the cell's bins, some of which stay empty.)
    #[error("{bins} bins for {objects} objects (1 to {MAX_BINS} allowed)")]
    ManifestBins {
        /// Bins asked for.
        bins: u32,
        /// Objects listed.
        objects: usize,
    },
    /// A manifest asking for no MVEC partition or more than [`MAX_PARTITIONS`].
    #[error("{partitions} MVEC partitions (1 to {MAX_PARTITIONS} allowed)")]
    Partitions {
        /// Partitions asked for.
        partitions: u32,
    },
    /// An object id listed twice in a manifest.
    #[error("object {object} listed twice")]
    DuplicateObject {
        /// Object id.
        object: u32,
    },
    /// An object with no view or more than [`MAX_VIEWS`].
    #[error("object {object} has {views} views (1 to {MAX_VIEWS} allowed)")]
    ViewCount {
        /// Object id.
        object: u32,
        /// Views listed.
        views: u32,
    },
    /// An empty image or one over [`MAX_IMAGE_BYTES`].
    #[error("image of {len} bytes (1 to {MAX_IMAGE_BYTES} allowed)")]
    ImageBytes {
        /// Bytes of the encoded image.
        len: usize,
    },
    /// An image side of 0 or over [`MAX_IMAGE_SIDE`] pixels.
    #[error("image size {width}x{height} (1 to {MAX_IMAGE_SIDE} per side allowed)")]
    ImageSize {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// A region of interest that is empty or reaches outside its image.
    #[error(
        "region {}x{} at ({}, {}) is empty or outside the {width}x{height} image",
        roi.width, roi.height, roi.x, roi.y
    )]
    RoiOutside {
        /// The region.
        roi: Roi,
        /// Image width, pixels.
        width: u32,
        /// Image height, pixels.
        height: u32,
    },
    /// A feature vector whose `dim` is not its length.
    #[error("dim says {dim} but {values} values were sent")]
    DimMismatch {
        /// The `dim` field.
        dim: u32,
        /// Values sent.
        values: usize,
    },
    /// A feature vector that is empty or longer than [`MAX_FEATURE_DIM`].
    #[error("dimension {dim} (1 to {MAX_FEATURE_DIM} allowed)")]
    Dimension {
        /// Values sent.
        dim: usize,
    },
    /// A NaN or infinite feature value.
    #[error("value {index} is not finite ({value})")]
    NonFiniteValue {
        /// Index of the first such value.
        index: usize,
        /// The value.
        value: f32,
    },
    /// A decision with no bin or more than [`MAX_BINS`].
    #[error("{bins} bins (1 to {MAX_BINS} allowed)")]
    DecisionBins {
        /// Bins of the decision.
        bins: u32,
    },
    /// A decision with no assignment or more than [`MAX_OBJECTS`].
    #[error("{count} assignments")]
    AssignmentCount {
        /// Assignments listed.
        count: usize,
    },
    /// An object assigned twice in a decision.
    #[error("object {object} assigned twice")]
    DuplicateAssignment {
        /// Object id.
        object: u32,
    },
    /// An object assigned to a bin the decision does not have.
    #[error("object {object} in bin {bin} but there are {bins} bins")]
    BinOutOfRange {
        /// Object id.
        object: u32,
        /// Its bin.
        bin: u32,
        /// Bins of the decision.
        bins: u32,
    },
    /// A confidence outside [0, 1] (or NaN).
    #[error("object {object} has confidence {confidence} outside [0, 1]")]
    Confidence {
        /// Object id.
        object: u32,
        /// Its confidence.
        confidence: f64,
    },
    /// A session error listing more missing views than a session can have.
    #[error("{count} missing views listed")]
    MissingViews {
        /// Views listed.
        count: usize,
    },
    /// An arm command with more than [`MAX_COMMAND_WAYPOINTS`] joint targets.
    #[error("{count} joint targets, at most {MAX_COMMAND_WAYPOINTS}")]
    Waypoints {
        /// Joint targets listed.
        count: usize,
    },
    /// A NaN or infinite joint angle.
    #[error("a {what} is not finite")]
    NonFiniteJoint {
        /// `joint target` (a command) or `joint angle` (a report).
        what: &'static str,
    },
    /// A node configuration over [`MAX_CONFIG_JSON_BYTES`].
    #[error("configuration is {len} bytes (limit {MAX_CONFIG_JSON_BYTES})")]
    ConfigTooLarge {
        /// Bytes of the JSON.
        len: usize,
    },
    /// A bin memory with no bin or more than [`MAX_BINS`] (or an emptied bin it does not have).
    #[error("a bin memory of {bins} bins (1 to {MAX_BINS} allowed)")]
    MemoryBins {
        /// Bins of the memory.
        bins: usize,
    },
    /// A bin listing more sessions than [`crate::MAX_BIN_SESSIONS`].
    #[error(
        "bin {bin} lists {sessions} sessions (limit {})",
        crate::MAX_BIN_SESSIONS
    )]
    MemorySessions {
        /// The bin.
        bin: usize,
        /// Sessions listed.
        sessions: usize,
    },
    /// A bin's centroid whose size disagrees with its items or with the other bins'.
    #[error("bin {bin}'s centroid has {dim} values, not what its items and the other bins say")]
    MemoryCentroid {
        /// The bin.
        bin: usize,
        /// Values of its centroid.
        dim: usize,
    },
    /// Centroids over [`crate::MAX_MEMORY_CENTROID_VALUES`] values in all.
    #[error(
        "the bin memory's centroids hold {values} values (limit {})",
        crate::MAX_MEMORY_CENTROID_VALUES
    )]
    MemoryTooLarge {
        /// Values in all.
        values: usize,
    },
}
