//! Feature data for the benchmarks (`cargo bench -p urs-cluster`, `cargo bench -p urs-eval`) and
//! `tools/bench_cluster.py`, which must time the very same numbers.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Clustered random views, `objects x views x dim`: object `i` scatters uniformly by ±1 around
/// centre `i % k`, the `k` centres uniform in ±2 (ChaCha8 seeded with `seed`).
pub fn synthetic_views(
    seed: u64,
    objects: usize,
    views: usize,
    dim: usize,
    k: usize,
) -> Vec<Vec<Vec<f32>>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centers: Vec<Vec<f32>> = (0..k.max(1))
        .map(|_| (0..dim).map(|_| rng.random_range(-2.0f32..2.0)).collect())
        .collect();
    (0..objects)
        .map(|i| {
            (0..views)
                .map(|_| {
                    centers[i % centers.len()]
                        .iter()
                        .map(|c| c + rng.random_range(-1.0f32..1.0))
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// Reads raw little-endian f32 values laid out `objects x views x dim`.
pub fn read_views(
    path: &std::path::Path,
    objects: usize,
    views: usize,
    dim: usize,
) -> Result<Vec<Vec<Vec<f32>>>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    if bytes.len() != objects * views * dim * 4 {
        return Err(format!(
            "{}: {} bytes, expected {objects} x {views} x {dim} f32",
            path.display(),
            bytes.len()
        ));
    }
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(values
        .chunks_exact(views * dim)
        .map(|o| o.chunks_exact(dim).map(<[f32]>::to_vec).collect())
        .collect())
}
