//! `urs eval --stream`: a shift, not a session. The dataset's objects, shuffled with a seed, are
//! cut into sessions of `--session-objects` and sorted one after another into the same `k` bins,
//! with the bin memory on ([`urs_decide::memory`]) or off (every session numbered from scratch,
//! the paper's protocol run batch after batch).
//!
//! Scores: the NMI and purity of the final bin contents (every object of the stream, by the bin it
//! went to, against its class), the mean NMI of the sessions on their own, the same stream with
//! the memory off, and the all-at-once figure (one clustering of every object: MVEC with several
//! views, Ward with one). Means over `--seeds` shuffles.
//!
//! The ways of deciding a session with the memory ([`StreamMethod`]) can be compared: urs's
//! constrained agglomerative clustering, its threshold rules and the alternatives measured in
//! docs/bin-memory.md, and two oracles that read the classes (not rules a cell can run: they bound
//! what a better count of kinds, or a perfect first session, could reach). `--stream-hold` adds a
//! holding area: an object that would open an empty bin alone waits for the next session.

use std::collections::{BTreeMap, BTreeSet};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use urs_cluster::{
    agglomerative, assign_to_bins, mvec, nmi, purity, ConstrainedConfig, Linkage, MvecConfig,
};
use urs_decide::memory::BinMemory;

use crate::protocol::Views;
use crate::EvalError;

/// How a session is decided together with the memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, Default)]
#[serde(rename_all = "lowercase")]
pub enum StreamMethod {
    /// Constrained agglomerative clustering with the bins as merged, never-merging clusters and a
    /// new-kind threshold ([`urs_cluster::assign_to_bins`]; urs's method).
    #[default]
    Constrained,
    /// The same on one vector per object, the mean of its views (no ensemble).
    Fused,
    /// Each object to the nearest bin centroid when within the threshold; the rest clustered on
    /// their own (constrained, no memory) into the empty bins.
    Nearest,
    /// The session clustered alone into k (MVEC or Ward, today's decision), then each cluster
    /// matched to a bin (greedy minimum centroid distance, one cluster per bin, an empty bin
    /// costing the threshold).
    Matching,
    /// Constrained, with the threshold calibrated from the memory: the balanced-error cut between
    /// the leave-one-out Ward heights of remembered items to their own bin and those to the
    /// nearest other bin (a view's spread added to both); `--new-kind-distance` while fewer than
    /// two bins hold two items. `--stream-param`: pseudo-items of the prior (default 8).
    Calibrated,
    /// Constrained, with the threshold at the widest gap of the session's own constrained Ward
    /// dendrogram (expected view distances) within `[t / w, t w]` of `--new-kind-distance` t
    /// (`--stream-param` w, default sqrt 2).
    Gap,
    /// Constrained, with k as a prior: the session's constrained dendrogram is cut where the
    /// occupied bins reach the expected number of kinds among every object seen so far
    /// (`k (1 - (1 - 1/k)^N)`), the threshold kept within `[t / w, t w]` (`--stream-param` w,
    /// default sqrt 2).
    Expected,
    /// [`StreamMethod::Expected`] that only merges more: the threshold is raised (up to `t w`,
    /// `--stream-param` w, default sqrt 2) while the clusters outnumber the expected kinds, and
    /// never lowered below `t`.
    ExpectedUp,
    /// Constrained, with every remembered item its own prototype (an anchor of one item that
    /// never merges with another item of any bin) instead of its bin's centroid: an object joins a
    /// bin through its nearest remembered items.
    Prototypes,
    /// Constrained, with the threshold `t (1 + a e)`, `e` the fraction of empty bins
    /// (`--stream-param` a, default 0.2).
    Kprior,
    /// Everything remembered (one vector per object) and the session's objects clustered together,
    /// with no anchors (the threshold cut, at most k clusters); each cluster goes to the bin most
    /// of its remembered items are in, a cluster with none to an empty bin (else the nearest
    /// bin). `--stream-param` 1: a cluster whose majority bin is another, larger cluster's also
    /// takes an empty bin (a past merge repaired for what comes next).
    Recluster,
    /// Not a rule a cell can run: constrained, stopping at the number of clusters the classes
    /// call for (the bins in use plus the session's classes that are not the majority of any bin;
    /// at most k), with no threshold. It bounds what any rule that only chooses how many kinds a
    /// session holds can reach with these features.
    Oracle,
}

