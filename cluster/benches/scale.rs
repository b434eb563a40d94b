//! Clustering cost as the problem grows: one large Ward, or one MVEC, timed once per process so
//! that the process's peak memory (`VmHWM`) is this problem's.
//!
//! Driven by `tools/bench_scale.py`, which times scikit-learn on the very same numbers in the
//! same run:
//!
//! ```text
//! cargo bench -p urs-cluster --bench scale -- ward  FILE.f32 N DIM K [exact]
//! cargo bench -p urs-cluster --bench scale -- mvec  FILE.f32 OBJECTS VIEWS DIM K
//! ```
//!
//! `FILE.f32` is raw little-endian f32, row by row (objects x views x dim for `mvec`). `ward`
//! clusters with [`urs_cluster::agglomerative_blocked`] (distances as a blocked matrix product),
//! or with the exact per-pair [`urs_cluster::agglomerative`] when `exact` is given. Each prints
//! one line `RESULT <mode> ms=<wall ms> peak_kib=<VmHWM> labels=<comma-separated>`.

use std::time::Instant;

use urs_cluster::{
    agglomerative, agglomerative_blocked, fixtures, mvec, pairwise_distances, Linkage, MvecConfig,
};

fn peak_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

fn arg(args: &[String], i: usize) -> usize {
    args.get(i)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("argument {i} must be a number; see the doc comment"))
}

fn print(mode: &str, ms: f64, labels: &[usize]) {
    let labels: Vec<String> = labels.iter().map(usize::to_string).collect();
    println!(
        "RESULT {mode} ms={ms:.1} peak_kib={} labels={}",
        peak_kib(),
        labels.join(",")
    );
}

fn main() {
    // `cargo bench` passes `--bench` to harness-less benches too.
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let Some(mode) = args.first() else {
        eprintln!("usage: see the doc comment of cluster/benches/scale.rs");
        return;
    };
    let path = std::path::PathBuf::from(args.get(1).expect("FILE.f32"));
    match mode.as_str() {
        "ward" => {
            let (n, dim, k) = (arg(&args, 2), arg(&args, 3), arg(&args, 4));
            let rows = fixtures::read_views(&path, n, 1, dim).unwrap_or_else(|e| panic!("{e}"));
            let refs: Vec<&[f32]> = rows.iter().map(|v| v[0].as_slice()).collect();
            let exact = args.get(5).is_some_and(|a| a == "exact");
            let start = Instant::now();
            let labels = if exact {
                agglomerative(&refs, k, Linkage::Ward)
            } else {
                agglomerative_blocked(&refs, k, Linkage::Ward)
            }
            .unwrap_or_else(|e| panic!("{e}"));
            let ms = start.elapsed().as_secs_f64() * 1e3;
            if !exact {
                let start = Instant::now();
                let d = pairwise_distances(&refs).unwrap_or_else(|e| panic!("{e}"));
                let dist_ms = start.elapsed().as_secs_f64() * 1e3;
                println!("distances alone: {dist_ms:.1} ms ({} pairs)", d.len());
            }
            print(if exact { "ward-exact" } else { "ward" }, ms, &labels);
        }
        "mvec" => {
            let (objects, views, dim, k) =
                (arg(&args, 2), arg(&args, 3), arg(&args, 4), arg(&args, 5));
            let data =
                fixtures::read_views(&path, objects, views, dim).unwrap_or_else(|e| panic!("{e}"));
            let refs: Vec<Vec<&[f32]>> = data
                .iter()
                .map(|v| v.iter().map(Vec::as_slice).collect())
                .collect();
            let start = Instant::now();
            let result = mvec(&refs, k, &MvecConfig::default()).unwrap_or_else(|e| panic!("{e}"));
            let ms = start.elapsed().as_secs_f64() * 1e3;
            print("mvec", ms, &result.labels);
        }
        other => eprintln!("unknown mode {other}; see the doc comment"),
    }
}
