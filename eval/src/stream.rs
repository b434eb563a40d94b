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
//! Three ways of deciding a session with the memory ([`StreamMethod`]) can be measured:
//! constrained agglomerative clustering (urs's), nearest prototype, and matching of the session's
//! own clusters to the bins.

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
) -> Result<Vec<usize>, EvalError> {
    let k = memory.bins.len();
    let ccfg = ConstrainedConfig {
        partitions: cfg.partitions,
        seed,
        new_kind_distance: cfg.new_kind_distance,
    };
    let anchors = memory.anchors();
    match cfg.method {
        StreamMethod::Constrained => Ok(assign_to_bins(objects, &anchors, k, &ccfg)?.bins),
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
    let mut on = vec![0usize; objects.len()];
    let mut off = vec![0usize; objects.len()];
    let mut session_nmi = Vec::new();
    for (s, chunk) in order.chunks(cfg.session_objects.max(1)).enumerate() {
        let sub: Vec<Vec<&[f32]>> = chunk.iter().map(|&o| objects[o].clone()).collect();
        let sub_truth: Vec<usize> = chunk.iter().map(|&o| truth[o]).collect();
        let session_seed = seed.wrapping_mul(1_000_003).wrapping_add(s as u64);
        let bins = with_memory(&sub, &memory, cfg, session_seed)?;
        session_nmi.push(nmi(&sub_truth, &bins)?);
        let placed: Vec<(u32, u32, Vec<&[f32]>)> = sub
            .iter()
            .zip(&bins)
            .enumerate()
            .map(|(i, (v, &b))| (i as u32, b as u32, v.clone()))
            .collect();
        memory
            .apply(&format!("s{s}"), "eval", &placed)
            .map_err(|e| EvalError::Config(e.to_string()))?;
        for (&o, &b) in chunk.iter().zip(&bins) {
            on[o] = b;
        }
        let alone_bins = alone(&sub, k, cfg, session_seed)?;
        for (&o, &b) in chunk.iter().zip(&alone_bins) {
            off[o] = b;
        }
    }
    let sessions = session_nmi.len();
    Ok((
        nmi(truth, &on)?,
        purity(truth, &on)?,
        session_nmi.iter().sum::<f64>() / sessions.max(1) as f64,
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

    #[test]
    fn memory_keeps_bins_and_off_mixes_them() {
        let (objs, truth) = data();
        let views: Vec<Vec<&[f32]>> = objs
            .iter()
            .map(|o| o.iter().map(Vec::as_slice).collect())
            .collect();
        let cfg = StreamConfig {
            session_objects: 2,
            memory_size: 8,
            new_kind_distance: 0.5,
            partitions: 20,
            seeds: 3,
            seed: 0,
            method: StreamMethod::Constrained,
            linkage: Linkage::Ward,
            consensus_linkage: Linkage::Ward,
        };
        let s = stream_study(&views, &truth, 3, &cfg).unwrap();
        assert_eq!(s.sessions, 6);
        assert_eq!(s.final_nmi, 1.0);
        assert_eq!(s.all_at_once_nmi, 1.0);
        assert!(s.memory_off_final_nmi < 0.8, "{s:?}");
    }
}
