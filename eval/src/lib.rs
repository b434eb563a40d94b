//! `urs eval`: sorting quality measured the way the URS paper (Guérin et al.) measures it, through
//! the pipeline's own image decoding, preprocessing, ONNX model and clustering.
//!
//! * tool layout (`conditionsB/<class>/<i><j>.jpg`): per condition the single-view protocol
//!   ([`protocol::single_view_study`]), MVEC over all views repeated over seeds
//!   ([`protocol::mvec_study`]), optionally view fusion and KMeans; and the brightness study on one
//!   condition ([`BRIGHTNESS_LEVELS`]);
//! * class-folder layout (`<class>/<image>`): every image one object, all clustered at once into
//!   k = number of classes ([`protocol::whole_dataset`]).
//!
//! Features are cached under `out/eval-cache/` (see [`features`]).

pub mod dataset;
pub mod features;
pub mod kmeans;
pub mod protocol;
pub mod report;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use urs_cluster::{ClusterError, Linkage, MvecResult};
use urs_embed::{default_model_dir, find_onnxruntime, Crop, EmbedError, ResolvedModel};

use crate::dataset::{ClassDataset, Dataset, ToolDataset};
use crate::features::{Extractor, FeatureOptions};
use crate::protocol::{Clusterer, MvecStats, Scores, SingleViewStats};

/// The brightness study's levels: name and factor on RGB (`round(v * f)`, clamped to 0..255).
///
/// The paper does not give its factors. These span "very dark" (40 % of the light; the darkest
/// parts of the tools merge with the shadows) to "very bright" (160 %; the bright table and metal
/// saturate at 255), symmetric in steps of 0.3 around the original image.
pub const BRIGHTNESS_LEVELS: [(&str, f32); 5] = [
    ("very_dark", 0.4),
    ("dark", 0.7),
    ("normal", 1.0),
    ("bright", 1.3),
    ("very_bright", 1.6),
];

/// Errors of the evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The dataset cannot be read or has no usable layout.
    #[error("dataset: {0}")]
    Dataset(String),
    /// Options that do not fit together or the data.
    #[error("config: {0}")]
    Config(String),
    /// Model or ONNX Runtime failure.
    #[error(transparent)]
    Embed(#[from] EmbedError),
    /// Clustering or scoring failure.
    #[error(transparent)]
    Cluster(#[from] ClusterError),
    /// Cache or report files.
    #[error("io: {0}")]
    Io(String),
    /// A plot could not be drawn.
    #[error("plot: {0}")]
    Plot(String),
}

/// Options of `urs eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Dataset folder: tool layout (conditionsB/<class>/<i><j>.jpg) or class folders (<class>/<image>).
    pub dataset: PathBuf,
    /// Model: lite0, lite1, lite2, a manifest id in the model folder, or a manifest path (.json).
    #[arg(long, default_value = "lite0")]
    pub model: String,
    /// Folder of model manifests (default: $URS_MODEL_DIR or ./models).
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// ONNX Runtime shared library (default: $ORT_DYLIB_PATH or the one in ./.venv).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// ONNX Runtime intra-op threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Region of each image fed to the network.
    #[arg(long, default_value_t = Crop::Whole, value_parser = crop_parser())]
    pub crop: Crop,
    /// Average the features of each image and its mirror image.
    #[arg(long)]
    pub flip: bool,
    /// Crop each image to its object as camera-edge's localisation finds it, against the median
    /// of the condition's images (`median`) or each image's border (`border`), before `--crop`.
    #[arg(long, value_enum)]
    pub locate: Option<features::LocateWith>,
    /// Power-normalise every feature vector (signed square root of each component) before
    /// clustering, and before `--l2`.
    #[arg(long)]
    pub sqrt: bool,
    /// Scale every feature vector to unit length before clustering.
    #[arg(long)]
    pub l2: bool,
    /// Linkage of the single-view clusterings (and of MVEC's per-partition clusterings).
    #[arg(long, default_value = "ward")]
    pub linkage: Linkage,
    /// Linkage of MVEC's consensus on 1 - CA.
    #[arg(long, default_value = "average")]
    pub consensus_linkage: Linkage,
    /// Also run KMeans (k-means++, best of --n-init) for comparison.
    #[arg(long)]
    pub kmeans: bool,
    /// KMeans restarts.
    #[arg(long, default_value_t = 10)]
    pub n_init: usize,
    /// Also cluster each object once on the mean of its L2-normalised views (tool layout).
    #[arg(long)]
    pub fuse: bool,
    /// Single-view problems per condition.
    #[arg(long, default_value_t = 1000)]
    pub problems: usize,
    /// MVEC partitions N.
    #[arg(long, default_value_t = 1000)]
    pub partitions: usize,
    /// MVEC repetitions R (seeds seed..seed+R).
    #[arg(long, default_value_t = 10)]
    pub seeds: usize,
    /// Base seed of every random draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Only these conditions (comma-separated folder names; default: all).
    #[arg(long, value_delimiter = ',')]
    pub conditions: Vec<String>,
    /// Condition of the brightness study ("none" to skip it).
    #[arg(long, default_value = "conditions2")]
    pub brightness_condition: String,
    /// Condition whose first MVEC run is drawn as the co-association heatmap.
    #[arg(long, default_value = "conditions4")]
    pub heatmap_condition: String,
    /// Feature cache folder.
    #[arg(long, default_value = "out/eval-cache")]
    pub cache_dir: PathBuf,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Write report.md, report.json and PNG plots into this folder.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// `--crop`: one of [`Crop::ALL`], listed in the help.
fn crop_parser() -> impl clap::builder::TypedValueParser<Value = Crop> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(Crop::ALL.map(Crop::as_str))
        .try_map(|s| s.parse::<Crop>())
}

