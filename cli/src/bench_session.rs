//! `urs bench session`: how long a session takes as a user sees it, from the manifest to the
//! decision, through the real multi-process cell.
//!
//! Every role is its own OS process of this binary, all Zenoh clients of one `urs node router` on
//! loopback: consensus, the arm-bridge (simulated arm, motions take no time), `--workers` inference
//! workers, and one `urs node camera-edge` per session, on the bundled sample (28 objects x 4
//! views). This process only watches, as an observer of the cell ([`crate::cell::Observer`]).
//!
//! The latency of a session runs from its manifest's `created_ns` (camera-edge opens the session,
//! before localisation) to the moment the decision reaches the observer. It is split into stages
//! from timestamps the nodes publish (the manifest's `created_ns`, each feature vector's
//! `compute_us`, its worker) and the arrival times of the messages at the observer; all processes
//! share the host's clock:
//!
//! - `prepare`: camera-edge's localisation and crop of every view, encoding and publishing the
//!   manifest (`created_ns` to the manifest seen);
//! - `inference`: the busiest worker's compute time (the sum of the `compute_us` of its feature
//!   vectors: decode, crop, resize, normalise, the CNN, flip pass, post-processing);
//! - `dispatch`: the rest of the frames' window (manifest seen to the last feature vector seen,
//!   minus `inference`): sending frames, queueing, transport, the workers' idle time;
//! - `decision`: the last feature vector seen to the decision seen (consensus's clustering and
//!   its transport); `consensus_clustering` is the part consensus logs as its own (`decided ...
//!   ms=`), `null` when its log does not say.
//!
//! These four add up to the latency. After it: `arm_planning`, the decision seen to the first arm
//! command seen (the arm-bridge plans every pick and journals the session before the first
//! command). Before it, and not part of it: `camera_start`, from starting the camera-edge process
//! to `created_ns` (process start, the Zenoh session, reading the folder).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context};
use serde::Serialize;
use urs_bus::zenoh::Session;
use urs_bus::{BusConfig, Clock, Mode, SystemClock};
use urs_protocol::Key;

use crate::cell::Observer;
use crate::scale::percentile;

/// Options of the session benchmark.
#[derive(Debug, Clone, clap::Args)]
pub struct SessionBenchArgs {
    /// Worker counts to run, comma-separated (a fresh cell for each).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub workers: Vec<usize>,
    /// Sessions measured per worker count (each the whole sample).
    #[arg(long, default_value_t = 10)]
    pub sessions: usize,
    /// Sessions run first and not counted (the first one pays for warming up ONNX Runtime).
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Folder of images (default: the bundled sample, samples/tools-blc2).
    #[arg(long)]
    pub sample: Option<PathBuf>,
    /// Model id of the workers (as `urs demo`).
    #[arg(long, default_value = urs_embed::EmbedConfig::DEFAULT_MODEL)]
    pub model: String,
    /// Folder of model manifests (default: $URS_MODEL_DIR or ./models).
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// ONNX Runtime library (default: $ORT_DYLIB_PATH or the one in ./.venv).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// ONNX Runtime threads per worker.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// More options for every worker, as one string of words (e.g. `--batch 1 --flip false`).
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub worker_args: String,
    /// Give up on a session after this long, seconds.
    #[arg(long, default_value_t = 120)]
    pub timeout_s: u64,
    /// Keep the processes' logs (printed on stderr where they are).
    #[arg(long)]
    pub keep_logs: bool,
    /// One JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// What the sessions ran with.
#[derive(Debug, Clone, Serialize)]
pub struct Recipe {
    /// Model id.
    pub model: String,
    /// Feature space the workers published (model id and recipe).
    pub feature_space: Option<String>,
    /// sha256 of the model file.
    pub model_sha256: String,
    /// Side of the network's square input.
    pub input_size: u32,
    /// Feature dimension.
    pub feature_dim: usize,
    /// ONNX Runtime threads per worker.
    pub threads: usize,
    /// The extra worker options given.
    pub worker_args: Vec<String>,
    /// Clustering method run by consensus.
    pub method: Option<String>,
    /// Objects per session.
    pub objects: usize,
    /// Views (frames) per session.
    pub views: usize,
    /// The sample.
    pub sample: PathBuf,
    /// `release`, or `debug` (a dev-profile binary: slower image work).
    pub build: &'static str,
    /// What the latency and the stages measure.
    pub latency: &'static str,
}

/// Mean time per session of each stage, milliseconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stages {
    /// camera-edge: localisation and crop of every view, publishing the manifest.
    pub prepare: f64,
    /// Frames' window not spent computing on the busiest worker.
    pub dispatch: f64,
    /// The busiest worker's compute time.
    pub inference: f64,
    /// Last feature vector to the decision.
    pub decision: f64,
    /// Consensus's own clustering time, from its log (part of `decision`).
    pub consensus_clustering: Option<f64>,
    /// Decision to the first arm command (after the latency).
    pub arm_planning: Option<f64>,
    /// Starting camera-edge to its manifest's `created_ns` (before the latency).
    pub camera_start: f64,
}

