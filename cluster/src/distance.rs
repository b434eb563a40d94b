//! Pairwise Euclidean distances of many vectors as a blocked matrix product.
//!
//! `|a - b|^2 = |a|^2 + |b|^2 - 2 a.b`: the dot products of a block of rows with every later row
//! are one f64 matrix product (ndarray's `dot`, which is matrixmultiply's packed, cache-blocked
//! kernel, SIMD where the CPU has it), so the cost is a GEMM's rather than `n^2 / 2` separate
//! dot products. The product is f64 on the f32 input, so each term `a_c * b_c` is exact and only
//! the sums round: values that sum exactly (small integers, the fixtures' grids and duplicates)
//! give exactly the distances, and the ties, of the per-pair sum. (An f32 product is ~1.6x faster
//! but breaks such exact ties: the tie-heavy fixtures then disagree with scikit-learn. Centring
//! the vectors on their mean would shrink the rounding but break exact ties the same way.)

use ndarray::{s, Array2};
use rayon::prelude::*;

use crate::agglomerative::check_vectors;
use crate::{ClusterError, Linkage, Location};

/// Rows per block: one block's products are `BLOCK x n` f64 (15 MB at n = 7200), and blocks are
/// spread over rayon's threads. Fixed, so a distance's arithmetic never depends on the thread
/// count.
const BLOCK: usize = 256;

/// A squared distance at most this fraction of `|a|^2 + |b|^2` is below the rounding of the
/// product form and is taken as exactly zero (so identical vectors are at distance 0).
const ZERO_FRACTION: f64 = 1e-12;

/// Offset of row `i`'s first pair `(i, i + 1)` in the condensed matrix of `n` objects.
fn row_start(n: usize, i: usize) -> usize {
    i * n - i * (i + 1) / 2
}

/// Condensed Euclidean distance matrix of `vectors` (SciPy's `pdist` order, see
/// [`crate::condensed_index`]), computed as a blocked f64 matrix product.
///
/// Each distance agrees with the exact one to about `1e-12` relative to the vectors' norms; a
/// squared distance below that is returned as 0. The result is
/// deterministic (the same input gives the same bits on the same CPU, on any number of threads);
/// the matrix-product kernel is chosen from the CPU's features at run time, so the last bits may
/// differ between CPUs. Vectors must share one non-zero dimension and be finite.
pub fn pairwise_distances(vectors: &[&[f32]]) -> Result<Vec<f64>, ClusterError> {
    let dim = check_vectors(
        vectors
            .iter()
            .enumerate()
            .map(|(object, v)| (Location { object, view: None }, *v)),
    )?;
    let n = vectors.len();
    if n < 2 {
        return Ok(Vec::new());
    }
    let mut x = Array2::<f64>::zeros((n, dim));
    for (mut row, v) in x.rows_mut().into_iter().zip(vectors) {
        for (o, &value) in row.iter_mut().zip(v.iter()) {
            *o = f64::from(value);
        }
    }
    let norms: Vec<f64> = x.rows().into_iter().map(|r| r.dot(&r)).collect();

    let mut out = vec![0.0f64; n * (n - 1) / 2];
    let mut blocks = Vec::with_capacity(n.div_ceil(BLOCK));
    let mut rest = out.as_mut_slice();
    let mut r0 = 0;
    while r0 < n - 1 {
        let r1 = (r0 + BLOCK).min(n - 1);
        let len = row_start(n, r1) - row_start(n, r0);
        let (block, tail) = rest.split_at_mut(len);
        blocks.push((r0, r1, block));
        rest = tail;
        r0 = r1;
    }
    blocks.into_par_iter().for_each(|(r0, r1, block)| {
        let rows = x.slice(s![r0..r1, ..]);
        let cols = x.slice(s![r0.., ..]);
        let gram = rows.dot(&cols.t());
        let mut at = 0;
        for i in r0..r1 {
            let g = gram.row(i - r0);
            for j in i + 1..n {
                let sum = norms[i] + norms[j];
                let d2 = sum - 2.0 * g[j - r0];
                block[at] = if d2 <= ZERO_FRACTION * sum {
                    0.0
                } else {
                    d2.sqrt()
                };
                at += 1;
            }
        }
    });
    Ok(out)
}

/// [`crate::agglomerative`] for many vectors: the distances come from [`pairwise_distances`]
/// (a blocked matrix product) instead of one exact sum per pair.
///
/// The labels are [`crate::agglomerative`]'s except where two candidate merges tie to within
/// the product's rounding (about `1e-12` of the norms); like it, they are canonical and
/// deterministic. At 7200 x 1280 this is the difference between minutes of scalar arithmetic
/// and about a second of matrix product; for a session's few dozen objects the exact
/// [`crate::agglomerative`] is as fast.
pub fn agglomerative_blocked(
    features: &[&[f32]],
    k: usize,
    linkage: Linkage,
) -> Result<Vec<usize>, ClusterError> {
    crate::agglomerative::cluster_features(features, k, linkage, pairwise_distances)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agglomerative::pairwise;

    fn data(n: usize, dim: usize) -> Vec<Vec<f32>> {
        (0..n)
            .map(|i| {
                (0..dim)
                    .map(|c| ((i * 31 + c * 17) % 23) as f32 * 0.37 + (i % 3) as f32 * 5.0)
                    .collect()
            })
            .collect()
    }

    #[test]
    fn matches_exact_distances() {
        // Several blocks, a ragged last one, and a dimension that is not a multiple of 8.
        for &(n, dim) in &[(2, 3), (7, 21), (BLOCK + 37, 19), (2 * BLOCK + 1, 64)] {
            let v = data(n, dim);
            let refs: Vec<&[f32]> = v.iter().map(Vec::as_slice).collect();
            let exact = pairwise(&refs);
            let fast = pairwise_distances(&refs).unwrap();
            assert_eq!(fast.len(), exact.len());
            let scale = refs
                .iter()
                .map(|r| r.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>())
                .fold(0.0, f64::max)
                .sqrt();
            for (a, b) in fast.iter().zip(&exact) {
                assert!(
                    (a - b).abs() <= 1e-5 * scale,
                    "{a} vs {b} (n {n}, dim {dim})"
                );
            }
        }
    }

    #[test]
    fn identical_vectors_are_at_zero() {
        let v = [
            vec![1.5f32, -2.0, 3.25],
            vec![1.5, -2.0, 3.25],
            vec![0.0, 0.0, 1.0],
        ];
        let refs: Vec<&[f32]> = v.iter().map(Vec::as_slice).collect();
        let d = pairwise_distances(&refs).unwrap();
        assert_eq!(d[0], 0.0);
        assert!(d[1] > 0.0 && d[2] > 0.0);
    }

    #[test]
    fn same_bits_on_any_thread_count() {
        let v = data(3 * BLOCK + 5, 40);
        let refs: Vec<&[f32]> = v.iter().map(Vec::as_slice).collect();
        let many = pairwise_distances(&refs).unwrap();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| pairwise_distances(&refs).unwrap());
        assert!(many
            .iter()
            .zip(&one)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn bad_input_is_an_error() {
        let v = [vec![1.0f32, f32::NAN], vec![0.0, 0.0]];
        let refs: Vec<&[f32]> = v.iter().map(Vec::as_slice).collect();
        assert!(matches!(
            pairwise_distances(&refs),
            Err(ClusterError::NonFinite { .. })
        ));
        assert!(matches!(
            agglomerative_blocked(&[], 1, Linkage::Ward),
            Err(ClusterError::EmptyInput { .. })
        ));
    }
}