/// The model of a report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// Manifest id.
    pub name: String,
    /// sha256 of the ONNX file.
    pub sha256: String,
    /// Side of the square input.
    pub input_size: u32,
    /// Length of a feature vector.
    pub feature_dim: usize,
}

/// The settings a report was made with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Single-view linkage.
    pub linkage: Linkage,
    /// MVEC consensus linkage.
    pub consensus_linkage: Linkage,
    /// Preprocessing crop.
    pub crop: Crop,
    /// Test-time flip averaging.
    pub flip: bool,
    /// Object crop from camera-edge's localisation.
    #[serde(default)]
    pub locate: Option<features::LocateWith>,
    /// Power-normalised features (signed square root).
    #[serde(default)]
    pub sqrt: bool,
    /// L2-normalised features.
    pub l2: bool,
    /// Single-view problems.
    pub problems: usize,
    /// MVEC partitions.
    pub partitions: usize,
    /// MVEC seeds.
    pub seeds: usize,
    /// Base seed.
    pub seed: u64,
    /// KMeans restarts, when KMeans ran.
    pub kmeans_n_init: Option<usize>,
}

/// Results on one condition of the tool layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionReport {
    /// Objects.
    pub objects: usize,
    /// Images.
    pub views: usize,
    /// Bins k.
    pub k: usize,
    /// The single-view protocol with agglomerative clustering.
    pub single_view: SingleViewStats,
    /// MVEC.
    pub mvec: MvecStats,
    /// The single-view protocol with KMeans.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub single_view_kmeans: Option<SingleViewStats>,
    /// One clustering of the fused views.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fused: Option<Scores>,
}

/// One level of the brightness study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BrightnessLevel {
    /// Level name (`very_dark` .. `very_bright`).
    pub name: String,
    /// Factor on RGB.
    pub factor: f32,
    /// Single-view protocol.
    pub single_view: SingleViewStats,
    /// MVEC.
    pub mvec: MvecStats,
}

