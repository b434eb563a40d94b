//! Clustering a new session's objects together with what the bins already hold.
//!
//! The bins of a cell keep their meaning from one session to the next: each non-empty bin is an
//! *anchor*, the centroid and the number of the items it holds ([`Anchor`]). [`assign_to_bins`]
//! clusters the session's objects with the anchors under two constraints:
//!
//! * what is in one bin starts merged (an anchor is one cluster of `items` members at its
//!   centroid, which is exactly what Ward's Lance-Williams update keeps of a cluster), and two
//!   bins never merge;
//! * merging stops at `k` clusters, or earlier, once the cheapest merge left costs more than
//!   [`ConstrainedConfig::new_kind_distance`]: a batch with fewer kinds than bins does not split a
//!   kind to fill the empty bins, and a kind no bin holds yet stays a cluster of its own (it goes
//!   to the lowest-numbered empty bin). When there are more clusters than bins, merging goes on
//!   (the merge is *forced*): a new kind with no empty bin left joins the closest bin, with a low
//!   confidence.
//!
//! With several views per object it is MVEC's ensemble on top: `partitions` draws of one view per
//! object (ChaCha8, seeded, in [`crate::mvec`]'s order), each clustered as above; the draws vote,
//! and a consensus (average linkage on `1 - co-association`, bins again never merging, stopping
//! at a majority) gives each object its bin and a confidence: the fraction of draws that agree
//! with it, halved by the fraction of draws in which its merge was forced.
//!
//! Everything is deterministic: the same objects, anchors and configuration give the same bins,
//! bit for bit.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agglomerative::{check_vectors, euclidean};
use crate::{ClusterError, Location};

/// What one non-empty bin holds, as the clustering sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Anchor {
    /// The bin's number, `0..k`.
    pub bin: usize,
    /// Mean of the bin's remembered feature vectors.
    pub centroid: Vec<f32>,
    /// How many vectors the centroid is the mean of (at least 1).
    pub items: usize,
}

/// Settings of [`assign_to_bins`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ConstrainedConfig {
    /// Draws of one view per object (1: the first view of each object only, single view).
    pub partitions: usize,
    /// Seed of the view draws.
    pub seed: u64,
    /// Ward merge height above which two clusters are different kinds: a merge above it happens
    /// only when there are more clusters than bins. Features are L2-normalised, so heights are in
    /// `[0, 2 sqrt(n)]`.
    pub new_kind_distance: f64,
}

impl Default for ConstrainedConfig {
    /// 200 draws, seed 0, new kind above a Ward height of 0.7 (measured on the tool dataset and
    /// COIL-20 with urs's default embedding recipe; see `docs/sorting-quality.md`).
    fn default() -> Self {
        ConstrainedConfig {
            partitions: 200,
            seed: 0,
            new_kind_distance: DEFAULT_NEW_KIND_DISTANCE,
        }
    }
}

/// The default [`ConstrainedConfig::new_kind_distance`].
pub const DEFAULT_NEW_KIND_DISTANCE: f64 = 0.7;

/// The bins [`assign_to_bins`] chose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BinAssignment {
    /// The bin of every object, `0..k`.
    pub bins: Vec<usize>,
    /// How well each object matches its bin, in `[0, 1]`.
    pub confidence: Vec<f64>,
    /// Whether each object went into a bin that was empty before this session.
    pub new_kind: Vec<bool>,
}

/// Where one draw put an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Place {
    /// Into the cluster of this non-empty bin.
    Bin(usize),
    /// Into a new cluster, named by its smallest object index.
    New(usize),
}