/// Settings of the stream study.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StreamConfig {
    /// Objects per session (the last one may be shorter).
    pub session_objects: usize,
    /// Items remembered per bin.
    pub memory_size: u32,
    /// New-kind threshold (a Ward height).
    pub new_kind_distance: f64,
    /// MVEC partitions, and draws of the constrained method.
    pub partitions: usize,
    /// Shuffles (seeds `seed .. seed + seeds`).
    pub seeds: usize,
    /// Base seed.
    pub seed: u64,
    /// The method with the memory on.
    pub method: StreamMethod,
    /// Linkage of single-view clusterings and MVEC's partitions (memory off and all at once).
    pub linkage: Linkage,
    /// MVEC's consensus linkage (memory off and all at once).
    pub consensus_linkage: Linkage,
    /// The method's parameter (see [`StreamMethod`]); `None`: its default.
    pub param: Option<f64>,
    /// Objects that may wait for the next session instead of opening an empty bin alone
    /// (`--stream-hold`; 0: none).
    pub hold: usize,
    /// Not a rule a cell can run: the first session is placed by the classes (each class the
    /// next empty bin), the later ones by `method` (`--stream-oracle-first`). It shows how much of
    /// the loss comes from the first session, when every bin is empty.
    pub first_by_class: bool,
}

/// What `--stream` reports (means over the seeds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamStats {
    /// NMI of the final bin contents against the classes, memory on.
    pub final_nmi: f64,
    /// Purity of the final bin contents, memory on.
    pub final_purity: f64,
    /// Mean NMI of each session's own assignment, memory on.
    pub session_nmi_mean: f64,
    /// NMI of the final bin contents with the memory off.
    pub memory_off_final_nmi: f64,
    /// NMI of one clustering of every object.
    pub all_at_once_nmi: f64,
    /// Sessions per stream.
    pub sessions: usize,
    /// Objects per session.
    pub session_objects: usize,
    /// Lowest final NMI over the seeds, memory on.
    pub final_nmi_min: f64,
    /// The method with the memory on.
    pub method: StreamMethod,
    /// Items remembered per bin.
    pub memory_size: u32,
    /// The new-kind threshold.
    pub new_kind_distance: f64,
}

fn centroid(vs: &[&[f32]]) -> Vec<f32> {
    let dim = vs.first().map_or(0, |v| v.len());
    let mut s = vec![0.0f64; dim];
    for v in vs {
        for (a, x) in s.iter_mut().zip(v.iter()) {
            *a += f64::from(*x);
        }
    }
    let n = vs.len().max(1) as f64;
    s.into_iter().map(|a| (a / n) as f32).collect()
}

fn dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn sq(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
        .sum::<f64>()
}

/// Mean squared distance of an object's views to their mean: what a random view adds to the
/// squared distance of the mean to anything (`E|v - c|^2 = |m - c|^2 + spread`).
fn spread(views: &[&[f32]]) -> f64 {
    let m = centroid(views);
    views.iter().map(|v| sq(v, &m)).sum::<f64>() / views.len().max(1) as f64
}

/// The merge heights (Ward, in order) of the session's objects clustered with the anchors, anchors
/// never merging, as far as they go (one cluster, or one per anchor), on the expected squared distances of one random view per
/// object (what the draws of [`assign_to_bins`] see on average).
fn dendrogram(objects: &Views<'_>, anchors: &[urs_cluster::Anchor]) -> Vec<f64> {
    let a = anchors.len();
    let n = objects.len();
    let u = a + n;
    let means: Vec<Vec<f32>> = objects.iter().map(|v| centroid(v)).collect();
    let spreads: Vec<f64> = objects.iter().map(|v| spread(v)).collect();
    let mut d = vec![f64::INFINITY; u * u];
    let mut size = vec![1.0f64; u];
    for (x, an) in anchors.iter().enumerate() {
        size[x] = an.items as f64;
    }
    for p in 0..n {
        for (x, an) in anchors.iter().enumerate() {
            let m = size[x];
            let c = 2.0 * m / (m + 1.0) * (sq(&means[p], &an.centroid) + spreads[p]);
            d[x * u + a + p] = c;
            d[(a + p) * u + x] = c;
        }
        for q in p + 1..n {
            let c = sq(&means[p], &means[q]) + spreads[p] + spreads[q];
            d[(a + p) * u + a + q] = c;
            d[(a + q) * u + a + p] = c;
        }
    }
    let mut anchored: Vec<bool> = (0..u).map(|i| i < a).collect();
    let mut active = vec![true; u];
    let mut clusters = u;
    let mut heights = Vec::new();
    while clusters > 1 {
        let mut best: Option<(f64, usize, usize)> = None;
        for i in 0..u {
            for j in i + 1..u {
                if !active[i] || !active[j] || (anchored[i] && anchored[j]) {
                    continue;
                }
                if best.is_none_or(|(b, _, _)| d[i * u + j] < b) {
                    best = Some((d[i * u + j], i, j));
                }
            }
        }
        let Some((cost, i, j)) = best else { break };
        heights.push(cost.max(0.0).sqrt());
        let (ni, nj) = (size[i], size[j]);
        for l in 0..u {
            if active[l] && l != i && l != j {
                let nl = size[l];
                let v = ((ni + nl) * d[l * u + i] + (nj + nl) * d[l * u + j] - nl * d[i * u + j])
                    / (ni + nj + nl);
                d[l * u + i] = v;
                d[i * u + l] = v;
            }
        }
        size[i] = ni + nj;
        anchored[i] = anchored[i] || anchored[j];
        active[j] = false;
        clusters -= 1;
    }
    heights
}