/// The brightness study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BrightnessReport {
    /// The condition it ran on.
    pub condition: String,
    /// The levels, darkest first.
    pub levels: Vec<BrightnessLevel>,
}

/// Report of the tool layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ToolReport {
    /// Dataset folder.
    pub dataset: String,
    /// Always `tool`.
    pub layout: String,
    /// The model.
    pub model: ModelInfo,
    /// Settings.
    pub config: EvalConfig,
    /// Per condition, by folder name.
    pub conditions: BTreeMap<String, ConditionReport>,
    /// The brightness study, unless skipped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub brightness: Option<BrightnessReport>,
    /// Wall time of feature extraction and of the protocols, ms.
    pub timings_ms: BTreeMap<String, u64>,
}

/// Report of the class-folder layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassReport {
    /// Dataset folder.
    pub dataset: String,
    /// Always `classes`.
    pub layout: String,
    /// The model.
    pub model: ModelInfo,
    /// Settings.
    pub config: EvalConfig,
    /// Images (= objects).
    pub images: usize,
    /// Clusters k = number of classes.
    pub k: usize,
    /// NMI of agglomerative clustering.
    pub nmi: f64,
    /// Purity.
    pub purity: f64,
    /// ARI.
    pub ari: f64,
    /// The same with KMeans.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kmeans: Option<Scores>,
    /// Wall time, ms.
    pub timings_ms: BTreeMap<String, u64>,
}

/// A report in either layout; serialises as the bare object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Report {
    /// Tool layout.
    Tool(ToolReport),
    /// Class-folder layout.
    Classes(ClassReport),
}

/// What the plots need beyond the report: one MVEC run with its objects' names and classes.
#[derive(Debug, Clone)]
pub struct Heatmap {
    /// Condition it belongs to.
    pub condition: String,
    /// The run (first seed).
    pub run: MvecResult,
    /// True class of each object.
    pub truth: Vec<usize>,
}

/// Resolves `lite0`/`lite1`/`lite2`, a manifest id or a manifest path.
pub fn resolve_model(model: &str, model_dir: Option<&Path>) -> Result<ResolvedModel, EvalError> {
    if model.ends_with(".json") {
        return Ok(ResolvedModel::load(Path::new(model))?);
    }
    let dir = model_dir.map_or_else(default_model_dir, Path::to_path_buf);
    let id = match model {
        "lite0" | "lite1" | "lite2" | "lite3" | "lite4" => format!("efficientnet_{model}"),
        other => other.to_string(),
    };
    Ok(ResolvedModel::find(&dir, &id)?)
}

fn progress_bar(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:>28} [{bar:30}] {pos}/{len}, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

impl EvalArgs {
    fn config(&self) -> EvalConfig {
        EvalConfig {
            linkage: self.linkage,
            consensus_linkage: self.consensus_linkage,
            crop: self.crop,
            flip: self.flip,
            locate: self.locate,
            sqrt: self.sqrt,
            l2: self.l2,
            problems: self.problems,
            partitions: self.partitions,
            seeds: self.seeds,
            seed: self.seed,
            kmeans_n_init: self.kmeans.then_some(self.n_init),
        }
    }

    fn options(&self, brightness: f32) -> FeatureOptions {
        FeatureOptions {
            crop: self.crop,
            flip: self.flip,
            brightness,
            locate: self.locate,
        }
    }
}

/// Runs the evaluation `args` describe; also returns the heatmap run (tool layout).
pub fn run(args: &EvalArgs) -> Result<(Report, Option<Heatmap>), EvalError> {
    let model = resolve_model(&args.model, args.model_dir.as_deref())?;
    let ort = find_onnxruntime(args.ort_lib.as_deref())?;
    let threads = args.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let info = ModelInfo {
        name: model.spec.id.clone(),
        sha256: model.spec.sha256.clone(),
        input_size: model.spec.input_size,
        feature_dim: model.spec.feature_dim,
    };
    let mut extractor = Extractor::new(model, &ort, threads, args.cache_dir.clone())?;
    match dataset::load(&args.dataset)? {
        Dataset::Tool(data) => {
            let (report, heat) = run_tool(args, &data, &mut extractor, info)?;
            Ok((Report::Tool(report), heat))
        }
        Dataset::Classes(data) => Ok((
            Report::Classes(run_classes(args, &data, &mut extractor, info)?),
            None,
        )),
    }
}

