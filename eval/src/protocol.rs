//! The paper's evaluation protocols over feature vectors: pure functions, seeded, parallel and
//! deterministic (results are gathered in problem order before any sum).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use urs_cluster::{
    adjusted_rand_index, agglomerative_precomputed, condensed_index, mvec, nmi, pairwise_distances,
    purity, Linkage, MvecConfig, MvecResult,
};

use crate::kmeans::kmeans;
use crate::EvalError;

/// How one set of feature vectors (one per object) is clustered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "method")]
pub enum Clusterer {
    /// Agglomerative clustering, Euclidean.
    Agglomerative {
        /// Its linkage.
        linkage: Linkage,
    },
    /// k-means++ with Lloyd iterations, best of `n_init` runs (see [`crate::kmeans`]).
    KMeans {
        /// Number of restarts.
        n_init: usize,
    },
}

/// Objects with their views: `objects[i][v]` is the feature vector of view `v` of object `i`.
pub type Views<'a> = [Vec<&'a [f32]>];

/// Mean and spread of the single-view protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SingleViewStats {
    /// Mean NMI over the problems.
    pub nmi_mean: f64,
    /// Population standard deviation of the NMI.
    pub nmi_std: f64,
    /// Mean purity.
    pub purity_mean: f64,
    /// Population standard deviation of the purity.
    pub purity_std: f64,
    /// Number of problems.
    pub problems: usize,
}

/// Mean and spread of MVEC over several seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MvecStats {
    /// Mean NMI over the seeds.
    pub nmi_mean: f64,
    /// Population standard deviation of the NMI.
    pub nmi_std: f64,
    /// Mean purity.
    pub purity_mean: f64,
    /// Mean ARI.
    pub ari_mean: f64,
    /// Partitions N per run.
    pub partitions: usize,
    /// Number of seeds R (seeds `seed .. seed + R`).
    pub seeds: usize,
}

/// Scores of one partition of a whole dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    /// NMI (arithmetic normalisation).
    pub nmi: f64,
    /// Purity.
    pub purity: f64,
    /// Adjusted Rand index.
    pub ari: f64,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Clusters one vector per object into `k` clusters.
pub fn cluster_once(
    vectors: &[&[f32]],
    k: usize,
    clusterer: Clusterer,
    seed: u64,
) -> Result<Vec<usize>, EvalError> {
    match clusterer {
        Clusterer::Agglomerative { linkage } => {
            // Distances as a blocked matrix product (urs_cluster::pairwise_distances): a
            // 7200 x 1280 set's in about a second rather than half a minute.
            let condensed = pairwise_distances(vectors)?;
            Ok(agglomerative_precomputed(
                &condensed,
                vectors.len(),
                k,
                linkage,
            )?)
        }
        Clusterer::KMeans { n_init } => Ok(kmeans(vectors, k, n_init, seed)?.labels),
    }
}

/// Scores a partition against the true labels.
pub fn score(truth: &[usize], labels: &[usize]) -> Result<Scores, EvalError> {
    Ok(Scores {
        nmi: nmi(truth, labels)?,
        purity: purity(truth, labels)?,
        ari: adjusted_rand_index(truth, labels)?,
    })
}

/// The views chosen for problem `p` of the single-view protocol.
///
/// Problem `p` draws from `ChaCha8Rng::seed_from_u64(seed)` on stream `p`, one
/// `random_range(0..m_i)` per object in object order, so each problem depends on `(seed, p)`
/// alone and the study gives the same figures on any number of threads.
pub fn problem_views(objects: &Views<'_>, seed: u64, p: usize) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(p as u64);
    objects
        .iter()
        .map(|views| rng.random_range(0..views.len().max(1)))
        .collect()
}