/// Constrained Lance-Williams agglomeration over anchors and objects.
///
/// `d` is the full `u * u` matrix of merge costs (squared Ward heights, or average distances),
/// units `0..a` are anchors, `a..u` objects; anchor-anchor entries are ignored. Returns each
/// object's place and whether its last merge was forced (above `stop`, with more than `k`
/// clusters left).
fn agglomerate(
    d: &mut [f64],
    sizes: &mut [f64],
    anchors: usize,
    k: usize,
    stop: f64,
    ward: bool,
) -> (Vec<Place>, Vec<bool>) {
    let u = sizes.len();
    let n = u - anchors;
    // Each unit's representative: the anchor it belongs to, or its smallest object.
    let mut anchored: Vec<Option<usize>> = (0..u).map(|i| (i < anchors).then_some(i)).collect();
    let mut active = vec![true; u];
    let mut parent: Vec<usize> = (0..u).collect();
    let mut forced = vec![false; n];
    let mut clusters = u;
    loop {
        let mut best: Option<(f64, usize, usize)> = None;
        for i in 0..u {
            if !active[i] {
                continue;
            }
            for j in i + 1..u {
                if !active[j] || (anchored[i].is_some() && anchored[j].is_some()) {
                    continue;
                }
                let c = d[i * u + j];
                if best.is_none_or(|(b, _, _)| c < b) {
                    best = Some((c, i, j));
                }
            }
        }
        let Some((cost, i, j)) = best else { break };
        let is_forced = cost > stop;
        if is_forced && clusters <= k {
            break;
        }
        // Merge j into i.
        let (ni, nj) = (sizes[i], sizes[j]);
        for l in 0..u {
            if !active[l] || l == i || l == j {
                continue;
            }
            let nl = sizes[l];
            let v = if ward {
                ((ni + nl) * d[l * u + i] + (nj + nl) * d[l * u + j] - nl * d[i * u + j])
                    / (ni + nj + nl)
            } else {
                (ni * d[l * u + i] + nj * d[l * u + j]) / (ni + nj)
            };
            d[l * u + i] = v;
            d[i * u + l] = v;
        }
        sizes[i] = ni + nj;
        anchored[i] = anchored[i].or(anchored[j]);
        active[j] = false;
        parent[j] = i;
        clusters -= 1;
        if is_forced {
            for (o, f) in forced.iter_mut().enumerate() {
                let mut r = anchors + o;
                while parent[r] != r {
                    r = parent[r];
                }
                if r == i {
                    *f = true;
                }
            }
        }
    }
    let places = (0..n)
        .map(|o| {
            let mut r = anchors + o;
            while parent[r] != r {
                r = parent[r];
            }
            match anchored[r] {
                Some(a) => Place::Bin(a),
                None => Place::New(r),
            }
        })
        .collect::<Vec<_>>();
    // Name new clusters by their smallest object.
    let mut first_of = std::collections::BTreeMap::new();
    let places = places
        .iter()
        .enumerate()
        .map(|(o, p)| match *p {
            Place::New(r) => Place::New(*first_of.entry(r).or_insert(o)),
            bin => bin,
        })
        .collect();
    (places, forced)
}

/// One draw: the chosen view of every object against the anchors, constrained Ward.
fn one_draw(
    views: &[&[f32]],
    anchors: &[Anchor],
    to_anchor: &dyn Fn(usize, usize) -> f64,
    k: usize,
    stop: f64,
) -> (Vec<Place>, Vec<bool>) {
    let a = anchors.len();
    let u = a + views.len();
    let mut d = vec![f64::INFINITY; u * u];
    let mut sizes = vec![1.0f64; u];
    for (x, anchor) in anchors.iter().enumerate() {
        sizes[x] = anchor.items as f64;
    }
    for (p, v) in views.iter().enumerate() {
        for x in 0..a {
            let c = to_anchor(p, x);
            d[x * u + a + p] = c;
            d[(a + p) * u + x] = c;
        }
        for q in p + 1..views.len() {
            let e = euclidean(v, views[q]);
            let c = e * e;
            d[(a + p) * u + a + q] = c;
            d[(a + q) * u + a + p] = c;
        }
    }
    agglomerate(&mut d, &mut sizes, a, k, stop * stop, true)
}

