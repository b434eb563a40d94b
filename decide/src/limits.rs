//! What one session may ask of a cell: objects, views, partitions, and the work and memory of its
//! decision. A manifest over any of them is refused up front (a [`urs_protocol::SessionError`]
//! with code `invalid_input` and the numbers), so no session can keep consensus busy for hours
//! or exhaust its memory while the others wait.

use std::fmt;

use urs_protocol::{Method, SessionManifest};

/// The limits of one session, set per cell (consensus's configuration).
///
/// The defaults accept the bundled sample (28 objects x 4 views, MVEC N = 1000), the committed
/// recordings, COIL-20-sized sessions (1440 objects, one view; or MVEC at N = 1000) and refuse
/// what would take consensus minutes or more (4096 objects at N = 1000 took ~8 min on one core).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionLimits {
    /// Objects in one session (default 4096, the protocol's own cap).
    pub max_objects: usize,
    /// Views of one object (default 64, the protocol's own cap).
    pub max_views: u32,
    /// Views (frames) of the whole session: MVEC keeps the distance of every pair of them,
    /// frames x (frames - 1) / 2 x 8 bytes (default 8192, 268 MB).
    pub max_frames: usize,
    /// MVEC partitions N (default 100 000, the protocol's own cap).
    pub max_partitions: u32,
    /// Work of one MVEC decision, in object pairs clustered: N x objects x (objects - 1) / 2
    /// (default 2e9: about 36 s on two cores at 5.6e7 pairs/s, measured with 300 objects; larger
    /// sessions are slower per pair, 4096 objects at N = 1000 (8.4e9) took ~8 min; the bundled
    /// sample is 3.8e5, 1440 objects at N = 1000 1.0e9).
    pub max_mvec_pairs: u64,
    /// Memory of one decision, bytes, as estimated by [`DecisionCost`] (default 1 GiB).
    pub max_decision_bytes: u64,
}

impl Default for SessionLimits {
    fn default() -> Self {
        Self {
            max_objects: urs_protocol::limits::MAX_OBJECTS,
            max_views: urs_protocol::limits::MAX_VIEWS,
            max_frames: 8192,
            max_partitions: urs_protocol::limits::MAX_PARTITIONS,
            max_mvec_pairs: 2_000_000_000,
            max_decision_bytes: 1 << 30,
        }
    }
}

/// What deciding a session costs: the numbers the limits are checked against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecisionCost {
    /// Objects.
    pub objects: u64,
    /// Views of all objects.
    pub frames: u64,
    /// Most views of one object.
    pub max_views: u32,
    /// MVEC partitions (0 for a single-view decision).
    pub partitions: u64,
    /// Object pairs clustered: N x objects x (objects - 1) / 2 for MVEC, one clustering for a
    /// single view.
    pub pairs: u64,
    /// Memory, bytes: the random draws (N x objects x 8), the view distances
    /// (frames x (frames - 1) / 2 x 8) and one object-distance matrix, or for a single view the
    /// object-distance matrix alone.
    pub bytes: u64,
}

impl DecisionCost {
    /// The cost of deciding `manifest` (saturating: a lying manifest cannot overflow it).
    pub fn of(manifest: &SessionManifest) -> Self {
        let objects = manifest.objects.len() as u64;
        let frames: u64 = manifest.objects.iter().map(|o| u64::from(o.views)).sum();
        let max_views = manifest.objects.iter().map(|o| o.views).max().unwrap_or(0);
        let object_pairs = objects.saturating_mul(objects.saturating_sub(1)) / 2;
        let (partitions, pairs, bytes) = match manifest.resolved_method() {
            Method::Mvec => {
                let n = u64::from(manifest.clustering.partitions);
                let draws = n.saturating_mul(objects).saturating_mul(8);
                let views = frames.saturating_mul(frames.saturating_sub(1)) / 2 * 8;
                (
                    n,
                    n.saturating_mul(object_pairs),
                    draws
                        .saturating_add(views)
                        .saturating_add(object_pairs.saturating_mul(16)),
                )
            }
            Method::SingleView | Method::Auto => (0, object_pairs, object_pairs.saturating_mul(8)),
        };
        Self {
            objects,
            frames,
            max_views,
            partitions,
            pairs,
            bytes,
        }
    }
}

