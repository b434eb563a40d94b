use kodama::{Dendrogram, LinkageState};
use rayon::prelude::*;

use crate::{ClusterError, Linkage, Location};

/// Largest precomputed distance accepted.
///
/// Ward squares distances and its Lance-Williams update multiplies them by
/// cluster sizes; far beyond this the arithmetic overflows to infinity,
/// `inf - inf` gives NaN, and kodama panics on NaN while sorting its steps.
const MAX_DISTANCE: f64 = 1e100;

/// Position of the pair `(i, j)`, `i < j < n`, in a condensed distance matrix.
///
/// The condensed matrix is the strict upper triangle stored row by row, as
/// SciPy's `pdist` / `squareform` use it: `(0,1), (0,2), .., (0,n-1), (1,2), ..`.
/// The result is meaningless unless `i < j < n`.
pub fn condensed_index(n: usize, i: usize, j: usize) -> usize {
    debug_assert!(i < j && j < n);
    i * n - i * (i + 1) / 2 + (j - i - 1)
}

/// Euclidean distance, accumulated in f64 in a fixed order.
///
/// Component `c` goes to partial sum `c % 8`, each partial sum is accumulated
/// in increasing `c`, and the eight are combined as
/// `((s0+s1)+(s2+s3))+((s4+s5)+(s6+s7))`. Rust never reassociates float
/// arithmetic, so this order (and thus every bit of the result) is fixed,
/// while the eight independent lanes still let the compiler use SIMD.
pub(crate) fn euclidean(a: &[f32], b: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for lane in 0..8 {
            let d = f64::from(x[lane]) - f64::from(y[lane]);
            acc[lane] += d * d;
        }
    }
    for (lane, (x, y)) in ra.iter().zip(rb).enumerate() {
        let d = f64::from(*x) - f64::from(*y);
        acc[lane] += d * d;
    }
    let sum = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
    sum.sqrt()
}

/// Condensed Euclidean distance matrix of `vectors`, pairs in condensed order.
///
/// Rows are spread over rayon's threads; each distance is [`euclidean`]'s, so the bits do not
/// depend on the thread count.
pub(crate) fn pairwise(vectors: &[&[f32]]) -> Vec<f64> {
    let n = vectors.len();
    let mut out = vec![0.0f64; n * n.saturating_sub(1) / 2];
    let mut rows = Vec::with_capacity(n);
    let mut rest = out.as_mut_slice();
    for i in 0..n.saturating_sub(1) {
        let (row, tail) = rest.split_at_mut(n - 1 - i);
        rows.push((i, row));
        rest = tail;
    }
    rows.into_par_iter().with_min_len(16).for_each(|(i, row)| {
        for (o, b) in row.iter_mut().zip(&vectors[i + 1..]) {
            *o = euclidean(vectors[i], b);
        }
    });
    out
}

/// Checks that all vectors share one non-zero dimension and are finite; returns it.
pub(crate) fn check_vectors<'a>(
    mut vectors: impl Iterator<Item = (Location, &'a [f32])>,
) -> Result<usize, ClusterError> {
    let Some((first_loc, first)) = vectors.next() else {
        return Ok(0);
    };
    let dim = first.len();
    if dim == 0 {
        return Err(ClusterError::ZeroDimension {
            location: first_loc,
        });
    }
    for (location, v) in std::iter::once((first_loc, first)).chain(vectors) {
        if v.len() != dim {
            return Err(ClusterError::DimensionMismatch {
                location,
                expected: dim,
                found: v.len(),
            });
        }
        if let Some((component, &value)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(ClusterError::NonFinite {
                location,
                component,
                value,
            });
        }
    }
    Ok(dim)
}

pub(crate) fn check_k(k: usize, n: usize) -> Result<(), ClusterError> {
    if k == 0 || k > n {
        return Err(ClusterError::InvalidK { k, n });
    }
    Ok(())
}

/// Reusable scratch space, so that MVEC's many small clusterings do not allocate.
pub(crate) struct Engine {
    state: LinkageState<f64>,
    dendrogram: Dendrogram<f64>,
    parent: Vec<usize>,
    step_leaf: Vec<usize>,
    first_seen: Vec<usize>,
}

