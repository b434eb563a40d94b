//! `urs demo --sessions N`: the sample sorted as a shift, in N batches one after the other into
//! the same bins, with the cell's bin memory on; after each batch, what each bin holds.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{bail, Context};
use serde::Serialize;
use urs_bus::{Clock, SystemClock};

use crate::args::camera::CameraArgs;
use crate::cell::{args_from, CellOptions, LocalCell, Observer};
use crate::demo::DemoArgs;

/// What one bin holds after a batch: the true classes of the objects placed in it.
#[derive(Debug, Clone, Serialize)]
pub struct BinContents {
    /// Bin number.
    pub bin: u32,
    /// Objects per true class.
    pub classes: BTreeMap<String, usize>,
}

/// One batch of the shift.
#[derive(Debug, Clone, Serialize)]
pub struct BatchReport {
    /// Session id.
    pub session: String,
    /// Objects in the batch.
    pub objects: usize,
    /// The bin memory version its decision used.
    pub memory_version: Option<u64>,
    /// Picks executed.
    pub picks_executed: usize,
    /// What every bin holds after it (all batches so far).
    pub bins: Vec<BinContents>,
}

/// `urs demo --sessions N --json`.
#[derive(Debug, Clone, Serialize)]
pub struct ShiftReport {
    /// Batches, in order.
    pub batches: Vec<BatchReport>,
    /// NMI of the final bins (every object of the shift, by bin) against the true classes.
    pub final_nmi: f64,
    /// Purity of the final bins.
    pub final_purity: f64,
    /// The recording.
    pub recording: std::path::PathBuf,
}