/// The middle of the widest gap between consecutive merge heights (sorted) that lies in
/// `[lo, hi]` (the window's ends count as heights), `None` without a merge in the window.
fn widest_gap(heights: &[f64], lo: f64, hi: f64) -> Option<f64> {
    let mut h: Vec<f64> = heights
        .iter()
        .copied()
        .filter(|x| (lo..=hi).contains(x))
        .collect();
    if h.is_empty() {
        return None;
    }
    h.push(lo);
    h.push(hi);
    h.sort_by(f64::total_cmp);
    h.windows(2)
        .max_by(|x, y| (x[1] - x[0]).total_cmp(&(y[1] - y[0])))
        .map(|w| 0.5 * (w[0] + w[1]))
}

/// The threshold that cuts the session's dendrogram where the clusters (occupied bins and new
/// kinds) are the expected number of kinds among all objects seen so far, within `[t / w, t w]`.
fn expected_cut(
    objects: &Views<'_>,
    memory: &BinMemory,
    anchors: &[urs_cluster::Anchor],
    k: usize,
    t: f64,
    w: f64,
) -> f64 {
    let seen: u64 = memory.bins.iter().map(|b| b.placed).sum::<u64>() + objects.len() as u64;
    let kf = k.max(1) as f64;
    let expected = kf * (1.0 - (1.0 - 1.0 / kf).powf(seen as f64));
    let units = anchors.len() + objects.len();
    let target = (expected.round() as usize).clamp(anchors.len().max(1), k.min(units));
    let heights = dendrogram(objects, anchors);
    // After j merges there are units - j clusters: stop after units - target merges.
    let j = units - target;
    let below = if j == 0 {
        0.0
    } else {
        heights.get(j - 1).copied().unwrap_or(t)
    };
    let above = heights.get(j).copied().unwrap_or(f64::INFINITY);
    let cut = if above.is_finite() {
        0.5 * (below + above)
    } else {
        below.max(t)
    };
    cut.clamp(t / w, t * w)
}

/// The threshold from the memory's own items: the cut with the least balanced error between the
/// leave-one-out Ward heights of remembered items to their own bin (same kind) and to the nearest
/// other bin (another kind), a view's spread (the session's mean) added; shrunk towards `t` by
/// `prior` pseudo-items; `t` while fewer than two bins hold two items.
fn calibrated(objects: &Views<'_>, memory: &BinMemory, t: f64, prior: f64) -> f64 {
    let s = objects.iter().map(|v| spread(v)).sum::<f64>() / objects.len().max(1) as f64;
    let cents: Vec<Option<(Vec<f32>, f64)>> = memory
        .bins
        .iter()
        .map(|b| b.centroid().map(|c| (c, b.items.len() as f64)))
        .collect();
    let mut within = Vec::new();
    let mut between = Vec::new();
    for (b, bin) in memory.bins.iter().enumerate() {
        let Some((c, m)) = &cents[b] else { continue };
        for item in &bin.items {
            let x = &item.values;
            if *m >= 2.0 {
                // Centroid of the others: (m c - x) / (m - 1); |x - c_-i| = m / (m - 1) |x - c|.
                let e = sq(x, c) * (m / (m - 1.0)).powi(2);
                within.push((2.0 * (m - 1.0) / m * (e + s)).sqrt());
            }
            let nearest = cents
                .iter()
                .enumerate()
                .filter(|(o, _)| *o != b)
                .filter_map(|(_, oc)| oc.as_ref())
                .map(|(oc, om)| (2.0 * om / (om + 1.0) * (sq(x, oc) + s)).sqrt())
                .min_by(f64::total_cmp);
            if let Some(h) = nearest {
                between.push(h);
            }
        }
    }
    let bins_with_two = cents.iter().flatten().filter(|(_, m)| *m >= 2.0).count();
    if bins_with_two < 2 || between.is_empty() {
        return t;
    }
    let mut cuts: Vec<f64> = within.iter().chain(&between).copied().collect();
    cuts.sort_by(f64::total_cmp);
    let err = |c: f64| {
        within.iter().filter(|&&h| h > c).count() as f64 / within.len() as f64
            + between.iter().filter(|&&h| h <= c).count() as f64 / between.len() as f64
    };
    // Candidates: the midpoints between consecutive heights; the middle of the best run.
    let mids: Vec<f64> = cuts.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
    let best = mids.iter().map(|&c| err(c)).fold(f64::INFINITY, f64::min);
    let run: Vec<f64> = mids
        .iter()
        .copied()
        .filter(|&c| err(c) <= best + 1e-12)
        .collect();
    let Some(hat) = run.get(run.len() / 2).copied() else {
        return t;
    };
    let n = within.len().min(between.len()) as f64;
    (prior * t + n * hat) / (prior + n)
}

