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
pub mod results;
pub mod run;
pub mod stream;

pub use results::*;
pub use run::{resolve_model, run};

use std::path::PathBuf;

use urs_cluster::{ClusterError, Linkage};
use urs_embed::{Crop, EmbedError};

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
    /// The dataset has no usable layout, or an image of it cannot be used.
    #[error("dataset: {0}")]
    Dataset(String),
    /// A folder of the dataset cannot be read.
    #[error("dataset: {}: {source}", path.display())]
    DatasetIo {
        /// The folder.
        path: PathBuf,
        /// What reading it said.
        #[source]
        source: std::io::Error,
    },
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
    #[error("io: {}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the file system said.
        #[source]
        source: std::io::Error,
    },
    /// The report does not serialise to JSON.
    #[error("report json: {0}")]
    ReportJson(#[from] serde_json::Error),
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
    /// Also sort the dataset as a stream of sessions into the same bins, with the bin memory on
    /// and off (see [`stream`]).
    #[arg(long)]
    pub stream: bool,
    /// Objects per session of `--stream`.
    #[arg(long, default_value_t = 7)]
    pub session_objects: usize,
    /// Items remembered per bin in `--stream`.
    #[arg(long, default_value_t = urs_decide::memory::DEFAULT_MEMORY_SIZE)]
    pub bin_memory_size: u32,
    /// New-kind threshold (Ward height) of `--stream`.
    #[arg(long, default_value_t = urs_cluster::DEFAULT_NEW_KIND_DISTANCE)]
    pub new_kind_distance: f64,
    /// How `--stream` decides a session with the memory.
    #[arg(long, value_enum, default_value_t = stream::StreamMethod::Constrained)]
    pub stream_method: stream::StreamMethod,
    /// The parameter of `--stream-method` (see `urs_eval::stream::StreamMethod`; its default when
    /// not given).
    #[arg(long)]
    pub stream_param: Option<f64>,
    /// `--stream` with a holding area of this many objects: an object that would open an empty
    /// bin on its own (no other object of its session with it) is left where it is and decided
    /// with the next session, up to this many at a time; the last session places everything.
    /// 0: every object is placed in its own session (the cell's behaviour).
    #[arg(long, default_value_t = 0)]
    pub stream_hold: usize,
    /// `--stream` study only, not a rule a cell can run: the first session is placed by the
    /// classes, the later ones by `--stream-method` (how much of the loss is the first session's).
    #[arg(long)]
    pub stream_oracle_first: bool,
}

/// `--crop`: one of [`Crop::ALL`], listed in the help.
fn crop_parser() -> impl clap::builder::TypedValueParser<Value = Crop> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(Crop::ALL.map(Crop::as_str))
        .try_map(|s| s.parse::<Crop>())
}
