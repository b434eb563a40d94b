//! A whole cell in one process: a Zenoh router hub and one peer session per node, exactly as the
//! nodes would run as separate processes. Nothing is shared between the nodes but Zenoh. The demo
//! and the integration tests build on it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use tokio::task::JoinHandle;
use urs_bus::zenoh::Session;
use urs_bus::{BusConfig, Clock, Counters, Mode, ShutdownTrigger, SystemClock};
use urs_embed::Backend;
use urs_inference_worker::WorkerConfig;
use urs_protocol::{
    decode, peek_header, ArmCommand, ArmState, ArmStatus, Decision, Features, MessageKind,
    SessionError, SessionManifest,
};
use urs_recording::RecordingSummary;

/// Parses a node's options from command-line words, so every default is the binary's own.
pub fn args_from<T: clap::Args>(argv: &[&str]) -> anyhow::Result<T> {
    Ok(crate::args::parse_args(argv)?)
}

/// Model options shared by the workers of a local cell.
#[derive(Debug, Clone, Default)]
pub struct ModelOptions {
    /// Model id.
    pub model: String,
    /// Folder of model manifests.
    pub model_dir: Option<PathBuf>,
    /// ONNX Runtime library.
    pub ort_lib: Option<PathBuf>,
    /// Intra-op threads per worker.
    pub threads: usize,
    /// More worker options (e.g. `--backend synthetic --hold-ms 20`).
    pub extra: Vec<String>,
}

/// Loads `count` workers' models (`worker-0`, `worker-1`, ...).
pub fn load_workers(
    cell: &str,
    count: usize,
    model: &ModelOptions,
) -> anyhow::Result<Vec<(WorkerConfig, Backend)>> {
    let mut out = Vec::new();
    for i in 0..count {
        let id = format!("worker-{i}");
        let threads = model.threads.max(1).to_string();
        let mut argv = vec![
            "--cell".to_string(),
            cell.to_string(),
            "--id".into(),
            id,
            "--model".into(),
            model.model.clone(),
            "--threads".into(),
            threads,
        ];
        if let Some(d) = &model.model_dir {
            argv.extend(["--model-dir".to_string(), d.display().to_string()]);
        }
        if let Some(l) = &model.ort_lib {
            argv.extend(["--ort-lib".to_string(), l.display().to_string()]);
        }
        argv.extend(model.extra.iter().cloned());
        let argv: Vec<&str> = argv.iter().map(String::as_str).collect();
        let args: crate::args::worker::WorkerArgs = args_from(&argv)?;
        let config = args.into_config()?;
        let backend = config
            .load_backend()
            .context("loading the model (run tools/setup.sh first)")?;
        out.push((config, backend));
    }
    Ok(out)
}

/// What runs in a local cell.
#[derive(Debug, Clone, Default)]
pub struct CellOptions {
    /// Cell id.
    pub cell: String,
    /// Record everything of the cell here.
    pub recording: Option<PathBuf>,
    /// Metadata written into the recording.
    pub metadata: BTreeMap<String, String>,
    /// Extra options of the consensus node (its own command-line words).
    pub consensus_argv: Vec<String>,
    /// Extra options of the arm-bridge.
    pub arm_argv: Vec<String>,
}

/// A running local cell.
pub struct LocalCell {
    /// Cell id.
    pub cell: String,
    /// The hub's loopback port: other processes join with `--connect tcp/127.0.0.1:<port>`.
    pub port: u16,
    /// Counters of every node, by node name.
    pub counters: BTreeMap<String, Counters>,
    hub: Session,
    trigger: ShutdownTrigger,
    worker_triggers: BTreeMap<String, ShutdownTrigger>,
    recorder: Option<JoinHandle<Result<RecordingSummary, urs_recorder::RecorderError>>>,
    nodes: Vec<(String, JoinHandle<anyhow::Result<()>>)>,
}