/// One worker count.
#[derive(Debug, Clone, Serialize)]
pub struct Run {
    /// Workers.
    pub workers: usize,
    /// Sessions measured.
    pub sessions: usize,
    /// Manifest to decision, median.
    pub p50_ms: f64,
    /// Manifest to decision, 99th percentile (the worst with few sessions).
    pub p99_ms: f64,
    /// Mean of the latency (the stages in it add up to this).
    pub mean_ms: f64,
    /// Every session's latency, in order.
    pub latencies_ms: Vec<f64>,
    /// The warm-up sessions' latencies (not counted).
    pub warmup_ms: Vec<f64>,
    /// Mean per session of each stage.
    pub stages_ms: Stages,
    /// Each stage's share of the mean latency (`prepare`, `dispatch`, `inference`, `decision`).
    pub share: BTreeMap<String, f64>,
    /// Frames computed per worker, over the measured sessions.
    pub frames_per_worker: BTreeMap<String, u64>,
    /// Frames camera-edge sent again (a worker lost or late), over the measured sessions.
    pub redispatched: u64,
}

/// The report.
#[derive(Debug, Clone, Serialize)]
pub struct SessionBenchReport {
    /// What ran.
    pub recipe: Recipe,
    /// One per worker count.
    pub runs: Vec<Run>,
}

const LATENCY: &str =
    "manifest created_ns (camera-edge opens the session, before localisation) to \
the decision seen by an observer; stages_ms are means per session: prepare + dispatch + inference \
+ decision = mean_ms; arm_planning follows the decision and camera_start precedes the manifest";

/// One measured session.
#[derive(Debug, Clone, Default)]
struct SessionTimes {
    latency: f64,
    stages: Stages,
    per_worker: BTreeMap<String, u64>,
    redispatched: u64,
}

/// A child process killed when dropped.
struct Proc {
    name: String,
    child: Child,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The long-running processes of one cell, and where their logs go.
struct ProcessCell {
    cell: String,
    endpoint: String,
    dir: PathBuf,
    keep: bool,
    exe: PathBuf,
    nodes: Vec<Proc>,
}

impl ProcessCell {
    fn bus(&self) -> Vec<String> {
        ["--mode", "client", "--connect", &self.endpoint]
            .map(String::from)
            .to_vec()
    }

    fn spawn(&self, name: &str, args: &[String], stdout: Stdio) -> anyhow::Result<Proc> {
        let log = self.dir.join(format!("{name}.log"));
        let file =
            std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let child = Command::new(&self.exe)
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(file)
            .spawn()
            .with_context(|| format!("starting {name} ({})", self.exe.display()))?;
        Ok(Proc {
            name: name.to_string(),
            child,
        })
    }

    fn node(&mut self, name: &str, kind: &str, extra: &[String]) -> anyhow::Result<()> {
        let mut args = vec!["node".to_string(), kind.to_string()];
        args.extend(self.bus());
        args.extend(["--cell".to_string(), self.cell.clone()]);
        args.extend(extra.iter().cloned());
        let p = self.spawn(name, &args, Stdio::null())?;
        self.nodes.push(p);
        Ok(())
    }

