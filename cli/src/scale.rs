//! `urs bench scale`: session throughput and latency for 1, 2, 4, 8 workers.
//!
//! Each run is a fresh local cell (router hub, consensus, arm-bridge, N workers, camera-edge, each
//! on its own Zenoh session) that sorts the bundled sample `sessions` times back to back. With the
//! synthetic backend every frame takes `hold_ms` without CPU, as on an accelerator, which
//! measures the dispatching itself; with `lite0` it is real CNN inference, bounded by the cores.

use std::time::{Duration, Instant};

use crate::args::camera::CameraArgs;
use anyhow::Context;
use serde::Serialize;
use urs_bus::Counters;

use crate::cell::{args_from, load_workers, CellOptions, LocalCell, ModelOptions, Observer};

/// Options of the scaling benchmark.
#[derive(Debug, Clone, clap::Args)]
pub struct ScaleArgs {
    /// `synthetic` (fixed hold per frame, no CPU) or `lite0` (real inference).
    #[arg(long, default_value = "synthetic")]
    pub backend: String,
    /// Worker counts to run, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    pub workers: Vec<usize>,
    /// Sessions per run (each the whole bundled sample: 28 objects x 4 views).
    #[arg(long, default_value_t = 3)]
    pub sessions: usize,
    /// Synthetic hold per frame, milliseconds.
    #[arg(long, default_value_t = 20)]
    pub hold_ms: u64,
    /// Frames a worker accepts in flight.
    #[arg(long, default_value_t = 4)]
    pub capacity: u32,
    /// One JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// One run.
#[derive(Debug, Clone, Serialize)]
pub struct Run {
    /// `synthetic` or `lite0`.
    pub backend: String,
    /// Workers.
    pub workers: usize,
    /// Frames processed.
    pub frames: usize,
    /// Frames per second while sessions were running (manifest to decision).
    pub frames_per_s: f64,
    /// Sessions per minute.
    pub sessions_per_min: f64,
    /// Manifest to decision, median.
    pub latency_p50_ms: f64,
    /// Manifest to decision, 99th percentile (the worst with few sessions).
    pub latency_p99_ms: f64,
    /// Frames never answered.
    pub lost: usize,
    /// Frames sent again (a worker lost or late).
    pub redispatched: u64,
}

/// The report.
#[derive(Debug, Clone, Serialize)]
pub struct ScaleReport {
    /// Every run.
    pub runs: Vec<Run>,
}

/// The `p` quantile (0..1) of sorted values, nearest rank; 0 when there are none.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Runs the benchmark.
pub async fn run(args: &ScaleArgs) -> anyhow::Result<ScaleReport> {
    let mut runs = Vec::new();
    for &n in &args.workers {
        let cell = format!("scale{n}");
        let capacity = args.capacity.to_string();
        let hold = args.hold_ms.to_string();
        let (model, extra) = match args.backend.as_str() {
            "synthetic" => (
                "efficientnet_lite0".to_string(),
                vec!["--backend", "synthetic", "--hold-ms", &hold],
            ),
            // Plain lite0 (no flip averaging): one network pass per frame, as measured before.
            "lite0" => (
                "efficientnet_lite0".to_string(),
                vec!["--flip", "false", "--sqrt", "false", "--l2", "false"],
            ),
            other => anyhow::bail!("unknown backend {other:?} (synthetic, lite0)"),
        };
        let mut extra: Vec<String> = extra.into_iter().map(String::from).collect();
        extra.extend([
            "--capacity".to_string(),
            capacity,
            "--batch".into(),
            "1".into(),
        ]);
        let workers = load_workers(
            &cell,
            n.max(1),
            &ModelOptions {
                model,
                model_dir: None,
                ort_lib: None,
                threads: 1,
                extra,
            },
        )?;
        let local = LocalCell::start(
            CellOptions {
                cell: cell.clone(),
                recording: None,
                metadata: Default::default(),
                consensus_argv: vec![],
                arm_argv: vec![],
            },
            workers,
        )
        .await?;
        let camera = local.peer().await?;
        let counters = Counters::default();
        let mut latencies = Vec::new();
        let mut frames = 0;
        let mut lost = 0;
        for s in 0..args.sessions {
            let sid = format!("s{s}");
            let camera_args = args_from::<CameraArgs>(&[
                "--cell",
                &cell,
                "--session",
                &sid,
                "--require",
                "consensus,arm-bridge,observer",
            ])?
            .into_config()?;
            let clock: std::sync::Arc<dyn urs_bus::Clock> =
                std::sync::Arc::new(urs_bus::SystemClock);
            let prepared = urs_camera_edge::prepare_from_config(&camera_args, &clock)
                .context("the bundled sample (run from the repository root)")?;
            let observer = Observer::start(local.peer().await?, &cell, &sid, false, 0).await?;
            let t = Instant::now();
            let report =
                urs_camera_edge::run_session(&camera, &prepared, &camera_args, &counters).await?;
            let seen = tokio::time::timeout(Duration::from_secs(120), observer.finish()).await??;
            let decided = seen.decision.map(|(at, _)| at).context("no decision")?;
            latencies.push(decided.duration_since(t).as_secs_f64() * 1e3);
            frames += report.frames;
            lost += report.frames
                - report.per_worker.values().sum::<u64>() as usize
                - report.rejected.len();
        }
        // Throughput over the time the cell spent on sessions (manifest to decision), not over
        // the benchmark's own set-up between sessions.
        let busy_s = latencies.iter().sum::<f64>() / 1e3;
        local.stop().await?;
        latencies.sort_by(f64::total_cmp);
        let run = Run {
            backend: args.backend.clone(),
            workers: n,
            frames,
            frames_per_s: frames as f64 / busy_s,
            sessions_per_min: args.sessions as f64 / busy_s * 60.0,
            latency_p50_ms: percentile(&latencies, 0.5),
            latency_p99_ms: percentile(&latencies, 0.99),
            lost,
            redispatched: counters.get(urs_camera_edge::counters::REDISPATCHED),
        };
        if !args.json {
            println!(
                "{:>9} {:>2} workers: {:>5} frames, {:>7.1} frames/s, {:>5.1} sessions/min, latency p50 {:>7.1} ms p99 {:>7.1} ms, lost {}",
                run.backend, run.workers, run.frames, run.frames_per_s, run.sessions_per_min, run.latency_p50_ms, run.latency_p99_ms, run.lost
            );
        }
        runs.push(run);
    }
    Ok(ScaleReport { runs })
}
