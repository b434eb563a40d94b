//! `urs demo`: the whole cell in one process ([`crate::cell::LocalCell`]) on the bundled sample,
//! with a narrative of what happens and a report at the end.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::args::camera::CameraArgs;
use anyhow::{bail, Context};
use serde::Serialize;
use urs_bus::{Clock, SystemClock};
use urs_protocol::Method;

use crate::cell::{args_from, CellOptions, LocalCell, ModelOptions, Observer};

/// Options of the demo.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Print one JSON object instead of the narrative.
    #[arg(long)]
    pub json: bool,
    /// Folder of images (default: the bundled sample, samples/tools-blc2).
    #[arg(long)]
    pub sample: Option<PathBuf>,
    /// Inference workers.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// ONNX Runtime threads per worker.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Model id (workers average each view with its mirror image, then power- and L2-normalise; `--model
    /// efficientnet_lite0` for the lighter model).
    #[arg(long, default_value = "efficientnet_lite2_300")]
    pub model: String,
    /// Folder of model manifests.
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// ONNX Runtime library.
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// Where the MCAP recording goes.
    #[arg(long, default_value = "out/demo.mcap")]
    pub recording: PathBuf,
    /// Keep at most this many views per object (1 = single view).
    #[arg(long)]
    pub views: Option<usize>,
    /// Seed of the session.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Session id (default: demo-<seed>).
    #[arg(long)]
    pub session: Option<String>,
    /// Clustering method (auto, single-view, mvec).
    #[arg(long, default_value = "auto")]
    pub method: Method,
    /// Shrink views to at most this many pixels on their longer side (camera-edge re-encodes).
    #[arg(long)]
    pub max_side: Option<u32>,
    /// Fault injection: stop worker-0 once this many feature vectors are out, mid-session.
    #[arg(long)]
    pub stop_worker_after: Option<usize>,
    /// Give up after this long, seconds.
    #[arg(long, default_value_t = 300)]
    pub timeout_s: u64,
    /// Sort the sample as a shift: its objects, in an order the seed gives, in this many batches
    /// one after the other into the same bins (the cell's bin memory on), printing what each bin
    /// holds after each batch.
    #[arg(long, default_value_t = 1)]
    pub sessions: usize,
}

impl DemoArgs {
    /// The demo's inference workers for `cell`, each with the model loaded.
    pub fn load_workers(
        &self,
        cell: &str,
    ) -> anyhow::Result<Vec<(urs_inference_worker::WorkerConfig, urs_embed::Backend)>> {
        crate::cell::load_workers(
            cell,
            self.workers.max(1),
            &ModelOptions {
                model: self.model.clone(),
                model_dir: self.model_dir.clone(),
                ort_lib: self.ort_lib.clone(),
                threads: self.threads,
                extra: Vec::new(),
            },
        )
    }
}

/// Per-stage wall-clock times, milliseconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Timings {
    /// Reading the sample from disk.
    pub load_sample_ms: u64,
    /// Loading the model into every worker.
    pub load_model_ms: u64,
    /// Opening the Zenoh sessions until every node is present.
    pub startup_ms: u64,
    /// From the manifest to the last feature vector (decode, resize, CNN, transport).
    pub inference_ms: u64,
    /// Mean worker compute time per frame, microseconds.
    pub per_frame_compute_us: u64,
    /// From the last feature vector to the decision.
    pub consensus_ms: u64,
    /// From the decision to the last pick (wall clock).
    pub arm_ms: u64,
    /// Simulated arm motion time.
    pub arm_sim_ms: u64,
}

/// One object's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct ObjectRow {
    /// Object id.
    pub object: u32,
    /// Readable name.
    pub name: String,
    /// True class, when known.
    pub class: Option<String>,
    /// Bin chosen.
    pub bin: u32,
    /// Confidence.
    pub confidence: f64,
    /// Whether the arm put it in its bin.
    pub picked: bool,
}

/// What the demo reports (`--json` prints it).
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    /// Session id.
    pub session: String,
    /// Objects sorted.
    pub objects: usize,
    /// Views (frames) in the session.
    pub views: usize,
    /// Bins.
    pub bins: u32,
    /// Method run.
    pub method: String,
    /// NMI of the decision against the true classes.
    pub nmi: Option<f64>,
    /// Purity of the decision against the true classes.
    pub purity: Option<f64>,
    /// Pick-and-place motions completed.
    pub picks_executed: usize,
    /// The MCAP file.
    pub recording: PathBuf,
    /// Messages in the recording.
    pub recorded_messages: u64,
    /// The contact sheet (PNG next to the recording: one row per bin, each object's first view
    /// with its true class and confidence); `None` when it could not be written (said on stderr).
    pub contact_sheet: Option<PathBuf>,
    /// Whole demo, milliseconds.
    pub wall_ms: u64,
    /// Stage timings.
    pub timings: Timings,
    /// Frames processed per worker.
    pub per_worker: BTreeMap<String, u64>,
    /// Per-object outcome.
    pub assignments: Vec<ObjectRow>,
    /// Every node's counters (errors stay visible).
    pub counters: BTreeMap<String, BTreeMap<String, u64>>,
}