/// Puts a session's `objects` (each its views' feature vectors) into `k` bins, together with
/// what the bins already hold (`anchors`, at most one per bin).
///
/// See the [module documentation](self) for the method. With `cfg.partitions == 1` or a single
/// view per object it is one constrained Ward clustering of the first views.
pub fn assign_to_bins(
    objects: &[Vec<&[f32]>],
    anchors: &[Anchor],
    k: usize,
    cfg: &ConstrainedConfig,
) -> Result<BinAssignment, ClusterError> {
    assign_to_bins_cancellable(
        objects,
        anchors,
        k,
        cfg,
        &std::sync::atomic::AtomicBool::new(false),
    )
}

/// [`assign_to_bins`] that gives up with [`ClusterError::Cancelled`] soon after `cancel` is set
/// (it is read before each draw). Its results are [`assign_to_bins`]'s.
pub fn assign_to_bins_cancellable(
    objects: &[Vec<&[f32]>],
    anchors: &[Anchor],
    k: usize,
    cfg: &ConstrainedConfig,
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<BinAssignment, ClusterError> {
    let n = objects.len();
    if n == 0 {
        return Err(ClusterError::EmptyInput {
            what: "no objects to cluster",
        });
    }
    if k == 0 {
        return Err(ClusterError::InvalidK { k, n });
    }
    if cfg.partitions == 0 {
        return Err(ClusterError::ZeroPartitions);
    }
    if let Some(object) = objects.iter().position(Vec::is_empty) {
        return Err(ClusterError::NoViews { object });
    }
    let dim = check_vectors(
        objects
            .iter()
            .enumerate()
            .flat_map(|(object, views)| {
                views.iter().enumerate().map(move |(view, v)| {
                    (
                        Location {
                            object,
                            view: Some(view),
                        },
                        *v,
                    )
                })
            })
            .chain(anchors.iter().enumerate().map(|(i, a)| {
                (
                    Location {
                        object: n + i,
                        view: None,
                    },
                    a.centroid.as_slice(),
                )
            })),
    )?;
    let mut seen = vec![false; k];
    for a in anchors {
        if a.bin >= k || seen[a.bin] || a.items == 0 || a.centroid.len() != dim {
            return Err(ClusterError::InvalidAnchor { bin: a.bin, k });
        }
        seen[a.bin] = true;
    }
    let a = anchors.len();
    // Ward cost of a view joining an anchor of m items: 2 m / (m + 1) |v - c|^2.
    let all_views: Vec<&[f32]> = objects.iter().flatten().copied().collect();
    let mut first_view = Vec::with_capacity(n);
    let mut start = 0;
    for views in objects {
        first_view.push(start);
        start += views.len();
    }
    let view_anchor: Vec<f64> = all_views
        .iter()
        .flat_map(|v| {
            anchors.iter().map(move |an| {
                let m = an.items as f64;
                let e = euclidean(v, &an.centroid);
                2.0 * m / (m + 1.0) * e * e
            })
        })
        .collect();
    let multi = cfg.partitions > 1 && objects.iter().any(|v| v.len() > 1);
    let draws = if multi { cfg.partitions } else { 1 };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    // votes[o * a + x]: draws that put object o into anchor x; together[p * n + q]: draws that
    // put p and q into one cluster; forced_count[o]: draws in which o's merge was forced.
    let mut votes = vec![0usize; n * a.max(1)];
    let mut together = vec![0usize; n * n];
    let mut forced_count = vec![0usize; n];
    let mut chosen = vec![0usize; n];
    let mut single_places = None;
    for _ in 0..draws {
        if cancel.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(ClusterError::Cancelled);
        }
        for (o, views) in objects.iter().enumerate() {
            chosen[o] = if multi {
                first_view[o] + rng.random_range(0..views.len())
            } else {
                first_view[o]
            };
        }
        let views: Vec<&[f32]> = chosen.iter().map(|&g| all_views[g]).collect();
        let lookup = |p: usize, x: usize| view_anchor[chosen[p] * a + x];
        let (places, forced) = one_draw(&views, anchors, &lookup, k, cfg.new_kind_distance);
        if draws == 1 {
            single_places = Some(places.clone());
        }
        for p in 0..n {
            if forced[p] {
                forced_count[p] += 1;
            }
            if let Place::Bin(x) = places[p] {
                votes[p * a + x] += 1;
            }
            for q in p + 1..n {
                if places[p] == places[q] {
                    together[p * n + q] += 1;
                    together[q * n + p] += 1;
                }
            }
        }
    }
    let total = draws as f64;
    let (places, agreement) = if let Some(places) = single_places {
        // One draw is its own consensus.
        (places, vec![1.0; n])
    } else {
        // Consensus: average linkage on 1 - (co-association | vote), bins never merging, stop at
        // a majority.
        let u = a + n;
        let mut d = vec![f64::INFINITY; u * u];
        let mut sizes = vec![1.0f64; u];
        for p in 0..n {
            for x in 0..a {
                let c = 1.0 - votes[p * a + x] as f64 / total;
                d[x * u + a + p] = c;
                d[(a + p) * u + x] = c;
            }
            for q in p + 1..n {
                let c = 1.0 - together[p * n + q] as f64 / total;
                d[(a + p) * u + a + q] = c;
                d[(a + q) * u + a + p] = c;
            }
        }
        let (places, _) = agglomerate(&mut d, &mut sizes, a, k, 0.5, false);
        let agreement = (0..n)
            .map(|p| match places[p] {
                Place::Bin(x) => votes[p * a + x] as f64 / total,
                Place::New(_) => {
                    let mates: Vec<usize> = (0..n)
                        .filter(|&q| q != p && places[q] == places[p])
                        .collect();
                    if mates.is_empty() {
                        // Alone: how often no bin took it.
                        1.0 - (0..a).map(|x| votes[p * a + x]).sum::<usize>() as f64 / total
                    } else {
                        mates
                            .iter()
                            .map(|&q| together[p * n + q] as f64 / total)
                            .sum::<f64>()
                            / mates.len() as f64
                    }
                }
            })
            .collect();
        (places, agreement)
    };
    // New clusters take the empty bins, lowest first, in order of their first object.
    let mut empty = (0..k).filter(|b| !seen[*b]);
    let mut new_bin = std::collections::BTreeMap::new();
    let mut bins = Vec::with_capacity(n);
    let mut new_kind = Vec::with_capacity(n);
    for place in &places {
        match *place {
            Place::Bin(x) => {
                bins.push(anchors[x].bin);
                new_kind.push(false);
            }
            Place::New(first) => {
                let bin = match new_bin.get(&first) {
                    Some(&b) => b,
                    None => {
                        // agglomerate keeps at most k clusters, so an empty bin is left.
                        let b = empty.next().ok_or(ClusterError::InvalidK { k, n })?;
                        new_bin.insert(first, b);
                        b
                    }
                };
                bins.push(bin);
                new_kind.push(true);
            }
        }
    }
    let confidence = (0..n)
        .map(|p| {
            let forced = forced_count[p] as f64 / total;
            (agreement[p] * (1.0 - 0.5 * forced)).clamp(0.0, 1.0)
        })
        .collect();
    Ok(BinAssignment {
        bins,
        confidence,
        new_kind,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: f32, y: f32) -> Vec<f32> {
        vec![x, y]
    }

    fn anchor(bin: usize, c: Vec<f32>, items: usize) -> Anchor {
        Anchor {
            bin,
            centroid: c,
            items,
        }
    }

    fn single(objs: &[Vec<f32>]) -> Vec<Vec<&[f32]>> {
        objs.iter().map(|o| vec![o.as_slice()]).collect()
    }

    const CFG: ConstrainedConfig = ConstrainedConfig {
        partitions: 1,
        seed: 0,
        new_kind_distance: 0.5,
    };

    #[test]
    fn like_goes_to_its_bin() {
        let anchors = [anchor(2, v(0.0, 0.0), 5), anchor(0, v(1.0, 0.0), 5)];
        let objs = [v(0.95, 0.05), v(0.02, 0.01), v(1.02, 0.0)];
        let r = assign_to_bins(&single(&objs), &anchors, 3, &CFG).unwrap();
        assert_eq!(r.bins, vec![0, 2, 0]);
        assert_eq!(r.new_kind, vec![false; 3]);
    }

    #[test]
    fn a_kind_is_not_split_to_fill_empty_bins() {
        // No memory, 4 bins, a batch of one kind: everything in one bin.
        let objs = [v(0.0, 0.0), v(0.05, 0.0), v(0.0, 0.05), v(0.04, 0.04)];
        let r = assign_to_bins(&single(&objs), &[], 4, &CFG).unwrap();
        assert_eq!(r.bins, vec![0; 4]);
        // With plain Ward into 4 clusters it would have been split.
        let plain = crate::agglomerative(
            &objs.iter().map(Vec::as_slice).collect::<Vec<_>>(),
            4,
            crate::Linkage::Ward,
        )
        .unwrap();
        assert_eq!(plain, vec![0, 1, 2, 3]);
    }

    #[test]
    fn new_kind_goes_to_an_empty_bin_or_the_closest_with_low_confidence() {
        let objs = [v(0.0, 0.0), v(5.0, 5.0), v(5.0, 5.1)];
        let anchors = [anchor(1, v(0.0, 0.01), 3)];
        let r = assign_to_bins(&single(&objs), &anchors, 3, &CFG).unwrap();
        assert_eq!(r.bins, vec![1, 0, 0]);
        assert_eq!(r.new_kind, vec![false, true, true]);
        assert!(r.confidence.iter().all(|&c| c == 1.0));
        // Every bin full: the new kind joins the closest, with a low confidence.
        let anchors = [anchor(0, v(0.0, 0.0), 3), anchor(1, v(4.0, 4.0), 3)];
        let r = assign_to_bins(&single(&objs), &anchors, 2, &CFG).unwrap();
        assert_eq!(r.bins, vec![0, 1, 1]);
        assert_eq!(r.confidence[0], 1.0);
        assert!(r.confidence[1] <= 0.5 && r.confidence[2] <= 0.5);
    }

    #[test]
    fn two_bins_never_merge_and_mvec_votes() {
        let a0 = [v(0.0, 0.0), v(0.1, 0.0), v(0.0, 0.9)];
        let a1 = [v(1.0, 1.0), v(1.0, 1.1), v(0.1, 0.1)];
        let objects: Vec<Vec<&[f32]>> = a0
            .iter()
            .zip(&a1)
            .map(|(x, y)| vec![x.as_slice(), y.as_slice()])
            .collect();
        let anchors = [anchor(0, v(0.0, 0.0), 4), anchor(1, v(1.0, 1.0), 4)];
        let cfg = ConstrainedConfig {
            partitions: 50,
            seed: 7,
            new_kind_distance: 0.5,
        };
        let r = assign_to_bins(&objects, &anchors, 2, &cfg).unwrap();
        assert!(r.bins.iter().all(|&b| b < 2));
        assert_eq!(r.bins[2], 0, "object 2's views are both closer to bin 0");
        // Deterministic bit for bit.
        assert_eq!(r, assign_to_bins(&objects, &anchors, 2, &cfg).unwrap());
        assert!(r.confidence.iter().all(|c| (0.0..=1.0).contains(c)));
    }

    #[test]
    fn bad_anchors_are_refused() {
        let objs = [v(0.0, 0.0)];
        let dup = [anchor(0, v(0.0, 0.0), 1), anchor(0, v(1.0, 0.0), 1)];
        assert!(assign_to_bins(&single(&objs), &dup, 2, &CFG).is_err());
        let out = [anchor(5, v(0.0, 0.0), 1)];
        assert!(assign_to_bins(&single(&objs), &out, 2, &CFG).is_err());
        let nan = [anchor(0, vec![f32::NAN, 0.0], 1)];
        assert!(assign_to_bins(&single(&objs), &nan, 2, &CFG).is_err());
    }
}