impl LocalCell {
    /// Opens the hub and starts the recorder (if asked), consensus, the arm-bridge and the
    /// workers given, each on its own peer session.
    pub async fn start(
        opts: CellOptions,
        workers: Vec<(WorkerConfig, Backend)>,
    ) -> anyhow::Result<Self> {
        let clock: Arc<dyn Clock> = Arc::new(SystemClock);
        let port = urs_bus::free_loopback_port()?;
        let hub = urs_bus::open(&BusConfig {
            mode: Some(Mode::Router),
            ..BusConfig::loopback_hub(port)
        })
        .await?;
        let (trigger, shutdown) = urs_bus::shutdown_pair();
        let mut cell = Self {
            cell: opts.cell.clone(),
            port,
            counters: BTreeMap::new(),
            hub: hub.clone(),
            trigger,
            worker_triggers: BTreeMap::new(),
            recorder: None,
            nodes: Vec::new(),
        };
        let cell_id = opts.cell.as_str();
        if let Some(path) = &opts.recording {
            let c = cell.counter("recorder");
            let config = urs_recorder::RecorderConfig {
                cell: cell_id.to_string(),
                keys: format!("urs/{cell_id}/**"),
                output: path.clone(),
                // The demo's recording is the file named on its command line, each run anew.
                overwrite: true,
                ..urs_recorder::RecorderConfig::default()
            };
            cell.recorder = Some(tokio::spawn(urs_recorder::run(
                hub.clone(),
                config,
                opts.metadata.clone(),
                clock.clone(),
                c,
                shutdown.clone(),
            )));
        }

        let mut argv = vec!["--cell", cell_id];
        argv.extend(opts.consensus_argv.iter().map(String::as_str));
        let args: crate::args::consensus::ConsensusArgs = args_from(&argv)?;
        let config = args.into_config()?;
        let c = cell.counter("consensus");
        let s = cell.peer().await?;
        let sd = shutdown.clone();
        cell.nodes.push((
            "consensus".into(),
            tokio::spawn(async move { Ok(urs_consensus::run(s, config, c, sd).await?) }),
        ));

        let mut argv = vec!["--cell", cell_id];
        argv.extend(opts.arm_argv.iter().map(String::as_str));
        let args: crate::args::arm::ArmArgs = args_from(&argv)?;
        let config = args.into_config()?;
        let arm = Box::new(urs_arm_bridge::sim_arm(&config)?);
        let c = cell.counter("arm-bridge");
        let s = cell.peer().await?;
        let sd = shutdown.clone();
        let arm_clock = clock.clone();
        cell.nodes.push((
            "arm-bridge".into(),
            tokio::spawn(async move {
                Ok(urs_arm_bridge::run(s, config, arm, arm_clock, c, sd).await?)
            }),
        ));

        for (args, embedder) in workers {
            let id = args.worker_id();
            let c = cell.counter(&id);
            let s = cell.peer().await?;
            // Each worker can be stopped alone, to inject the loss of a worker mid-session.
            let (worker_trigger, sd) = urs_bus::shutdown_pair();
            cell.worker_triggers.insert(id.clone(), worker_trigger);
            let clock = clock.clone();
            cell.nodes.push((
                id,
                tokio::spawn(async move {
                    Ok(urs_inference_worker::run(s, args, embedder, clock, c, sd).await?)
                }),
            ));
        }
        Ok(cell)
    }

    /// The stop trigger of one worker (taken: the caller decides when that worker dies).
    pub fn take_worker_trigger(&mut self, id: &str) -> Option<ShutdownTrigger> {
        self.worker_triggers.remove(id)
    }

    /// The counters of a node, created on first use.
    pub fn counter(&mut self, node: &str) -> Counters {
        self.counters.entry(node.to_string()).or_default().clone()
    }

    /// The options of a peer of this cell.
    pub fn peer_config(&self) -> BusConfig {
        BusConfig::loopback_peer(self.port)
    }

    /// A new peer session in the cell.
    pub async fn peer(&self) -> anyhow::Result<Session> {
        Ok(urs_bus::open(&self.peer_config()).await?)
    }

    /// The hub's own session.
    pub fn hub(&self) -> &Session {
        &self.hub
    }

    /// Stops every node, finishes the recording and reports the first node failure.
    pub async fn stop(self) -> anyhow::Result<Option<RecordingSummary>> {
        self.trigger.trigger();
        for t in self.worker_triggers.values() {
            t.trigger();
        }
        let summary = match self.recorder {
            Some(r) => Some(r.await??),
            None => None,
        };
        for (name, task) in self.nodes {
            task.await?.with_context(|| format!("node {name} failed"))?;
        }
        if let Err(e) = self.hub.close().await {
            tracing::warn!("closing the hub: {e}");
        }
        Ok(summary)
    }

    /// Every node's counters.
    pub fn counter_snapshot(&self) -> BTreeMap<String, BTreeMap<String, u64>> {
        self.counters
            .iter()
            .map(|(k, c)| (k.clone(), c.snapshot()))
            .collect()
    }
}

/// What an observer saw of one session.
#[derive(Debug, Default)]
pub struct Observed {
    /// Arrival time of each feature vector.
    pub features_at: Vec<Instant>,
    /// Worker compute time of each feature vector.
    pub compute_us: Vec<u64>,
    /// The worker of each feature vector.
    pub features_from: Vec<String>,
    /// The feature space (model id and recipe) of the first feature vector.
    pub feature_space: Option<String>,
    /// The session's manifest and when it came.
    pub manifest: Option<(Instant, SessionManifest)>,
    /// The decision and when it came.
    pub decision: Option<(Instant, Decision)>,
    /// Every command the arm was sent.
    pub commands: Vec<ArmCommand>,
    /// When each command came.
    pub commands_at: Vec<Instant>,
    /// Objects placed in their bin.
    pub done: BTreeSet<u32>,
    /// Objects whose command was refused.
    pub rejected: BTreeSet<u32>,
    /// When the arm finished, and its simulated motion time.
    pub complete: Option<(Instant, u64)>,
    /// A session error, if one came.
    pub error: Option<SessionError>,
}

