//! Timing of the single-view protocol as `urs eval` runs it: 1000 seeded problems, each one
//! random view per object, Ward into k clusters, NMI and purity against the labels.
//!
//! Run with `cargo bench -p urs-eval --bench study`. With `URS_BENCH_FEATURES=<file>` (raw
//! little-endian f32, objects x views x dim, written by `tools/bench_cluster.py`) and
//! `URS_BENCH_LABELS=<comma-separated labels>` it times that data, so the scikit-learn loop and this
//! bench measure the same problems' sizes in the same run. Otherwise clustered random data.

use std::hint::black_box;
use std::time::{Duration, Instant};

use urs_cluster::{fixtures, Linkage};
use urs_eval::protocol::{single_view_study, Clusterer};

const OBJECTS: usize = 28;
const VIEWS: usize = 4;
const DIM: usize = 1280;
const K: usize = 7;
const PROBLEMS: usize = 1000;

fn features() -> Vec<Vec<Vec<f32>>> {
    match std::env::var("URS_BENCH_FEATURES") {
        Ok(path) => fixtures::read_views(path.as_ref(), OBJECTS, VIEWS, DIM)
            .unwrap_or_else(|e| panic!("{e}")),
        Err(_) => fixtures::synthetic_views(42, OBJECTS, VIEWS, DIM, K),
    }
}

fn labels() -> Vec<usize> {
    match std::env::var("URS_BENCH_LABELS") {
        Ok(s) => s
            .split(',')
            .map(|l| {
                l.trim()
                    .parse()
                    .unwrap_or_else(|e| panic!("URS_BENCH_LABELS: {e}"))
            })
            .collect(),
        Err(_) => (0..OBJECTS).map(|i| i % K).collect(),
    }
}

fn main() {
    let objects = features();
    let truth = labels();
    let views: Vec<Vec<&[f32]>> = objects
        .iter()
        .map(|v| v.iter().map(Vec::as_slice).collect())
        .collect();
    let clusterer = Clusterer::Agglomerative {
        linkage: Linkage::Ward,
    };
    let mut runs: Vec<Duration> = Vec::new();
    let mut nmi = 0.0;
    for _ in 0..11 {
        let start = Instant::now();
        let stats = single_view_study(black_box(&views), &truth, K, clusterer, PROBLEMS, 0, &|| {})
            .unwrap_or_else(|e| panic!("study: {e}"));
        runs.push(start.elapsed());
        nmi = stats.nmi_mean;
    }
    runs.sort();
    println!(
        "study {PROBLEMS} problems x {OBJECTS} objects x {DIM}: median {:.3} ms over {} runs (NMI {nmi:.4}, {} threads)",
        runs[runs.len() / 2].as_secs_f64() * 1e3,
        runs.len(),
        rayon::current_num_threads()
    );
}