impl Engine {
    pub(crate) fn new() -> Self {
        Engine {
            state: LinkageState::new(),
            dendrogram: Dendrogram::new(0),
            parent: Vec::new(),
            step_leaf: Vec::new(),
            first_seen: Vec::new(),
        }
    }

    /// Clusters `n` objects given their condensed distances (which are
    /// overwritten) into `k` clusters; canonical labels go to `labels`.
    ///
    /// The caller has checked `1 <= k <= n`, the length of `condensed` and that
    /// every distance is finite and in range.
    pub(crate) fn cluster(
        &mut self,
        condensed: &mut [f64],
        n: usize,
        k: usize,
        linkage: Linkage,
        labels: &mut Vec<usize>,
    ) {
        labels.clear();
        // Both extremes have one possible answer; skipping the linkage also
        // keeps n = 1 away from kodama altogether.
        if k >= n {
            labels.extend(0..n);
            return;
        }
        if k <= 1 {
            labels.resize(n, 0);
            return;
        }
        kodama::linkage_with(
            &mut self.state,
            condensed,
            n,
            crate::linkage::kodama_method(linkage),
            &mut self.dendrogram,
        );
        self.cut(n, k, labels);
    }

    /// Flat cut into `k` clusters: replays the first `n - k` merges.
    ///
    /// kodama returns the steps sorted by merge height, and names the cluster
    /// created by step `s` as `n + s` (SciPy's convention), so the state after
    /// `n - k` steps is exactly the `k`-cluster level of the dendrogram, which
    /// is what scikit-learn's `_hc_cut` extracts.
    fn cut(&mut self, n: usize, k: usize, labels: &mut Vec<usize>) {
        self.parent.clear();
        self.parent.extend(0..n);
        self.step_leaf.clear();
        for step in self.dendrogram.steps().iter().take(n - k) {
            let a = leaf_of(&self.step_leaf, n, step.cluster1);
            let b = leaf_of(&self.step_leaf, n, step.cluster2);
            let (a, b) = (find(&mut self.parent, a), find(&mut self.parent, b));
            let (root, child) = if a < b { (a, b) } else { (b, a) };
            self.parent[child] = root;
            self.step_leaf.push(root);
        }
        // Roots are leaf indices, so a dense table gives canonical labels
        // without hashing.
        self.first_seen.clear();
        self.first_seen.resize(n, usize::MAX);
        let mut next = 0;
        for leaf in 0..n {
            let root = find(&mut self.parent, leaf);
            if self.first_seen[root] == usize::MAX {
                self.first_seen[root] = next;
                next += 1;
            }
            labels.push(self.first_seen[root]);
        }
    }
}

/// A leaf of kodama cluster `cluster`: itself for a leaf, else the root
/// recorded when step `cluster - n` merged it.
fn leaf_of(step_leaf: &[usize], n: usize, cluster: usize) -> usize {
    if cluster < n {
        cluster
    } else {
        step_leaf[cluster - n]
    }
}

fn find(parent: &mut [usize], mut x: usize) -> usize {
    while parent[x] != x {
        parent[x] = parent[parent[x]];
        x = parent[x];
    }
    x
}

/// Clusters one feature vector per object into `k` clusters (Euclidean metric).
///
/// Equivalent to scikit-learn's
/// `AgglomerativeClustering(n_clusters=k, linkage=linkage).fit(features).labels_`
/// up to renaming of the clusters; the labels returned here are canonical
/// (see [`crate::canonical_labels`]). Distances are computed in f64 from the
/// f32 input in a fixed order, so the result is bit-reproducible.
pub fn agglomerative(
    features: &[&[f32]],
    k: usize,
    linkage: Linkage,
) -> Result<Vec<usize>, ClusterError> {
    cluster_features(features, k, linkage, |features| {
        check_vectors(
            features
                .iter()
                .enumerate()
                .map(|(object, v)| (Location { object, view: None }, *v)),
        )?;
        Ok(pairwise(features))
    })
}