/// Declares an observer of a session; announce it with role `observer` before the session starts
/// (camera-edge's `--require`), then await [`Observer::finish`].
pub struct Observer {
    task: JoinHandle<anyhow::Result<Observed>>,
}

impl Observer {
    /// Subscribes to the cell and follows session `sid` until the arm completes it or it fails.
    /// With `narrate`, prints progress lines.
    pub async fn start(
        session: Session,
        cell: &str,
        sid: &str,
        narrate: bool,
        total_frames: usize,
    ) -> anyhow::Result<Self> {
        let sub = session
            .declare_subscriber(format!("urs/{cell}/**"))
            .await
            .map_err(|e| anyhow::anyhow!("observer subscribe: {e}"))?;
        let presence = urs_bus::announce(&session, cell, "observer", sid).await?;
        let sid = sid.to_string();
        let task = tokio::spawn(async move {
            let _presence = presence;
            let _session = session;
            let mut seen = Observed::default();
            let step = total_frames.div_ceil(4).max(1);
            let mut next_report = step;
            loop {
                let sample = sub
                    .recv_async()
                    .await
                    .map_err(|e| anyhow::anyhow!("observer: {e}"))?;
                let bytes = sample.payload().to_bytes();
                let Ok(header) = peek_header(&bytes) else {
                    continue;
                };
                match header.kind {
                    MessageKind::Manifest => {
                        if let Ok(m) = decode::<SessionManifest>(&bytes) {
                            if m.session == sid && seen.manifest.is_none() {
                                seen.manifest = Some((Instant::now(), m));
                            }
                        }
                    }
                    MessageKind::Features => {
                        if let Ok(f) = decode::<Features>(&bytes) {
                            if f.session == sid {
                                seen.features_at.push(Instant::now());
                                seen.compute_us.push(f.compute_us);
                                if seen.feature_space.is_none() {
                                    seen.feature_space = Some(f.model_id.clone());
                                }
                                seen.features_from.push(f.worker.clone());
                                if narrate && seen.features_at.len() >= next_report {
                                    println!(
                                        "  features {:>3}/{total_frames} (last from {})",
                                        seen.features_at.len(),
                                        f.worker
                                    );
                                    next_report += step;
                                }
                            }
                        }
                    }
                    MessageKind::Decision => {
                        if let Ok(d) = decode::<Decision>(&bytes) {
                            if d.session == sid {
                                if narrate {
                                    println!(
                                        "decision: {} into {} bins ({} feature vectors)",
                                        d.method, d.bins, d.features_used
                                    );
                                }
                                seen.decision = Some((Instant::now(), d));
                                // Different publishers reach us by different routes: the arm's
                                // completion can overtake the decision that caused it.
                                if seen.complete.is_some() {
                                    return Ok(seen);
                                }
                            }
                        }
                    }
                    MessageKind::ArmCommand => {
                        if let Ok(c) = decode::<ArmCommand>(&bytes) {
                            if c.session == sid {
                                seen.commands_at.push(Instant::now());
                                seen.commands.push(c);
                            }
                        }
                    }
                    MessageKind::ArmStatus => {
                        let Ok(s) = decode::<ArmStatus>(&bytes) else {
                            continue;
                        };
                        if s.session != sid {
                            continue;
                        }
                        match s.state {
                            ArmState::Done => {
                                seen.done.insert(s.object);
                            }
                            ArmState::Rejected | ArmState::Failed => {
                                seen.rejected.insert(s.object);
                                if narrate {
                                    println!(
                                        "  arm: object {} {:?}: {}",
                                        s.object, s.state, s.detail
                                    );
                                }
                            }
                            ArmState::SessionComplete => {
                                seen.complete = Some((Instant::now(), s.sim_time_ms));
                                if seen.decision.is_some() {
                                    return Ok(seen);
                                }
                            }
                            ArmState::Started
                            | ArmState::Picked
                            | ArmState::EmergencyStop
                            | ArmState::Reset => {}
                        }
                    }
                    MessageKind::SessionError => {
                        if let Ok(e) = decode::<SessionError>(&bytes) {
                            if e.session == sid {
                                seen.error = Some(e);
                                return Ok(seen);
                            }
                        }
                    }
                    _ => {}
                }
            }
        });
        Ok(Self { task })
    }

    /// Waits for the end of the session.
    pub async fn finish(self) -> anyhow::Result<Observed> {
        self.task.await?
    }
}