fn ms(d: Duration) -> u64 {
    d.as_millis() as u64
}

/// Runs the demo and returns its report.
pub async fn run(args: &DemoArgs) -> anyhow::Result<DemoReport> {
    let narrate = !args.json;
    let say = |s: String| {
        if narrate {
            println!("{s}");
        }
    };
    let wall = Instant::now();
    let clock: Arc<dyn Clock> = Arc::new(SystemClock);
    let cell = "demo".to_string();
    let sid = args
        .session
        .clone()
        .unwrap_or_else(|| format!("demo-{}", args.seed));

    // 1. The sample.
    let t = Instant::now();
    let sample = args
        .sample
        .clone()
        .unwrap_or_else(urs_vision::bundled_sample_dir);
    let mut camera_argv = vec![
        "--cell".to_string(),
        cell.clone(),
        "--session".into(),
        sid.clone(),
        "--seed".into(),
        args.seed.to_string(),
        "--require".into(),
        "consensus,arm-bridge,recorder,observer".into(),
    ];
    if let Some(v) = args.views {
        camera_argv.extend(["--views".to_string(), v.to_string()]);
    }
    if let Some(s) = args.max_side {
        camera_argv.extend(["--max-side".to_string(), s.to_string()]);
    }
    camera_argv.extend(["--method".to_string(), args.method.arg_name().to_string()]);
    let camera_argv: Vec<&str> = camera_argv.iter().map(String::as_str).collect();
    let camera_args = args_from::<CameraArgs>(&camera_argv)?.into_config()?;
    let objects =
        urs_vision::load_folder(&sample, camera_args.layout, args.views).with_context(|| {
            format!(
                "loading the sample {} (run from the repository root)",
                sample.display()
            )
        })?;
    let mut prepared = urs_camera_edge::prepare_session(
        &camera_args,
        &objects,
        &sample.display().to_string(),
        clock.as_ref(),
    )?;
    let load_sample_ms = ms(t.elapsed());
    let manifest = prepared.manifest.clone();
    say(format!(
        "camera-edge: {} objects, {} views, {} bins from {}",
        manifest.objects.len(),
        prepared.frames.len(),
        manifest.bins,
        sample.display()
    ));

    // 2. The model, once per worker (each worker owns its ONNX Runtime session).
    let t = Instant::now();
    let workers = args.load_workers(&cell)?;
    let load_model_ms = ms(t.elapsed());
    let mut metadata = BTreeMap::new();
    metadata.insert("session".to_string(), sid.clone());
    metadata.insert("source".to_string(), sample.display().to_string());
    if let Some((_, urs_embed::Backend::Onnx(e))) = workers.first() {
        let spec = &e.model().spec;
        say(format!(
            "inference: {} ({}x{}, {}-d features, sha256 {}…) in {} workers",
            e.feature_space(),
            spec.input_size,
            spec.input_size,
            spec.feature_dim,
            &spec.sha256[..12.min(spec.sha256.len())],
            workers.len()
        ));
        metadata.insert("model".to_string(), e.feature_space());
        metadata.insert("model_sha256".to_string(), spec.sha256.clone());
        // The session's feature space, declared as a site does (`--feature-space`): the
        // workers' model and recipe, that model file, its dimension.
        prepared.manifest.feature_space = Some(urs_protocol::FeatureSpace {
            model_id: e.feature_space(),
            model_sha256: Some(spec.sha256.clone()),
            dim: Some(spec.feature_dim as u32),
        });
    }

    // 3. The cell.
    let t = Instant::now();
    let mut local = LocalCell::start(
        CellOptions {
            cell: cell.clone(),
            recording: Some(args.recording.clone()),
            metadata,
            consensus_argv: Vec::new(),
            arm_argv: Vec::new(),
        },
        workers,
    )
    .await?;
    let observer = Observer::start(
        local.peer().await?,
        &cell,
        &sid,
        narrate,
        prepared.frames.len(),
    )
    .await?;
    if let Some(after) = args.stop_worker_after {
        let trigger = local
            .take_worker_trigger("worker-0")
            .context("--stop-worker-after needs at least one worker")?;
        let watcher = local.peer().await?;
        let sub = watcher
            .declare_subscriber(format!("urs/{cell}/session/{sid}/features/*/*/*"))
            .await
            .map_err(|e| anyhow::anyhow!("fault injector: {e}"))?;
        let narrate_fault = narrate;
        tokio::spawn(async move {
            let _watcher = watcher;
            let mut seen = 0;
            while sub.recv_async().await.is_ok() {
                seen += 1;
                if seen == after {
                    if narrate_fault {
                        println!("  fault: stopping worker-0 after {seen} feature vectors");
                    }
                    trigger.trigger();
                    break;
                }
            }
        });
    }
    let camera_session = local.peer().await?;
    let camera_counters = local.counter("camera-edge");
    urs_bus::wait_for_roles(
        &camera_session,
        &cell,
        &camera_args.require,
        Duration::from_secs(30),
    )
    .await?;
    let startup_ms = ms(t.elapsed());
    say(format!(
        "cell up on tcp/127.0.0.1:{} in {startup_ms} ms; recording to {}",
        local.port,
        args.recording.display()
    ));

    // 4. The session.
    let deadline = Duration::from_secs(args.timeout_s);
    let dispatch = tokio::time::timeout(
        deadline,
        urs_camera_edge::run_session(&camera_session, &prepared, &camera_args, &camera_counters),
    )
    .await
    .context("the session timed out")??;
    let seen = tokio::time::timeout(deadline, observer.finish())
        .await
        .context("no decision / arm completion in time")??;

    // 5. Stop everything, finish the recording.
    if let Err(e) = camera_session.close().await {
        tracing::warn!("closing the camera session: {e}");
    }
    let counters = local.counter_snapshot();
    let summary = local
        .stop()
        .await?
        .context("the recorder produced no summary")?;

    if let Some(e) = seen.error {
        bail!("session failed in {}: {:?}: {}", e.stage, e.code, e.reason);
    }
    let Some((decision_at, decision)) = seen.decision else {
        bail!("no decision was seen");
    };
    let last_feature = seen
        .features_at
        .iter()
        .max()
        .copied()
        .unwrap_or(decision_at);
    let (complete_at, arm_sim_ms) = seen.complete.unwrap_or((decision_at, 0));

    // 6. The outcome.
    let rows: Vec<ObjectRow> = decision
        .assignments
        .iter()
        .map(|a| ObjectRow {
            object: a.object,
            name: objects
                .get(a.object as usize)
                .map(|o| o.name.clone())
                .unwrap_or_default(),
            class: manifest.object(a.object).and_then(|o| o.label.clone()),
            bin: a.bin,
            confidence: a.confidence,
            picked: seen.done.contains(&a.object),
        })
        .collect();
    let (nmi, purity) = if rows.iter().all(|r| r.class.is_some()) {
        let classes: BTreeSet<&str> = rows.iter().filter_map(|r| r.class.as_deref()).collect();
        let index: BTreeMap<&str, usize> =
            classes.iter().enumerate().map(|(i, c)| (*c, i)).collect();
        let truth: Vec<usize> = rows
            .iter()
            .filter_map(|r| r.class.as_deref().and_then(|c| index.get(c).copied()))
            .collect();
        let pred: Vec<usize> = rows.iter().map(|r| r.bin as usize).collect();
        (
            Some(urs_cluster::nmi(&truth, &pred)?),
            Some(urs_cluster::purity(&truth, &pred)?),
        )
    } else {
        (None, None)
    };
    let compute_us = if seen.compute_us.is_empty() {
        0
    } else {
        seen.compute_us.iter().sum::<u64>() / seen.compute_us.len() as u64
    };
    let contact_sheet = write_contact_sheet(&summary.path, &sid, &rows, &objects, nmi);
    let report = DemoReport {
        session: sid,
        objects: manifest.objects.len(),
        views: prepared.frames.len(),
        bins: manifest.bins,
        method: decision.method.to_string(),
        nmi,
        purity,
        picks_executed: seen.done.len(),
        recording: summary.path.clone(),
        recorded_messages: summary.messages,
        contact_sheet,
        wall_ms: ms(wall.elapsed()),
        timings: Timings {
            load_sample_ms,
            load_model_ms,
            startup_ms,
            inference_ms: dispatch.elapsed_ms,
            per_frame_compute_us: compute_us,
            consensus_ms: ms(decision_at.saturating_duration_since(last_feature)),
            arm_ms: ms(complete_at.saturating_duration_since(decision_at)),
            arm_sim_ms,
        },
        per_worker: dispatch.per_worker,
        assignments: rows,
        counters,
    };
    Ok(report)
}