    /// The first node that exited, with its log's tail.
    fn check_alive(&mut self) -> anyhow::Result<()> {
        for p in &mut self.nodes {
            if let Some(status) = p.child.try_wait()? {
                bail!(
                    "{} exited ({status}):\n{}",
                    p.name,
                    log_tail(&self.dir.join(format!("{}.log", p.name)), 20)
                );
            }
        }
        Ok(())
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }
}

impl Drop for ProcessCell {
    fn drop(&mut self) {
        // Workers, consensus and the arm-bridge first; the router last.
        while let Some(p) = self.nodes.pop() {
            drop(p);
        }
        if self.keep || std::thread::panicking() {
            eprintln!("bench session: logs kept in {}", self.dir.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

fn log_tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

/// Consensus's own time for a session's decision: the `ms=` of its `decided` log line.
fn clustering_ms(log: &str, sid: &str) -> Option<f64> {
    let quoted = format!("session=\"{sid}\"");
    let plain = format!("session={sid} ");
    log.lines()
        .filter(|l| l.contains("decided") && (l.contains(&quoted) || l.contains(&plain)))
        .find_map(|l| {
            let rest = l.split(" ms=").nth(1)?;
            let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
            digits.parse::<f64>().ok()
        })
}

/// Waits until `n` distinct workers have a liveliness token in the cell (their model is loaded).
async fn wait_for_workers(
    session: &Session,
    cell: &str,
    n: usize,
    timeout: Duration,
) -> anyhow::Result<()> {
    let key = urs_protocol::keys::select::workers(cell);
    let sub = session
        .liveliness()
        .declare_subscriber(&key)
        .history(true)
        .await
        .map_err(|e| anyhow!("liveliness subscribe {key}: {e}"))?;
    let mut live: BTreeMap<String, usize> = BTreeMap::new();
    let deadline = tokio::time::Instant::now() + timeout;
    while live.values().filter(|c| **c > 0).count() < n {
        let sample = tokio::time::timeout_at(deadline, sub.recv_async())
            .await
            .map_err(|_| {
                anyhow!(
                    "only {} of {n} workers came up in {} s",
                    live.values().filter(|c| **c > 0).count(),
                    timeout.as_secs()
                )
            })?
            .map_err(|e| anyhow!("liveliness {key}: {e}"))?;
        if let Ok(Key::Worker { worker, .. }) = Key::parse(sample.key_expr().as_str()) {
            let c = live.entry(worker).or_default();
            match sample.kind() {
                urs_bus::zenoh::sample::SampleKind::Put => *c += 1,
                urs_bus::zenoh::sample::SampleKind::Delete => *c = c.saturating_sub(1),
            }
        }
    }
    Ok(())
}

fn ms_between(from: Instant, to: Instant) -> f64 {
    to.saturating_duration_since(from).as_secs_f64() * 1e3
}

/// Runs one session (a camera-edge process) and times its stages.
async fn one_session(
    cell: &mut ProcessCell,
    observer_bus: &BusConfig,
    sample: &Path,
    sid: &str,
    timeout: Duration,
    recipe: &mut Option<(Option<String>, String, usize, usize)>,
) -> anyhow::Result<SessionTimes> {
    cell.check_alive()?;
    let observer = Observer::start(
        urs_bus::open(observer_bus).await?,
        &cell.cell,
        sid,
        false,
        0,
    )
    .await
    .context("starting the observer")?;
    let mut args = vec!["node".to_string(), "camera-edge".to_string()];
    args.extend(cell.bus());
    args.extend(
        [
            "--cell",
            &cell.cell,
            "--session",
            sid,
            "--source",
            &sample.display().to_string(),
            "--require",
            "consensus,arm-bridge,observer",
            "--no-state-dir",
        ]
        .map(String::from),
    );
    let (ref_instant, ref_ns) = (Instant::now(), SystemClock.now_ns());
    let mut camera = cell.spawn("camera-edge", &args, Stdio::piped())?;
    let stdout = camera.child.stdout.take();
    let out_reader = tokio::task::spawn_blocking(move || {
        let mut text = String::new();
        if let Some(mut s) = stdout {
            use std::io::Read;
            let _ = s.read_to_string(&mut text);
        }
        text
    });
    let seen = tokio::time::timeout(timeout, observer.finish())
        .await
        .map_err(|_| {
            anyhow!(
                "session {sid}: no decision and arm completion in {} s:\n{}",
                timeout.as_secs(),
                log_tail(&cell.dir.join("camera-edge.log"), 20)
            )
        })??;
    // camera-edge exits once it has seen the arm complete the session.
    let exit = tokio::task::spawn_blocking(move || {
        let status = camera.child.wait();
        (camera, status)
    });
    let (_camera, status) = tokio::time::timeout(timeout, exit)
        .await
        .map_err(|_| anyhow!("session {sid}: camera-edge did not exit"))??;
    let status = status?;
    let report_text = out_reader.await?;
    if let Some(e) = &seen.error {
        bail!(
            "session {sid} failed in {}: {:?}: {}",
            e.stage,
            e.code,
            e.reason
        );
    }
    if !status.success() {
        bail!(
            "session {sid}: camera-edge exited {status}:\n{}",
            log_tail(&cell.dir.join("camera-edge.log"), 20)
        );
    }
    let report: serde_json::Value = report_text
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .and_then(|l| serde_json::from_str(l).ok())
        .unwrap_or(serde_json::Value::Null);

    let (manifest_at, manifest) = seen
        .manifest
        .as_ref()
        .ok_or_else(|| anyhow!("session {sid}: the observer saw no manifest"))?;
    let (decided_at, decision) = seen
        .decision
        .as_ref()
        .ok_or_else(|| anyhow!("session {sid}: the observer saw no decision"))?;
    let last_features = seen
        .features_at
        .iter()
        .max()
        .copied()
        .ok_or_else(|| anyhow!("session {sid}: the observer saw no features"))?;
    // The manifest's creation on this process's monotonic time line (same host, same clock).
    let created_ms = (manifest.created_ns as f64 - ref_ns as f64) / 1e6;
    let at = |i: Instant| ms_between(ref_instant, i);
    let mut busy: BTreeMap<&str, u64> = BTreeMap::new();
    let mut per_worker: BTreeMap<String, u64> = BTreeMap::new();
    for (w, us) in seen.features_from.iter().zip(&seen.compute_us) {
        *busy.entry(w.as_str()).or_default() += us;
        *per_worker.entry(w.clone()).or_default() += 1;
    }
    let inference = busy.values().max().copied().unwrap_or(0) as f64 / 1e3;
    let window = ms_between(*manifest_at, last_features);
    let stages = Stages {
        prepare: at(*manifest_at) - created_ms,
        dispatch: (window - inference).max(0.0),
        inference,
        decision: ms_between(last_features, *decided_at),
        consensus_clustering: clustering_ms(&cell.log("consensus"), sid),
        arm_planning: seen
            .commands_at
            .iter()
            .min()
            .map(|c| ms_between(*decided_at, *c)),
        camera_start: created_ms,
    };
    if recipe.is_none() {
        *recipe = Some((
            seen.feature_space.clone(),
            decision.method.to_string(),
            manifest.objects.len(),
            manifest.frame_count(),
        ));
    }
    Ok(SessionTimes {
        latency: at(*decided_at) - created_ms,
        stages,
        per_worker,
        redispatched: report["redispatched"].as_u64().unwrap_or(0),
    })
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        0.0
    } else {
        s / n as f64
    }
}

fn mean_opt(v: &[Option<f64>]) -> Option<f64> {
    if v.iter().any(Option::is_none) {
        return None;
    }
    Some(mean(v.iter().flatten().copied()))
}

/// Runs the benchmark.
pub async fn run(args: &SessionBenchArgs) -> anyhow::Result<SessionBenchReport> {
    anyhow::ensure!(args.sessions > 0, "--sessions must be at least 1");
    let exe = std::env::current_exe().context("the path of this binary")?;
    let sample = args
        .sample
        .clone()
        .unwrap_or_else(urs_vision::bundled_sample_dir);
    let sample = sample.canonicalize().with_context(|| {
        format!(
            "the sample {} (run from the repository root)",
            sample.display()
        )
    })?;
    let model_dir = args
        .model_dir
        .clone()
        .unwrap_or_else(urs_embed::default_model_dir);
    let model = urs_embed::model::ResolvedModel::find(&model_dir, &args.model)
        .context("the model (run tools/setup.sh first)")?;
    let worker_args: Vec<String> = args
        .worker_args
        .split_whitespace()
        .map(String::from)
        .collect();
    let timeout = Duration::from_secs(args.timeout_s);
    let mut seen_recipe = None;
    let mut runs = Vec::new();
    for &n in &args.workers {
        let n = n.max(1);
        let cell_id = format!("bench{n}");
        let port = urs_bus::free_loopback_port()?;
        let dir =
            std::env::temp_dir().join(format!("urs-bench-session-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut cell = ProcessCell {
            cell: cell_id.clone(),
            endpoint: format!("tcp/127.0.0.1:{port}"),
            dir,
            keep: args.keep_logs,
            exe: exe.clone(),
            nodes: Vec::new(),
        };
        let router = cell.spawn(
            "router",
            &[
                "node".to_string(),
                "router".into(),
                "--listen".into(),
                cell.endpoint.clone(),
            ],
            Stdio::null(),
        )?;
        cell.nodes.push(router);
        cell.node("consensus", "consensus", &[])?;
        cell.node(
            "arm-bridge",
            "arm-bridge",
            &["--time-scale".into(), "0".into()],
        )?;
        for i in 0..n {
            let mut w = vec![
                "--id".to_string(),
                format!("worker-{i}"),
                "--model".into(),
                args.model.clone(),
                "--model-dir".into(),
                model_dir.display().to_string(),
                "--threads".into(),
                args.threads.max(1).to_string(),
            ];
            if let Some(l) = &args.ort_lib {
                w.extend(["--ort-lib".to_string(), l.display().to_string()]);
            }
            w.extend(worker_args.iter().cloned());
            cell.node(&format!("worker-{i}"), "inference-worker", &w)?;
        }
        let observer_bus = BusConfig {
            mode: Some(Mode::Client),
            connect: vec![cell.endpoint.clone()],
            ..BusConfig::default()
        };
        // The cell is up (every model loaded) before the first session's clock starts.
        let watcher = urs_bus::open(&observer_bus).await?;
        let up = Duration::from_secs(120);
        let ready = async {
            urs_bus::wait_for_roles(
                &watcher,
                &cell_id,
                &["consensus".to_string(), "arm-bridge".to_string()],
                up,
            )
            .await?;
            wait_for_workers(&watcher, &cell_id, n, up).await
        };
        if let Err(e) = ready.await {
            cell.check_alive()?;
            return Err(e);
        }
        if let Err(e) = watcher.close().await {
            tracing::warn!("closing the watcher: {e}");
        }

        let mut warmup_ms = Vec::new();
        let mut times = Vec::new();
        for s in 0..args.warmup + args.sessions {
            let sid = format!("w{n}-s{s:04}");
            let t = one_session(
                &mut cell,
                &observer_bus,
                &sample,
                &sid,
                timeout,
                &mut seen_recipe,
            )
            .await?;
            if s < args.warmup {
                warmup_ms.push(t.latency);
            } else {
                if !args.json {
                    println!(
                        "  {n} workers, session {sid}: {:>7.1} ms (prepare {:.1}, dispatch {:.1}, inference {:.1}, decision {:.1})",
                        t.latency, t.stages.prepare, t.stages.dispatch, t.stages.inference, t.stages.decision
                    );
                }
                times.push(t);
            }
        }
        drop(cell);

        let latencies: Vec<f64> = times.iter().map(|t| t.latency).collect();
        let mut sorted = latencies.clone();
        sorted.sort_by(f64::total_cmp);
        let stages = Stages {
            prepare: mean(times.iter().map(|t| t.stages.prepare)),
            dispatch: mean(times.iter().map(|t| t.stages.dispatch)),
            inference: mean(times.iter().map(|t| t.stages.inference)),
            decision: mean(times.iter().map(|t| t.stages.decision)),
            consensus_clustering: mean_opt(
                &times
                    .iter()
                    .map(|t| t.stages.consensus_clustering)
                    .collect::<Vec<_>>(),
            ),
            arm_planning: mean_opt(
                &times
                    .iter()
                    .map(|t| t.stages.arm_planning)
                    .collect::<Vec<_>>(),
            ),
            camera_start: mean(times.iter().map(|t| t.stages.camera_start)),
        };
        let mean_ms = mean(latencies.iter().copied());
        let share = [
            ("prepare", stages.prepare),
            ("dispatch", stages.dispatch),
            ("inference", stages.inference),
            ("decision", stages.decision),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), if mean_ms > 0.0 { v / mean_ms } else { 0.0 }))
        .collect();
        let mut frames_per_worker = BTreeMap::new();
        for t in &times {
            for (w, c) in &t.per_worker {
                *frames_per_worker.entry(w.clone()).or_default() += c;
            }
        }
        let run = Run {
            workers: n,
            sessions: times.len(),
            p50_ms: percentile(&sorted, 0.5),
            p99_ms: percentile(&sorted, 0.99),
            mean_ms,
            latencies_ms: latencies,
            warmup_ms,
            stages_ms: stages,
            share,
            frames_per_worker,
            redispatched: times.iter().map(|t| t.redispatched).sum(),
        };
        if !args.json {
            let s = &run.stages_ms;
            println!(
                "{} workers, {} sessions: p50 {:.1} ms, p99 {:.1} ms, mean {:.1} ms = prepare {:.1} + dispatch {:.1} + inference {:.1} + decision {:.1} (clustering {}); then arm planning {}; camera-edge start {:.1} before",
                run.workers,
                run.sessions,
                run.p50_ms,
                run.p99_ms,
                run.mean_ms,
                s.prepare,
                s.dispatch,
                s.inference,
                s.decision,
                s.consensus_clustering.map_or("not logged".into(), |v| format!("{v:.1}")),
                s.arm_planning.map_or("not seen".into(), |v| format!("{v:.1}")),
                s.camera_start
            );
        }
        runs.push(run);
    }
    let (feature_space, method, objects, views) = seen_recipe.unwrap_or_default();
    Ok(SessionBenchReport {
        recipe: Recipe {
            model: args.model.clone(),
            feature_space,
            model_sha256: model.spec.sha256.clone(),
            input_size: model.spec.input_size,
            feature_dim: model.spec.feature_dim,
            threads: args.threads.max(1),
            worker_args,
            method: (!method.is_empty()).then_some(method),
            objects,
            views,
            sample,
            build: if cfg!(debug_assertions) {
                "debug"
            } else {
                "release"
            },
            latency: LATENCY,
        },
        runs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consensus_log_lines_give_the_clustering_time() {
        let log = "2026-12-16T21:00:00.000001Z  INFO urs_consensus: decided session=\"w1-s0001\" method=mvec ms=23\n\
                   2026-12-16T21:00:01.000001Z  INFO urs_consensus: decided session=\"w1-s0000\" method=mvec ms=7\n";
        assert_eq!(clustering_ms(log, "w1-s0000"), Some(7.0));
        assert_eq!(clustering_ms(log, "w1-s0001"), Some(23.0));
        assert_eq!(clustering_ms(log, "w1-s0002"), None);
        let plain = "x INFO urs_consensus: decided session=w2-s0003 method=mvec ms=41\n";
        assert_eq!(clustering_ms(plain, "w2-s0003"), Some(41.0));
    }

    #[test]
    fn means_of_missing_stages_are_missing() {
        assert_eq!(mean_opt(&[Some(1.0), Some(3.0)]), Some(2.0));
        assert_eq!(mean_opt(&[Some(1.0), None]), None);
        assert_eq!(mean(std::iter::empty()), 0.0);
    }
}