/// Today's decision of one session alone into `min(k, n)` bins.
fn alone(
    objects: &Views<'_>,
    k: usize,
    cfg: &StreamConfig,
    seed: u64,
) -> Result<Vec<usize>, EvalError> {
    let k = k.min(objects.len());
    if objects.iter().any(|v| v.len() > 1) {
        let m = MvecConfig {
            partitions: cfg.partitions,
            view_linkage: cfg.linkage,
            consensus_linkage: cfg.consensus_linkage,
            seed,
        };
        Ok(mvec(objects, k, &m)?.labels)
    } else {
        let first: Vec<&[f32]> = objects.iter().map(|v| v[0]).collect();
        Ok(agglomerative(&first, k, cfg.linkage)?)
    }
}

/// One session decided with the memory by `cfg.method`.
fn with_memory(
    objects: &Views<'_>,
    memory: &BinMemory,
    cfg: &StreamConfig,
    seed: u64,
    oracle_clusters: usize,
) -> Result<Vec<usize>, EvalError> {
    let k = memory.bins.len();
    let anchors = memory.anchors();
    let t0 = cfg.new_kind_distance;
    let threshold = match cfg.method {
        StreamMethod::Calibrated => calibrated(objects, memory, t0, cfg.param.unwrap_or(8.0)),
        StreamMethod::Gap => {
            let w = cfg.param.unwrap_or(std::f64::consts::SQRT_2);
            widest_gap(&dendrogram(objects, &anchors), t0 / w, t0 * w).unwrap_or(t0)
        }
        StreamMethod::Expected => {
            let w = cfg.param.unwrap_or(std::f64::consts::SQRT_2);
            expected_cut(objects, memory, &anchors, k, t0, w)
        }
        StreamMethod::ExpectedUp => {
            let w = cfg.param.unwrap_or(std::f64::consts::SQRT_2);
            expected_cut(objects, memory, &anchors, k, t0, w).max(t0)
        }
        StreamMethod::Kprior => {
            let a = cfg.param.unwrap_or(0.2);
            let empty = memory.bins.iter().filter(|b| b.items.is_empty()).count();
            t0 * (1.0 + a * empty as f64 / k.max(1) as f64)
        }
        _ => t0,
    };
    let ccfg = ConstrainedConfig {
        partitions: cfg.partitions,
        seed,
        new_kind_distance: threshold,
    };
    match cfg.method {
        StreamMethod::Constrained
        | StreamMethod::Calibrated
        | StreamMethod::Gap
        | StreamMethod::Expected
        | StreamMethod::ExpectedUp
        | StreamMethod::Kprior => Ok(assign_to_bins(objects, &anchors, k, &ccfg)?.bins),
        StreamMethod::Prototypes => {
            let mut protos = Vec::new();
            let mut owner = Vec::new();
            for (b, bin) in memory.bins.iter().enumerate() {
                for item in &bin.items {
                    protos.push(urs_cluster::Anchor {
                        bin: protos.len(),
                        centroid: item.values.clone(),
                        items: 1,
                    });
                    owner.push(b);
                }
            }
            let empty: Vec<usize> = (0..k)
                .filter(|b| memory.bins[*b].items.is_empty())
                .collect();
            let r = assign_to_bins(objects, &protos, protos.len() + empty.len(), &ccfg)?;
            r.bins
                .iter()
                .map(|&p| {
                    owner
                        .get(p)
                        .or_else(|| empty.get(p - owner.len()))
                        .copied()
                        .ok_or_else(|| EvalError::Config(format!("no bin for prototype {p}")))
                })
                .collect()
        }
        StreamMethod::Recluster => recluster(objects, memory, k, &ccfg, cfg.param.unwrap_or(0.0)),
        StreamMethod::Oracle => {
            let in_use = anchors.iter().map(|a| a.bin + 1).max().unwrap_or(0);
            let clusters = oracle_clusters.max(in_use).clamp(1, k);
            // Every merge counts as forced, so merging stops at `clusters`.
            let open = ConstrainedConfig {
                new_kind_distance: 0.0,
                ..ccfg
            };
            Ok(assign_to_bins(objects, &anchors, clusters, &open)?.bins)
        }
        StreamMethod::Fused => {
            let means: Vec<Vec<f32>> = objects.iter().map(|v| centroid(v)).collect();
            let one: Vec<Vec<&[f32]>> = means.iter().map(|m| vec![m.as_slice()]).collect();
            Ok(assign_to_bins(&one, &anchors, k, &ccfg)?.bins)
        }
        StreamMethod::Nearest => {
            // A singleton joining a large bin has Ward height ~ sqrt(2) x the centroid distance.
            let limit = cfg.new_kind_distance / std::f64::consts::SQRT_2;
            let mut bins = vec![usize::MAX; objects.len()];
            let mut rest = Vec::new();
            for (o, views) in objects.iter().enumerate() {
                let c = centroid(views);
                let best = anchors
                    .iter()
                    .map(|a| (dist(&c, &a.centroid), a.bin))
                    .min_by(|x, y| x.0.total_cmp(&y.0));
                match best {
                    Some((d, b)) if d <= limit => bins[o] = b,
                    _ => rest.push(o),
                }
            }
            let empty: Vec<usize> = (0..k)
                .filter(|b| memory.bins[*b].items.is_empty())
                .collect();
            if !rest.is_empty() {
                let sub: Vec<Vec<&[f32]>> = rest.iter().map(|&o| objects[o].clone()).collect();
                if empty.is_empty() {
                    for &o in &rest {
                        let c = centroid(&objects[o]);
                        if let Some(a) = anchors
                            .iter()
                            .min_by(|x, y| dist(&c, &x.centroid).total_cmp(&dist(&c, &y.centroid)))
                        {
                            bins[o] = a.bin;
                        }
                    }
                } else {
                    let r = assign_to_bins(&sub, &[], empty.len(), &ccfg)?;
                    for (i, &o) in rest.iter().enumerate() {
                        bins[o] = empty[r.bins[i]];
                    }
                }
            }
            Ok(bins)
        }
        StreamMethod::Matching => {
            let labels = alone(objects, k, cfg, seed)?;
            let clusters = labels.iter().max().map_or(0, |m| m + 1);
            let cents: Vec<Vec<f32>> = (0..clusters)
                .map(|c| {
                    let vs: Vec<&[f32]> = objects
                        .iter()
                        .zip(&labels)
                        .filter(|(_, &l)| l == c)
                        .flat_map(|(v, _)| v.iter().copied())
                        .collect();
                    centroid(&vs)
                })
                .collect();
            let bin_cent: Vec<Option<Vec<f32>>> =
                memory.bins.iter().map(|b| b.centroid()).collect();
            let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
            for (c, cc) in cents.iter().enumerate() {
                for (b, bc) in bin_cent.iter().enumerate() {
                    let cost = match bc {
                        Some(bc) => dist(cc, bc) * std::f64::consts::SQRT_2,
                        None => cfg.new_kind_distance,
                    };
                    pairs.push((cost, c, b));
                }
            }
            pairs.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
            let mut to_bin = vec![usize::MAX; clusters];
            let mut used = vec![false; k];
            for (_, c, b) in pairs {
                if to_bin[c] == usize::MAX && !used[b] {
                    to_bin[c] = b;
                    used[b] = true;
                }
            }
            Ok(labels.iter().map(|&l| to_bin[l]).collect())
        }
    }
}