/// The single-view protocol: `problems` random problems, each one view per object clustered
/// into `k`; NMI and purity against `truth` (one label per object).
pub fn single_view_study(
    objects: &Views<'_>,
    truth: &[usize],
    k: usize,
    clusterer: Clusterer,
    problems: usize,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Result<SingleViewStats, EvalError> {
    check_objects(objects, truth)?;
    // Agglomerative problems read their distances from one matrix over all views, computed
    // once (the same arithmetic as `cluster_once`, so the same labels).
    let all: Vec<&[f32]> = objects.iter().flatten().copied().collect();
    let mut first = Vec::with_capacity(objects.len());
    let mut start = 0;
    for views in objects {
        first.push(start);
        start += views.len();
    }
    let matrix: Vec<f64> = match clusterer {
        Clusterer::Agglomerative { .. } => pairwise_distances(&all)?,
        Clusterer::KMeans { .. } => Vec::new(),
    };
    let scores: Vec<(f64, f64)> = (0..problems)
        .into_par_iter()
        .map(|p| {
            let chosen = problem_views(objects, seed, p);
            let labels = match clusterer {
                Clusterer::Agglomerative { linkage } => {
                    let n = objects.len();
                    let ids: Vec<usize> = first.iter().zip(&chosen).map(|(f, v)| f + v).collect();
                    let mut condensed = Vec::with_capacity(n * n.saturating_sub(1) / 2);
                    for a in 0..n {
                        for b in a + 1..n {
                            // Views are numbered object by object: ids[a] < ids[b].
                            condensed.push(matrix[condensed_index(all.len(), ids[a], ids[b])]);
                        }
                    }
                    agglomerative_precomputed(&condensed, n, k, linkage)?
                }
                Clusterer::KMeans { .. } => {
                    let vectors: Vec<&[f32]> = objects
                        .iter()
                        .zip(&chosen)
                        .map(|(views, &v)| views[v])
                        .collect();
                    // KMeans restarts get their own seed per problem so problems stay independent.
                    cluster_once(&vectors, k, clusterer, seed.wrapping_add(p as u64))?
                }
            };
            progress();
            Ok((nmi(truth, &labels)?, purity(truth, &labels)?))
        })
        .collect::<Result<_, EvalError>>()?;
    let nmis: Vec<f64> = scores.iter().map(|s| s.0).collect();
    let purities: Vec<f64> = scores.iter().map(|s| s.1).collect();
    let (nmi_mean, nmi_std) = mean_std(&nmis);
    let (purity_mean, purity_std) = mean_std(&purities);
    Ok(SingleViewStats {
        nmi_mean,
        nmi_std,
        purity_mean,
        purity_std,
        problems,
    })
}

/// MVEC over all views, repeated with seeds `seed .. seed + seeds`; also returns the run of the
/// first seed (for the co-association heatmap).
#[allow(clippy::too_many_arguments)]
pub fn mvec_study(
    objects: &Views<'_>,
    truth: &[usize],
    k: usize,
    partitions: usize,
    seeds: usize,
    seed: u64,
    view_linkage: Linkage,
    consensus_linkage: Linkage,
    progress: &(dyn Fn() + Sync),
) -> Result<(MvecStats, MvecResult), EvalError> {
    check_objects(objects, truth)?;
    if seeds == 0 {
        return Err(EvalError::Config("MVEC needs at least one seed".into()));
    }
    let runs: Vec<(MvecResult, Scores)> = (0..seeds)
        .into_par_iter()
        .map(|r| {
            let cfg = MvecConfig {
                partitions,
                view_linkage,
                consensus_linkage,
                seed: seed.wrapping_add(r as u64),
            };
            let result = mvec(objects, k, &cfg)?;
            let s = score(truth, &result.labels)?;
            progress();
            Ok((result, s))
        })
        .collect::<Result<_, EvalError>>()?;
    let nmis: Vec<f64> = runs.iter().map(|r| r.1.nmi).collect();
    let (nmi_mean, nmi_std) = mean_std(&nmis);
    let n = runs.len() as f64;
    let purity_mean = runs.iter().map(|r| r.1.purity).sum::<f64>() / n;
    let ari_mean = runs.iter().map(|r| r.1.ari).sum::<f64>() / n;
    let first = runs
        .into_iter()
        .next()
        .map(|r| r.0)
        .ok_or_else(|| EvalError::Config("no MVEC run".into()))?;
    Ok((
        MvecStats {
            nmi_mean,
            nmi_std,
            purity_mean,
            ari_mean,
            partitions,
            seeds,
        },
        first,
    ))
}

/// View fusion: every view L2-normalised, then averaged per object; one clustering of the means.
pub fn fused_views(
    objects: &Views<'_>,
    truth: &[usize],
    k: usize,
    clusterer: Clusterer,
    seed: u64,
) -> Result<Scores, EvalError> {
    check_objects(objects, truth)?;
    let means = fuse(objects);
    let refs: Vec<&[f32]> = means.iter().map(Vec::as_slice).collect();
    let labels = cluster_once(&refs, k, clusterer, seed)?;
    score(truth, &labels)
}

/// Mean of the L2-normalised views of each object.
pub fn fuse(objects: &Views<'_>) -> Vec<Vec<f32>> {
    objects
        .iter()
        .map(|views| {
            let dim = views.first().map_or(0, |v| v.len());
            let mut sum = vec![0.0f64; dim];
            for v in views {
                let norm = v
                    .iter()
                    .map(|x| f64::from(*x).powi(2))
                    .sum::<f64>()
                    .sqrt()
                    .max(1e-12);
                for (s, x) in sum.iter_mut().zip(v.iter()) {
                    *s += f64::from(*x) / norm;
                }
            }
            let m = views.len().max(1) as f64;
            sum.into_iter().map(|s| (s / m) as f32).collect()
        })
        .collect()
}

/// The whole-dataset protocol: every vector is one object; one clustering into `k`.
pub fn whole_dataset(
    vectors: &[&[f32]],
    truth: &[usize],
    k: usize,
    clusterer: Clusterer,
    seed: u64,
) -> Result<Scores, EvalError> {
    if vectors.len() != truth.len() {
        return Err(EvalError::Config(format!(
            "{} vectors but {} labels",
            vectors.len(),
            truth.len()
        )));
    }
    let labels = cluster_once(vectors, k, clusterer, seed)?;
    score(truth, &labels)
}

fn check_objects(objects: &Views<'_>, truth: &[usize]) -> Result<(), EvalError> {
    if objects.len() != truth.len() {
        return Err(EvalError::Config(format!(
            "{} objects but {} labels",
            objects.len(),
            truth.len()
        )));
    }
    if let Some(i) = objects.iter().position(Vec::is_empty) {
        return Err(EvalError::Config(format!("object {i} has no view")));
    }
    Ok(())
}