/// A manifest over one of the cell's [`SessionLimits`]: its reason names the numbers.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OverLimit {
    /// Too many objects.
    #[error("{objects} objects, over this cell's limit of {limit} per session (consensus --max-objects)")]
    Objects {
        /// Objects asked for.
        objects: u64,
        /// The limit.
        limit: usize,
    },
    /// An object with too many views.
    #[error("an object with {views} views, over this cell's limit of {limit} per object (consensus --max-views)")]
    Views {
        /// Most views of one object.
        views: u32,
        /// The limit.
        limit: u32,
    },
    /// Too many views in all.
    #[error("{frames} views in all, over this cell's limit of {limit} per session (consensus --max-frames)")]
    Frames {
        /// Views asked for.
        frames: u64,
        /// The limit.
        limit: usize,
    },
    /// Too many MVEC partitions.
    #[error("MVEC N = {partitions} partitions, over this cell's limit of {limit} (consensus --max-partitions)")]
    Partitions {
        /// Partitions asked for.
        partitions: u64,
        /// The limit.
        limit: u32,
    },
    /// Too much clustering work.
    #[error(
        "{objects} objects x {partitions} partitions = {} object-partitions, {} object pairs clustered, over this cell's limit of {} (consensus --max-mvec-pairs)",
        Sci(objects.saturating_mul(*partitions)), Sci(*pairs), Sci(*limit)
    )]
    Work {
        /// Objects.
        objects: u64,
        /// Partitions.
        partitions: u64,
        /// Object pairs clustered.
        pairs: u64,
        /// The limit.
        limit: u64,
    },
    /// Too much memory.
    #[error(
        "the decision needs about {} bytes ({objects} objects x {partitions} partitions x 8 of draws, {frames} views' pairwise distances), over this cell's limit of {} (consensus --max-decision-bytes)",
        Sci(*bytes), Sci(*limit)
    )]
    Memory {
        /// Objects.
        objects: u64,
        /// Views in all.
        frames: u64,
        /// Partitions.
        partitions: u64,
        /// Bytes estimated.
        bytes: u64,
        /// The limit.
        limit: u64,
    },
}

/// A number in scientific notation with two significant digits (`2.0e8`).
struct Sci(u64);

impl fmt::Display for Sci {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0 < 10_000 {
            write!(f, "{}", self.0)
        } else {
            write!(f, "{:.1e}", self.0 as f64)
        }
    }
}

impl SessionLimits {
    /// Whether `manifest` fits; the first limit it is over otherwise.
    pub fn check(&self, manifest: &SessionManifest) -> Result<DecisionCost, OverLimit> {
        let cost = DecisionCost::of(manifest);
        if cost.objects > self.max_objects as u64 {
            return Err(OverLimit::Objects {
                objects: cost.objects,
                limit: self.max_objects,
            });
        }
        if cost.max_views > self.max_views {
            return Err(OverLimit::Views {
                views: cost.max_views,
                limit: self.max_views,
            });
        }
        if cost.frames > self.max_frames as u64 {
            return Err(OverLimit::Frames {
                frames: cost.frames,
                limit: self.max_frames,
            });
        }
        if cost.partitions > u64::from(self.max_partitions) {
            return Err(OverLimit::Partitions {
                partitions: cost.partitions,
                limit: self.max_partitions,
            });
        }
        if cost.partitions > 0 && cost.pairs > self.max_mvec_pairs {
            return Err(OverLimit::Work {
                objects: cost.objects,
                partitions: cost.partitions,
                pairs: cost.pairs,
                limit: self.max_mvec_pairs,
            });
        }
        if cost.bytes > self.max_decision_bytes {
            return Err(OverLimit::Memory {
                objects: cost.objects,
                frames: cost.frames,
                partitions: cost.partitions,
                bytes: cost.bytes,
                limit: self.max_decision_bytes,
            });
        }
        Ok(cost)
    }
}