/// See [`StreamMethod::Recluster`].
fn recluster(
    objects: &Views<'_>,
    memory: &BinMemory,
    k: usize,
    ccfg: &ConstrainedConfig,
    repair: f64,
) -> Result<Vec<usize>, EvalError> {
    let mut all: Vec<Vec<&[f32]>> = Vec::new();
    let mut owner = Vec::new();
    for (b, bin) in memory.bins.iter().enumerate() {
        for item in &bin.items {
            all.push(vec![item.values.as_slice()]);
            owner.push(b);
        }
    }
    let m = all.len();
    all.extend(objects.iter().cloned());
    let r = assign_to_bins(&all, &[], k, ccfg)?;
    let clusters = r.bins.iter().max().map_or(0, |c| c + 1);
    let mut votes = vec![vec![0usize; k]; clusters];
    for (i, &b) in owner.iter().enumerate() {
        votes[r.bins[i]][b] += 1;
    }
    let mut to_bin: Vec<Option<usize>> = votes
        .iter()
        .map(|v| {
            let (b, n) = v
                .iter()
                .enumerate()
                .max_by(|x, y| x.1.cmp(y.1).then(y.0.cmp(&x.0)))?;
            (*n > 0).then_some(b)
        })
        .collect();
    let mut empty: std::collections::VecDeque<usize> = (0..k)
        .filter(|&b| memory.bins[b].items.is_empty())
        .collect();
    let has_new = |c: usize| r.bins[m..].contains(&c);
    if repair > 0.0 {
        // A bin claimed by several clusters stays with the one with most items in it.
        for c in 0..clusters {
            let Some(b) = to_bin[c] else { continue };
            let stronger =
                (0..clusters).any(|o| o != c && to_bin[o] == Some(b) && votes[o][b] > votes[c][b]);
            if stronger && has_new(c) {
                if let Some(e) = empty.pop_front() {
                    to_bin[c] = Some(e);
                }
            }
        }
    }
    // Then the bins no cluster claims (what they hold is of a kind another bin holds more of),
    // fewest items first.
    let mut unclaimed: Vec<usize> = (0..k)
        .filter(|&b| !memory.bins[b].items.is_empty() && !to_bin.contains(&Some(b)))
        .collect();
    unclaimed.sort_by_key(|&b| (memory.bins[b].items.len(), b));
    empty.extend(unclaimed);
    let cents: Vec<Option<Vec<f32>>> = memory.bins.iter().map(|b| b.centroid()).collect();
    for (c, bin) in to_bin.iter_mut().enumerate() {
        if bin.is_some() || !has_new(c) {
            continue;
        }
        *bin = empty.pop_front().or_else(|| {
            let vs: Vec<&[f32]> = all[m..]
                .iter()
                .zip(&r.bins[m..])
                .filter(|(_, &l)| l == c)
                .flat_map(|(v, _)| v.iter().copied())
                .collect();
            let mean = centroid(&vs);
            cents
                .iter()
                .enumerate()
                .filter_map(|(b, bc)| bc.as_ref().map(|bc| (dist(&mean, bc), b)))
                .min_by(|x, y| x.0.total_cmp(&y.0))
                .map(|(_, b)| b)
        });
    }
    r.bins[m..]
        .iter()
        .map(|&c| to_bin[c].ok_or_else(|| EvalError::Config(format!("no bin for cluster {c}"))))
        .collect()
}