/// Runs the shift: the sample's objects, in a seeded order, cut into `sessions` batches.
pub async fn run(args: &DemoArgs, sessions: usize) -> anyhow::Result<ShiftReport> {
    let narrate = !args.json;
    let cell = "demo".to_string();
    let clock = SystemClock;
    let sample = args
        .sample
        .clone()
        .unwrap_or_else(urs_vision::bundled_sample_dir);
    let base = args_from::<CameraArgs>(&["--cell", &cell])?.into_config()?;
    let mut objects = urs_vision::load_folder(&sample, base.layout, args.views)
        .with_context(|| format!("loading the sample {}", sample.display()))?;
    if sessions == 0 || sessions > objects.len() {
        bail!(
            "--sessions {sessions}: 1 to {} (the sample's objects)",
            objects.len()
        );
    }
    shuffle(&mut objects, args.seed);
    let workers = args.load_workers(&cell)?;
    let mut local = LocalCell::start(
        CellOptions {
            cell: cell.clone(),
            recording: Some(args.recording.clone()),
            metadata: BTreeMap::from([("source".to_string(), sample.display().to_string())]),
            consensus_argv: Vec::new(),
            arm_argv: Vec::new(),
        },
        workers,
    )
    .await?;
    let camera_session = local.peer().await?;
    let camera_counters = local.counter("camera-edge");
    let deadline = Duration::from_secs(args.timeout_s);
    // The true class of everything placed so far, per bin.
    let mut placed: BTreeMap<u32, BTreeMap<String, usize>> = BTreeMap::new();
    let (mut truth, mut pred) = (Vec::new(), Vec::new());
    let mut class_index: BTreeMap<String, usize> = BTreeMap::new();
    let mut batches = Vec::new();
    let per = objects.len().div_ceil(sessions);
    for (b, batch) in objects.chunks(per).enumerate() {
        let sid = format!("demo-{}-batch-{b}", args.seed);
        let argv = [
            "--cell",
            &cell,
            "--session",
            &sid,
            "--seed",
            &args.seed.to_string(),
            "--bins",
            &base_bins(&objects).to_string(),
            "--require",
            "consensus,arm-bridge,recorder,observer",
            "--method",
            args.method.arg_name(),
        ];
        let camera_args = args_from::<CameraArgs>(&argv)?.into_config()?;
        let prepared = urs_camera_edge::prepare_session(
            &camera_args,
            batch,
            &sample.display().to_string(),
            &clock as &dyn Clock,
        )?;
        let observer = Observer::start(
            local.peer().await?,
            &cell,
            &sid,
            false,
            prepared.frames.len(),
        )
        .await?;
        urs_bus::wait_for_roles(
            &camera_session,
            &cell,
            &camera_args.require,
            Duration::from_secs(30),
        )
        .await?;
        tokio::time::timeout(
            deadline,
            urs_camera_edge::run_session(
                &camera_session,
                &prepared,
                &camera_args,
                &camera_counters,
            ),
        )
        .await
        .context("the session timed out")??;
        let seen = tokio::time::timeout(deadline, observer.finish())
            .await
            .context("no decision / arm completion in time")??;
        if let Some(e) = seen.error {
            bail!(
                "batch {b} failed in {}: {:?}: {}",
                e.stage,
                e.code,
                e.reason
            );
        }
        let Some((_, decision)) = seen.decision else {
            bail!("batch {b}: no decision was seen");
        };
        for a in &decision.assignments {
            let class = prepared
                .manifest
                .object(a.object)
                .and_then(|o| o.label.clone())
                .unwrap_or_else(|| "?".into());
            *placed
                .entry(a.bin)
                .or_default()
                .entry(class.clone())
                .or_default() += 1;
            let next = class_index.len();
            truth.push(*class_index.entry(class).or_insert(next));
            pred.push(a.bin as usize);
        }
        let report = BatchReport {
            session: sid,
            objects: batch.len(),
            memory_version: decision.memory.as_ref().map(|m| m.version),
            picks_executed: seen.done.len(),
            bins: placed
                .iter()
                .map(|(bin, classes)| BinContents {
                    bin: *bin,
                    classes: classes.clone(),
                })
                .collect(),
        };
        if narrate {
            print_batch(b, &report);
        }
        batches.push(report);
    }
    if let Err(e) = camera_session.close().await {
        tracing::warn!("closing the camera session: {e}");
    }
    let summary = local
        .stop()
        .await?
        .context("the recorder produced no summary")?;
    let report = ShiftReport {
        batches,
        final_nmi: urs_cluster::nmi(&truth, &pred)?,
        final_purity: urs_cluster::purity(&truth, &pred)?,
        recording: summary.path,
    };
    if narrate {
        println!(
            "the shift's bins: NMI {:.3}, purity {:.3} against the true classes; recording: {}",
            report.final_nmi,
            report.final_purity,
            report.recording.display()
        );
    }
    Ok(report)
}

/// The bins of the whole sample: one per class (at least one).
fn base_bins(objects: &[urs_vision::SourceObject]) -> usize {
    let classes: std::collections::BTreeSet<&str> =
        objects.iter().filter_map(|o| o.label.as_deref()).collect();
    classes.len().max(1)
}

/// A seeded Fisher-Yates shuffle (splitmix64), so a seed names one order of the batches.
fn shuffle<T>(items: &mut [T], seed: u64) {
    let mut state = seed ^ 0x0005_EED0_FB47_C4E5;
    let mut next = || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    for i in (1..items.len()).rev() {
        let j = (next() % (i as u64 + 1)) as usize;
        items.swap(i, j);
    }
}

fn print_batch(b: usize, r: &BatchReport) {
    println!(
        "batch {b} ({}): {} objects, decided with bin memory version {}, {} picks",
        r.session,
        r.objects,
        r.memory_version.map_or("-".to_string(), |v| v.to_string()),
        r.picks_executed
    );
    for bin in &r.bins {
        let what: Vec<String> = bin
            .classes
            .iter()
            .map(|(class, n)| format!("{class} x{n}"))
            .collect();
        println!("  bin {}: {}", bin.bin, what.join(", "));
    }
}