/// What every clustering of feature vectors shares: the input checks, the condensed distances
/// (`distances`: exact per pair, or [`crate::distance::pairwise_distances`]) and the merge.
pub(crate) fn cluster_features(
    features: &[&[f32]],
    k: usize,
    linkage: Linkage,
    distances: impl FnOnce(&[&[f32]]) -> Result<Vec<f64>, ClusterError>,
) -> Result<Vec<usize>, ClusterError> {
    let n = features.len();
    if n == 0 {
        return Err(ClusterError::EmptyInput {
            what: "no feature vectors to cluster",
        });
    }
    check_k(k, n)?;
    let mut condensed = distances(features)?;
    let mut labels = Vec::with_capacity(n);
    Engine::new().cluster(&mut condensed, n, k, linkage, &mut labels);
    Ok(labels)
}

/// Clusters `n` objects into `k` clusters from precomputed pairwise distances.
///
/// `condensed` is the strict upper triangle of the distance matrix, row by row
/// (SciPy's condensed form, see [`condensed_index`]), of length `n*(n-1)/2`.
/// Equivalent to scikit-learn's `AgglomerativeClustering(n_clusters=k,
/// metric="precomputed", linkage=linkage)` up to renaming of the clusters.
/// Ward is accepted too (scikit-learn refuses it), and treats the distances as
/// Euclidean. Distances must be finite, non-negative and at most 1e100.
pub fn agglomerative_precomputed(
    condensed: &[f64],
    n: usize,
    k: usize,
    linkage: Linkage,
) -> Result<Vec<usize>, ClusterError> {
    if n == 0 {
        return Err(ClusterError::EmptyInput {
            what: "no objects to cluster",
        });
    }
    check_k(k, n)?;
    let expected = n * (n - 1) / 2;
    if condensed.len() != expected {
        return Err(ClusterError::CondensedLength {
            len: condensed.len(),
            expected,
            n,
        });
    }
    check_distances(condensed, n)?;
    let mut condensed = condensed.to_vec();
    let mut labels = Vec::with_capacity(n);
    Engine::new().cluster(&mut condensed, n, k, linkage, &mut labels);
    Ok(labels)
}

fn check_distances(condensed: &[f64], n: usize) -> Result<(), ClusterError> {
    let valid = |d: f64| d.is_finite() && (0.0..=MAX_DISTANCE).contains(&d);
    let Some(bad) = condensed.iter().position(|&d| !valid(d)) else {
        return Ok(());
    };
    // Only the error path needs (i, j), so it is recovered here rather than
    // tracked in the scan.
    let mut i = 0;
    let mut row_start = 0;
    while row_start + (n - 1 - i) <= bad {
        row_start += n - 1 - i;
        i += 1;
    }
    Err(ClusterError::InvalidDistance {
        i,
        j: i + 1 + (bad - row_start),
        value: condensed[bad],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn condensed_index_is_row_major() {
        let n = 5;
        let mut expected = 0;
        for i in 0..n {
            for j in i + 1..n {
                assert_eq!(condensed_index(n, i, j), expected);
                expected += 1;
            }
        }
    }

    #[test]
    fn invalid_distance_reports_pair() {
        let n = 5;
        for i in 0..n {
            for j in i + 1..n {
                let mut d = vec![1.0; n * (n - 1) / 2];
                d[condensed_index(n, i, j)] = f64::NAN;
                match check_distances(&d, n) {
                    Err(ClusterError::InvalidDistance { i: ei, j: ej, .. }) => {
                        assert_eq!((ei, ej), (i, j))
                    }
                    other => panic!("unexpected {other:?}"),
                }
            }
        }
    }

    #[test]
    fn euclidean_matches_naive() {
        let a: Vec<f32> = (0..21).map(|x| x as f32 * 0.5).collect();
        let b: Vec<f32> = (0..21).map(|x| (x as f32).sin()).collect();
        let naive: f64 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!((euclidean(&a, &b) - naive).abs() < 1e-12);
        assert_eq!(euclidean(&a, &a), 0.0);
    }
}