/// Prints the report for a person.
pub fn print_report(r: &DemoReport) {
    println!();
    println!(
        "{:>4}  {:<12} {:<8} {:>3}  {:>6}  picked",
        "obj", "name", "class", "bin", "conf"
    );
    for row in &r.assignments {
        println!(
            "{:>4}  {:<12} {:<8} {:>3}  {:>6.3}  {}",
            row.object,
            row.name,
            row.class.as_deref().unwrap_or("-"),
            row.bin,
            row.confidence,
            if row.picked { "yes" } else { "NO" }
        );
    }
    println!();
    // Which classes landed in each bin: the sort at a glance.
    let mut bins: BTreeMap<u32, Vec<&str>> = BTreeMap::new();
    for row in &r.assignments {
        bins.entry(row.bin)
            .or_default()
            .push(row.class.as_deref().unwrap_or("?"));
    }
    for (bin, classes) in &bins {
        println!("bin {bin}: {}", classes.join(" "));
    }
    println!();
    match (r.nmi, r.purity) {
        (Some(n), Some(p)) => println!(
            "{}: NMI {n:.3}, purity {p:.3} against the true classes",
            r.method
        ),
        _ => println!("{}: no true classes in this source, no score", r.method),
    }
    println!("picks executed: {}/{}", r.picks_executed, r.objects);
    let t = &r.timings;
    println!(
        "timings (ms): load sample {}, load model {}, start cell {}, inference {} ({} us/frame on the workers), consensus {}, arm {} (simulated motion {} ms), total {}",
        t.load_sample_ms, t.load_model_ms, t.startup_ms, t.inference_ms, t.per_frame_compute_us, t.consensus_ms, t.arm_ms, t.arm_sim_ms, r.wall_ms
    );
    println!("frames per worker: {:?}", r.per_worker);
    let problems: Vec<String> = r
        .counters
        .iter()
        .flat_map(|(node, c)| {
            c.iter()
                .filter(|(k, v)| **v > 0 && !is_progress_counter(k))
                .map(move |(k, v)| format!("{node}.{k}={v}"))
        })
        .collect();
    if !problems.is_empty() {
        println!("counters: {}", problems.join(", "));
    }
    println!(
        "recording: {} ({} messages)",
        r.recording.display(),
        r.recorded_messages
    );
    if let Some(sheet) = &r.contact_sheet {
        println!(
            "contact sheet: {} (one row per bin: each object's first view, its true class and confidence)",
            sheet.display()
        );
    }
}

