use std::sync::atomic::{AtomicBool, Ordering};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::agglomerative::{check_k, check_vectors, condensed_index, pairwise, Engine};
use crate::{ClusterError, Linkage, Location};

/// From this many views in all, the views' distances are [`crate::pairwise_distances`]'s blocked
/// matrix product rather than the exact per-pair sum (at 1000 objects x 4 views: ~1 s instead of
/// ~5 s on one core). Below it, which covers every session of up to 255 objects x 4 views, the
/// arithmetic is the per-pair sum, bit for bit as before.
pub const BLOCKED_FROM_VIEWS: usize = 1024;

/// Settings of multi-view ensemble clustering.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct MvecConfig {
    /// Number N of single-view partitions in the ensemble (the paper uses 1000).
    pub partitions: usize,
    /// Linkage used to cluster each single-view draw.
    pub view_linkage: Linkage,
    /// Linkage used on the co-association distances `1 - CA` for the consensus.
    pub consensus_linkage: Linkage,
    /// Seed of the ChaCha8 generator that picks the views.
    pub seed: u64,
}

impl Default for MvecConfig {
    /// N = 1000, Ward for the views and for the consensus (urs's one default linkage), seed 0.
    fn default() -> Self {
        MvecConfig {
            partitions: 1000,
            view_linkage: Linkage::Ward,
            consensus_linkage: Linkage::Ward,
            seed: 0,
        }
    }
}

/// Outcome of [`mvec`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MvecResult {
    /// Canonical consensus cluster of every object.
    pub labels: Vec<usize>,
    /// Co-association matrix, `n * n` row-major: entry `p * n + q` is the
    /// fraction of partitions that put objects `p` and `q` together.
    pub coassociation: Vec<f64>,
    /// Mean co-association of each object with the other members of its
    /// consensus cluster (1.0 for a singleton), in `[0, 1]`.
    pub confidence: Vec<f64>,
}

/// Multi-view ensemble clustering (MVEC) of `objects` into `k` clusters.
///
/// `objects[i]` holds the feature vectors of the `m_i >= 1` views of object
/// `i`; every vector must have the same dimension.
///
/// The Euclidean distances between all views of all objects are computed once
/// (see [`crate::agglomerative`] for the exact arithmetic; from [`BLOCKED_FROM_VIEWS`] views
/// on, [`crate::pairwise_distances`]'s). Then, with
/// `rng = ChaCha8Rng::seed_from_u64(cfg.seed)`, the views are drawn in exactly
/// this order, one draw per object even when it has a single view:
///
/// ```text
/// for t in 0..cfg.partitions {
///     for i in 0..n {
///         view[i] = rng.random_range(0..m_i);   // rand 0.9, usize range
///     }
///     P_t = cluster the chosen views with cfg.view_linkage into k clusters
/// }
/// ```
///
/// so partition `t` depends on the seed alone. The co-association is
/// `CA[p][q] = #{t : P_t(p) == P_t(q)} / N` (1 on the diagonal), and the
/// consensus is the `cfg.consensus_linkage` clustering of the distances
/// `1 - CA[p][q]` into `k` clusters, with canonical labels.
pub fn mvec(
    objects: &[Vec<&[f32]>],
    k: usize,
    cfg: &MvecConfig,
) -> Result<MvecResult, ClusterError> {
    mvec_cancellable(objects, k, cfg, &AtomicBool::new(false))
}

