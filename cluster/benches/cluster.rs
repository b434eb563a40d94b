//! Timing of single-view Ward and of MVEC at the paper's scale.
//!
//! Run with `cargo bench -p urs-cluster`. A plain `main` (no criterion) keeps
//! the build light; figures are medians over repeated runs.
//!
//! With `URS_BENCH_FEATURES=<file>` (raw little-endian f32, objects x views x dim in that order,
//! written by `tools/bench_cluster.py`) it times that data instead of its own, so the Python /
//! scikit-learn reference and this bench measure the very same problem in the same run.

use std::hint::black_box;
use std::time::{Duration, Instant};

use urs_cluster::{agglomerative, fixtures, mvec, Linkage, MvecConfig};

const OBJECTS: usize = 28;
const VIEWS: usize = 4;
const DIM: usize = 1280;
const K: usize = 7;

fn median_ms(mut runs: Vec<Duration>) -> f64 {
    runs.sort();
    runs[runs.len() / 2].as_secs_f64() * 1e3
}

fn time_runs(runs: usize, mut f: impl FnMut()) -> Vec<Duration> {
    (0..runs)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed()
        })
        .collect()
}

fn main() {
    let objects = match std::env::var("URS_BENCH_FEATURES") {
        Ok(path) => fixtures::read_views(path.as_ref(), OBJECTS, VIEWS, DIM)
            .unwrap_or_else(|e| panic!("{e}")),
        Err(_) => fixtures::synthetic_views(42, OBJECTS, VIEWS, DIM, K),
    };

    let single: Vec<&[f32]> = objects.iter().map(|views| views[0].as_slice()).collect();
    let ward = time_runs(200, || {
        black_box(agglomerative(black_box(&single), K, Linkage::Ward).ok());
    });
    println!(
        "ward {OBJECTS} x {DIM}: median {:.3} ms over {} runs",
        median_ms(ward.clone()),
        ward.len()
    );

    let multi: Vec<Vec<&[f32]>> = objects
        .iter()
        .map(|views| views.iter().map(Vec::as_slice).collect())
        .collect();
    let cfg = MvecConfig::default();
    let runs = time_runs(11, || {
        black_box(mvec(black_box(&multi), K, &cfg).ok());
    });
    println!(
        "mvec N = {} over {OBJECTS} objects x {VIEWS} views x {DIM}: median {:.3} ms over {} runs",
        cfg.partitions,
        median_ms(runs.clone()),
        runs.len()
    );
}