/// Where the contact sheet of `recording` goes: beside it, `.png` for `.mcap`.
pub fn contact_sheet_path(recording: &std::path::Path) -> PathBuf {
    recording.with_extension("png")
}

/// Draws the contact sheet beside the recording ([`crate::contact_sheet`]); a failure is said on
/// stderr and leaves the demo's result as it is.
fn write_contact_sheet(
    recording: &std::path::Path,
    session: &str,
    rows: &[ObjectRow],
    objects: &[urs_vision::SourceObject],
    nmi: Option<f64>,
) -> Option<PathBuf> {
    let path = contact_sheet_path(recording);
    let entries: Vec<crate::contact_sheet::Entry> = rows
        .iter()
        .map(|r| crate::contact_sheet::Entry {
            bin: r.bin,
            object: r.object,
            class: r.class.clone(),
            confidence: r.confidence,
        })
        .collect();
    // Each object's first view, decoded; one that does not decode is a grey square.
    let thumbs: Vec<Option<image::RgbImage>> = rows
        .iter()
        .map(|r| {
            let view = objects.get(r.object as usize)?.views.first()?;
            urs_vision::decode_rgb(&view.data, view.encoding)
                .map_err(|e| tracing::warn!("contact sheet: {}: {e}", view.path.display()))
                .ok()
        })
        .collect();
    let bins: BTreeSet<u32> = rows.iter().map(|r| r.bin).collect();
    let title = format!(
        "urs demo {session}: {} objects in {} bins{}",
        rows.len(),
        bins.len(),
        nmi.map_or(String::new(), |n| format!(", NMI {n:.3}"))
    );
    match crate::contact_sheet::write(&path, &title, &entries, &thumbs) {
        Ok(()) => Some(path),
        Err(e) => {
            eprintln!("contact sheet not written: {e:#}");
            None
        }
    }
}

fn is_progress_counter(name: &str) -> bool {
    matches!(
        name,
        "features_published"
            | "sessions_decided"
            | "commands_executed"
            | "sessions_completed"
            | "frames_sent"
            | "messages_recorded"
            | "manifests_heard"
    )
}