/// [`mvec`] that gives up with [`ClusterError::Cancelled`] soon after `cancel` is set (it is
/// read before each partition): a node that stops does not wait for a long ensemble. The result,
/// when there is one, is bit for bit [`mvec`]'s.
pub fn mvec_cancellable(
    objects: &[Vec<&[f32]>],
    k: usize,
    cfg: &MvecConfig,
    cancel: &AtomicBool,
) -> Result<MvecResult, ClusterError> {
    let n = objects.len();
    if n == 0 {
        return Err(ClusterError::EmptyInput {
            what: "no objects to cluster",
        });
    }
    if cfg.partitions == 0 {
        return Err(ClusterError::ZeroPartitions);
    }
    check_k(k, n)?;
    if let Some(object) = objects.iter().position(Vec::is_empty) {
        return Err(ClusterError::NoViews { object });
    }
    check_vectors(objects.iter().enumerate().flat_map(|(object, views)| {
        views.iter().enumerate().map(move |(view, v)| {
            (
                Location {
                    object,
                    view: Some(view),
                },
                *v,
            )
        })
    }))?;

    let all_views: Vec<&[f32]> = objects.iter().flatten().copied().collect();
    let total_views = all_views.len();
    let view_distances = if total_views >= BLOCKED_FROM_VIEWS {
        crate::pairwise_distances(&all_views)?
    } else {
        pairwise(&all_views)
    };
    let mut first_view = Vec::with_capacity(n);
    let mut start = 0;
    for views in objects {
        first_view.push(start);
        start += views.len();
    }

    let pairs = n * (n - 1) / 2;
    // Every draw first, in the documented order, so the partitions can then be clustered on any
    // number of threads: the co-association counts are integers, their sum does not depend on
    // how the partitions were split.
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut draws = Vec::with_capacity(cfg.partitions * n);
    for _ in 0..cfg.partitions {
        for (i, views) in objects.iter().enumerate() {
            draws.push(first_view[i] + rng.random_range(0..views.len()));
        }
    }
    let partitions_per_task = cfg
        .partitions
        .div_ceil(rayon::current_num_threads().max(1) * 4);
    let together = draws
        .par_chunks(partitions_per_task.max(1) * n)
        .map(|chunk| {
            let mut engine = Engine::new();
            let mut condensed = vec![0.0f64; pairs];
            let mut labels = Vec::with_capacity(n);
            let mut together = vec![0usize; pairs];
            for chosen in chunk.chunks_exact(n) {
                if cancel.load(Ordering::Relaxed) {
                    break;
                }
                let mut idx = 0;
                for p in 0..n {
                    for q in p + 1..n {
                        // Views are numbered object by object, so chosen[p] < chosen[q].
                        condensed[idx] =
                            view_distances[condensed_index(total_views, chosen[p], chosen[q])];
                        idx += 1;
                    }
                }
                engine.cluster(&mut condensed, n, k, cfg.view_linkage, &mut labels);
                let mut idx = 0;
                for p in 0..n {
                    for q in p + 1..n {
                        together[idx] += usize::from(labels[p] == labels[q]);
                        idx += 1;
                    }
                }
            }
            together
        })
        .reduce(
            || vec![0usize; pairs],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            },
        );
    if cancel.load(Ordering::Relaxed) {
        return Err(ClusterError::Cancelled);
    }
    let mut engine = Engine::new();
    let mut condensed = vec![0.0f64; pairs];
    let mut labels = Vec::with_capacity(n);

    let total = cfg.partitions as f64;
    let mut coassociation = vec![0.0f64; n * n];
    let mut idx = 0;
    for p in 0..n {
        coassociation[p * n + p] = 1.0;
        for q in p + 1..n {
            let ca = together[idx] as f64 / total;
            coassociation[p * n + q] = ca;
            coassociation[q * n + p] = ca;
            condensed[idx] = 1.0 - ca;
            idx += 1;
        }
    }
    engine.cluster(&mut condensed, n, k, cfg.consensus_linkage, &mut labels);

    let confidence = (0..n)
        .map(|p| {
            let (sum, others) = (0..n)
                .filter(|&q| q != p && labels[q] == labels[p])
                .fold((0.0f64, 0usize), |(s, c), q| {
                    (s + coassociation[p * n + q], c + 1)
                });
            if others == 0 {
                1.0
            } else {
                sum / others as f64
            }
        })
        .collect();

    Ok(MvecResult {
        labels,
        coassociation,
        confidence,
    })
}