/// The number of clusters the classes call for ([`StreamMethod::Oracle`]): the bins in use plus
/// the session's classes (`truth`) that are not the majority of any bin (`held`: the classes
/// placed in each bin).
fn oracle_clusters(held: &[BTreeMap<usize, usize>], truth: &[usize]) -> usize {
    let majority: BTreeSet<usize> = held
        .iter()
        .filter_map(|h| h.iter().max_by_key(|(c, n)| (**n, std::cmp::Reverse(**c))))
        .map(|(c, _)| *c)
        .collect();
    let new_kinds: BTreeSet<usize> = truth
        .iter()
        .filter(|c| !majority.contains(c))
        .copied()
        .collect();
    held.iter().filter(|h| !h.is_empty()).count() + new_kinds.len()
}

/// One shuffle: (final NMI, final purity, mean session NMI, memory-off final NMI, sessions).
type OneStream = (f64, f64, f64, f64, usize);

fn one_stream(
    objects: &Views<'_>,
    truth: &[usize],
    k: usize,
    cfg: &StreamConfig,
    seed: u64,
) -> Result<OneStream, EvalError> {
    let mut order: Vec<usize> = (0..objects.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let mut memory = BinMemory::new(k, cfg.memory_size, seed);
    let mut on: Vec<Option<usize>> = vec![None; objects.len()];
    let mut off = vec![0usize; objects.len()];
    let mut session_nmi = Vec::new();
    // Classes placed in each bin (for the oracle only).
    let mut held: Vec<BTreeMap<usize, usize>> = vec![BTreeMap::new(); k];
    let chunks: Vec<&[usize]> = order.chunks(cfg.session_objects.max(1)).collect();
    let mut waiting: Vec<usize> = Vec::new();
    for (s, fresh) in chunks.iter().enumerate() {
        let mut chunk: Vec<usize> = std::mem::take(&mut waiting);
        chunk.extend_from_slice(fresh);
        let sub: Vec<Vec<&[f32]>> = chunk.iter().map(|&o| objects[o].clone()).collect();
        let sub_truth: Vec<usize> = chunk.iter().map(|&o| truth[o]).collect();
        let session_seed = seed.wrapping_mul(1_000_003).wrapping_add(s as u64);
        let oracle = if cfg.method == StreamMethod::Oracle {
            oracle_clusters(&held, &sub_truth)
        } else {
            0
        };
        let bins = if cfg.first_by_class && s == 0 {
            let mut named: BTreeMap<usize, usize> = BTreeMap::new();
            sub_truth
                .iter()
                .map(|c| {
                    let next = named.len() % k;
                    *named.entry(*c).or_insert(next)
                })
                .collect()
        } else {
            with_memory(&sub, &memory, cfg, session_seed, oracle)?
        };
        // The holding area: objects alone in a bin that was empty wait for the next session.
        let mut keep = vec![true; chunk.len()];
        if cfg.hold > 0 && s + 1 < chunks.len() {
            for i in 0..chunk.len() {
                let alone = bins.iter().filter(|&&b| b == bins[i]).count() == 1;
                if alone && memory.bins[bins[i]].items.is_empty() && waiting.len() < cfg.hold {
                    keep[i] = false;
                    waiting.push(chunk[i]);
                }
            }
        }
        let placed_truth: Vec<usize> = (0..chunk.len())
            .filter(|&i| keep[i])
            .map(|i| sub_truth[i])
            .collect();
        let placed_bins: Vec<usize> = (0..chunk.len())
            .filter(|&i| keep[i])
            .map(|i| bins[i])
            .collect();
        if !placed_bins.is_empty() {
            session_nmi.push(nmi(&placed_truth, &placed_bins)?);
        }
        let placed: Vec<(u32, u32, Vec<&[f32]>)> = sub
            .iter()
            .zip(&bins)
            .enumerate()
            .filter(|(i, _)| keep[*i])
            .map(|(i, (v, &b))| (i as u32, b as u32, v.clone()))
            .collect();
        memory
            .apply(&format!("s{s}"), "eval", &placed)
            .map_err(|e| EvalError::Config(e.to_string()))?;
        for ((&o, &b), _) in chunk.iter().zip(&bins).zip(&keep).filter(|(_, &k)| k) {
            on[o] = Some(b);
            if let Some(h) = held.get_mut(b) {
                *h.entry(truth[o]).or_insert(0) += 1;
            }
        }
        let fresh_sub: Vec<Vec<&[f32]>> = fresh.iter().map(|&o| objects[o].clone()).collect();
        let alone_bins = alone(&fresh_sub, k, cfg, session_seed)?;
        for (&o, &b) in fresh.iter().zip(&alone_bins) {
            off[o] = b;
        }
    }
    let sessions = chunks.len();
    let on = on
        .iter()
        .enumerate()
        .map(|(o, b)| b.ok_or_else(|| EvalError::Config(format!("object {o} was never placed"))))
        .collect::<Result<Vec<usize>, EvalError>>()?;
    Ok((
        nmi(truth, &on)?,
        purity(truth, &on)?,
        session_nmi.iter().sum::<f64>() / session_nmi.len().max(1) as f64,
        nmi(truth, &off)?,
        sessions,
    ))
}

/// The stream study of `objects` (views per object) with classes `truth` into `k` bins.
pub fn stream_study(
    objects: &Views<'_>,
    truth: &[usize],
    k: usize,
    cfg: &StreamConfig,
) -> Result<StreamStats, EvalError> {
    if objects.len() != truth.len() || objects.is_empty() {
        return Err(EvalError::Config(format!(
            "{} objects but {} labels",
            objects.len(),
            truth.len()
        )));
    }
    let seeds = cfg.seeds.max(1);
    let runs: Vec<_> = (0..seeds as u64)
        .into_par_iter()
        .map(|s| {
            let seed = cfg.seed + s;
            let stream = one_stream(objects, truth, k, cfg, seed)?;
            let all = alone(objects, k, cfg, seed)?;
            Ok((stream, nmi(truth, &all)?))
        })
        .collect::<Result<Vec<_>, EvalError>>()?;
    let n = runs.len() as f64;
    let mean = |f: &dyn Fn(&(OneStream, f64)) -> f64| runs.iter().map(f).sum::<f64>() / n;
    Ok(StreamStats {
        final_nmi: mean(&|r| r.0 .0),
        final_purity: mean(&|r| r.0 .1),
        session_nmi_mean: mean(&|r| r.0 .2),
        memory_off_final_nmi: mean(&|r| r.0 .3),
        all_at_once_nmi: mean(&|r| r.1),
        sessions: runs.first().map_or(0, |r| r.0 .4),
        session_objects: cfg.session_objects,
        final_nmi_min: runs.iter().map(|r| r.0 .0).fold(f64::INFINITY, f64::min),
        method: cfg.method,
        memory_size: cfg.memory_size,
        new_kind_distance: cfg.new_kind_distance,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three well-separated kinds in 2-d, 12 objects of 2 views each.
    fn data() -> (Vec<Vec<Vec<f32>>>, Vec<usize>) {
        let centres = [(0.0f32, 0.0f32), (3.0, 0.0), (0.0, 3.0)];
        let mut objs = Vec::new();
        let mut truth = Vec::new();
        for i in 0..12 {
            let (x, y) = centres[i % 3];
            let e = (i as f32) * 0.01;
            objs.push(vec![vec![x + e, y], vec![x, y + e]]);
            truth.push(i % 3);
        }
        (objs, truth)
    }

    /// The study's settings for the test data: sessions of `session_objects`, 20 draws.
    fn config(session_objects: usize, seeds: usize, method: StreamMethod) -> StreamConfig {
        StreamConfig {
            session_objects,
            memory_size: 8,
            new_kind_distance: 0.5,
            partitions: 20,
            seeds,
            seed: 0,
            method,
            linkage: Linkage::Ward,
            consensus_linkage: Linkage::Ward,
            param: None,
            hold: 0,
            first_by_class: false,
        }
    }

    fn as_views(objs: &[Vec<Vec<f32>>]) -> Vec<Vec<&[f32]>> {
        objs.iter()
            .map(|o| o.iter().map(Vec::as_slice).collect())
            .collect()
    }

    #[test]
    fn memory_keeps_bins_and_off_mixes_them() {
        let (objs, truth) = data();
        let cfg = config(2, 3, StreamMethod::Constrained);
        let s = stream_study(&as_views(&objs), &truth, 3, &cfg).unwrap();
        assert_eq!(s.sessions, 6);
        assert_eq!(s.final_nmi, 1.0);
        assert_eq!(s.all_at_once_nmi, 1.0);
        assert!(s.memory_off_final_nmi < 0.8, "{s:?}");
    }

    #[test]
    fn threshold_variants_keep_separated_kinds() {
        let (objs, truth) = data();
        for (method, first_by_class) in [
            (StreamMethod::Calibrated, false),
            (StreamMethod::Gap, false),
            (StreamMethod::Expected, false),
            (StreamMethod::ExpectedUp, false),
            (StreamMethod::Prototypes, false),
            (StreamMethod::Kprior, false),
            (StreamMethod::Oracle, false),
            (StreamMethod::Constrained, true),
            (StreamMethod::Oracle, true),
        ] {
            let cfg = StreamConfig {
                first_by_class,
                ..config(4, 2, method)
            };
            let s = stream_study(&as_views(&objs), &truth, 3, &cfg).unwrap();
            assert_eq!(s.final_nmi, 1.0, "{method:?}: {s:?}");
        }
    }

    #[test]
    fn held_objects_are_all_placed_by_the_end_of_the_stream() {
        let (objs, truth) = data();
        for hold in [1, 2, 12] {
            let cfg = StreamConfig {
                hold,
                ..config(2, 3, StreamMethod::Constrained)
            };
            // Sessions of two objects of different kinds: each would open a bin alone, so
            // they wait; one_stream fails if any object is never placed.
            let s = stream_study(&as_views(&objs), &truth, 3, &cfg).unwrap();
            assert_eq!(s.sessions, 6);
            assert_eq!(s.final_nmi, 1.0, "hold {hold}: {s:?}");
        }
    }

    #[test]
    fn widest_gap_in_the_window() {
        let g = widest_gap(&[0.1, 0.5, 0.6, 1.2, 3.0], 0.4, 1.4).unwrap();
        assert!((g - 0.9).abs() < 1e-12, "{g}");
        assert_eq!(widest_gap(&[0.1, 3.0], 0.4, 1.4), None);
    }
}