/// The worker's normalisation steps (`--sqrt`, `--l2`) on cached, flip-averaged features.
fn prepare(mut features: Vec<Vec<f32>>, args: &EvalArgs) -> Vec<Vec<f32>> {
    let recipe = urs_embed::Recipe {
        flip: args.flip,
        sqrt: args.sqrt,
        l2: args.l2,
    };
    for v in &mut features {
        recipe.normalise(v);
    }
    features
}

/// Single view and MVEC on one condition's features (flat, object by object).
fn study(
    args: &EvalArgs,
    flat: &[Vec<f32>],
    counts: &[usize],
    truth: &[usize],
    k: usize,
    what: &str,
) -> Result<
    (
        SingleViewStats,
        MvecStats,
        MvecResult,
        Option<SingleViewStats>,
    ),
    EvalError,
> {
    let mut objects: Vec<Vec<&[f32]>> = Vec::with_capacity(counts.len());
    let mut start = 0;
    for &c in counts {
        objects.push(flat[start..start + c].iter().map(Vec::as_slice).collect());
        start += c;
    }
    let bar = progress_bar(args.problems, &format!("{what} single view"));
    let single = protocol::single_view_study(
        &objects,
        truth,
        k,
        Clusterer::Agglomerative {
            linkage: args.linkage,
        },
        args.problems,
        args.seed,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
    let kmeans = if args.kmeans {
        let bar = progress_bar(args.problems, &format!("{what} kmeans"));
        let s = protocol::single_view_study(
            &objects,
            truth,
            k,
            Clusterer::KMeans {
                n_init: args.n_init,
            },
            args.problems,
            args.seed,
            &|| bar.inc(1),
        )?;
        bar.finish_and_clear();
        Some(s)
    } else {
        None
    };
    let bar = progress_bar(args.seeds, &format!("{what} mvec"));
    let (mvec, first) = protocol::mvec_study(
        &objects,
        truth,
        k,
        args.partitions,
        args.seeds,
        args.seed,
        args.linkage,
        args.consensus_linkage,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
    Ok((single, mvec, first, kmeans))
}

fn run_tool(
    args: &EvalArgs,
    data: &ToolDataset,
    extractor: &mut Extractor,
    model: ModelInfo,
) -> Result<(ToolReport, Option<Heatmap>), EvalError> {
    let k = data.classes.len();
    let mut conditions = BTreeMap::new();
    let mut timings = BTreeMap::new();
    let mut heat = None;
    let (mut t_features, mut t_protocols) = (0u64, 0u64);
    for cond in &data.conditions {
        if !args.conditions.is_empty() && !args.conditions.contains(&cond.name) {
            continue;
        }
        let images: Vec<_> = cond.views.iter().flatten().collect();
        let counts: Vec<usize> = cond.views.iter().map(Vec::len).collect();
        let t = Instant::now();
        let flat = prepare(
            extractor.features(&images, &args.options(1.0), &cond.name)?,
            args,
        );
        t_features += t.elapsed().as_millis() as u64;
        let t = Instant::now();
        let (single, mvec, first, kmeans) =
            study(args, &flat, &counts, &cond.labels, k, &cond.name)?;
        let fused = if args.fuse {
            let mut objects: Vec<Vec<&[f32]>> = Vec::new();
            let mut start = 0;
            for &c in &counts {
                objects.push(flat[start..start + c].iter().map(Vec::as_slice).collect());
                start += c;
            }
            Some(protocol::fused_views(
                &objects,
                &cond.labels,
                k,
                Clusterer::Agglomerative {
                    linkage: args.linkage,
                },
                args.seed,
            )?)
        } else {
            None
        };
        t_protocols += t.elapsed().as_millis() as u64;
        if cond.name == args.heatmap_condition || heat.is_none() {
            heat = Some(Heatmap {
                condition: cond.name.clone(),
                run: first,
                truth: cond.labels.clone(),
            });
        }
        conditions.insert(
            cond.name.clone(),
            ConditionReport {
                objects: counts.len(),
                views: images.len(),
                k,
                single_view: single,
                mvec,
                single_view_kmeans: kmeans,
                fused,
            },
        );
    }
    if conditions.is_empty() {
        return Err(EvalError::Config(format!(
            "none of the conditions {:?} is in the dataset",
            args.conditions
        )));
    }
    let brightness = match data
        .conditions
        .iter()
        .find(|c| c.name == args.brightness_condition)
    {
        None => None,
        Some(cond) => {
            let images: Vec<_> = cond.views.iter().flatten().collect();
            let counts: Vec<usize> = cond.views.iter().map(Vec::len).collect();
            let mut levels = Vec::new();
            for (name, factor) in BRIGHTNESS_LEVELS {
                let t = Instant::now();
                let flat = prepare(
                    extractor.features(&images, &args.options(factor), &cond.name)?,
                    args,
                );
                t_features += t.elapsed().as_millis() as u64;
                let t = Instant::now();
                let mut quick = args.clone();
                quick.kmeans = false;
                let (single, mvec, _, _) = study(
                    &quick,
                    &flat,
                    &counts,
                    &cond.labels,
                    k,
                    &format!("{} {name}", cond.name),
                )?;
                t_protocols += t.elapsed().as_millis() as u64;
                levels.push(BrightnessLevel {
                    name: name.to_string(),
                    factor,
                    single_view: single,
                    mvec,
                });
            }
            Some(BrightnessReport {
                condition: cond.name.clone(),
                levels,
            })
        }
    };
    timings.insert("features".to_string(), t_features);
    timings.insert("protocols".to_string(), t_protocols);
    Ok((
        ToolReport {
            dataset: args.dataset.display().to_string(),
            layout: "tool".into(),
            model,
            config: args.config(),
            conditions,
            brightness,
            timings_ms: timings,
        },
        heat,
    ))
}

fn run_classes(
    args: &EvalArgs,
    data: &ClassDataset,
    extractor: &mut Extractor,
    model: ModelInfo,
) -> Result<ClassReport, EvalError> {
    let k = data.classes.len();
    let images: Vec<_> = data.images.iter().collect();
    let t = Instant::now();
    let flat = prepare(
        extractor.features(&images, &args.options(1.0), "images")?,
        args,
    );
    let t_features = t.elapsed().as_millis() as u64;
    let refs: Vec<&[f32]> = flat.iter().map(Vec::as_slice).collect();
    let t = Instant::now();
    let scores = protocol::whole_dataset(
        &refs,
        &data.labels,
        k,
        Clusterer::Agglomerative {
            linkage: args.linkage,
        },
        args.seed,
    )?;
    let kmeans = if args.kmeans {
        Some(protocol::whole_dataset(
            &refs,
            &data.labels,
            k,
            Clusterer::KMeans {
                n_init: args.n_init,
            },
            args.seed,
        )?)
    } else {
        None
    };
    let mut timings = BTreeMap::new();
    timings.insert("features".to_string(), t_features);
    timings.insert("protocols".to_string(), t.elapsed().as_millis() as u64);
    Ok(ClassReport {
        dataset: args.dataset.display().to_string(),
        layout: "classes".into(),
        model,
        config: args.config(),
        images: images.len(),
        k,
        nmi: scores.nmi,
        purity: scores.purity,
        ari: scores.ari,
        kmeans,
        timings_ms: timings,
    })
}
