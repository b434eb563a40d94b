//! urs-embed: images to feature vectors, with no transport. What an inference worker runs on each
//! frame, and what `urs verify` and `urs eval` run offline.
//!
//! * [`model`]: the model manifest (`models/<id>.json`), its sha256 check, and where the model and
//!   ONNX Runtime are found;
//! * [`preprocess`]: decode and localise (with `urs-vision`), crop, resize, normalise per channel,
//!   flip; CHW layout;
//! * [`embedder`]: the CNN through ONNX Runtime and the [`Recipe`] around it (flip averaging, power
//!   and L2 normalisation), which names the feature space;
//! * [`backend`]: the CNN or a synthetic stand-in for benchmarking dispatch;
//! * [`config`]: the embedding as a serde value ([`EmbedConfig`]), what a worker announces about it
//!   ([`WorkerEmbedding`]), and [`Embedder::from_config`], which rebuilds exactly the embedder a
//!   recorded worker ran.

pub mod backend;
pub mod config;
pub mod embedder;
pub mod model;
pub mod preprocess;

use std::path::PathBuf;
use std::sync::Arc;

use urs_protocol::Roi;

pub use backend::{Backend, BackendKind, Synthetic};
pub use config::{Device, EmbedConfig, UnknownDevice, WorkerEmbedding};
pub use embedder::{ort_environment, EmbedInput, Embedder, Recipe};
pub use model::{
    default_model_dir, find_onnxruntime, find_onnxruntime_gpu, onnxruntime_in_venv, sha256_file,
    ModelSpec, ResolvedModel, GPU_RUNTIME_DIR,
};
pub use preprocess::{flip_horizontal, Crop, Preprocessor};

/// Errors of loading a model and embedding images.
#[derive(Debug, thiserror::Error)]
pub enum EmbedError {
    /// The model manifest cannot be read.
    #[error("model {}: cannot read the model manifest: {source} (run tools/setup.sh)", path.display())]
    ManifestRead {
        /// The manifest.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The model manifest is not JSON of a [`ModelSpec`].
    #[error("model {}: not a model manifest: {source}", path.display())]
    ManifestParse {
        /// The manifest.
        path: PathBuf,
        /// Why.
        #[source]
        source: serde_json::Error,
    },
    /// The manifest declares a zero size, dimension or divisor.
    #[error("model {}: input_size, feature_dim and std must be non-zero", path.display())]
    ManifestInvalid {
        /// The manifest.
        path: PathBuf,
    },
    /// The ONNX file cannot be read.
    #[error("model {}: cannot read the ONNX file: {source}", path.display())]
    ModelRead {
        /// The ONNX file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The ONNX file is not the one the manifest names.
    #[error(
        "model {}: sha256 {actual} does not match the manifest's {expected} (re-run tools/setup.sh)",
        path.display()
    )]
    ModelHash {
        /// The ONNX file.
        path: PathBuf,
        /// Its hash.
        actual: String,
        /// The manifest's.
        expected: String,
    },
    /// No ONNX Runtime library was named or found.
    #[error("onnx runtime: ONNX Runtime library not found: set ORT_DYLIB_PATH or run tools/setup.sh (it installs the onnxruntime wheel into .venv)")]
    OrtNotFound,
    /// The ONNX Runtime library did not load.
    #[error("onnx runtime: cannot load ONNX Runtime from {}: {source}", library.display())]
    OrtLoad {
        /// The library.
        library: PathBuf,
        /// Why (shared: the process keeps the first outcome).
        #[source]
        source: Arc<ort::LoadDynamicError>,
    },
    /// The process's ONNX Runtime environment could not be created.
    #[error("onnx runtime: cannot create the ONNX Runtime environment: {source}")]
    OrtEnvironment {
        /// Why (shared: the process keeps the first outcome).
        #[source]
        source: Arc<ort::Error>,
    },
    /// A session option was refused.
    #[error("onnx runtime: {0}")]
    SessionOptions(#[source] ort::Error),
    /// ONNX Runtime could not load the model.
    #[error("onnx runtime: loading {}: {source}", path.display())]
    ModelLoad {
        /// The ONNX file.
        path: PathBuf,
        /// Why.
        #[source]
        source: ort::Error,
    },
    /// The preprocessed input does not have the model's shape.
    #[error("onnx runtime: input shape: {0}")]
    InputShape(#[source] ndarray::ShapeError),
    /// The input could not be handed to ONNX Runtime.
    #[error("onnx runtime: {0}")]
    InputTensor(#[source] ort::Error),
    /// Running the network failed.
    #[error("onnx runtime: inference: {0}")]
    Inference(#[source] ort::Error),
    /// The model has no output of the manifest's name.
    #[error("onnx runtime: the model has no output named {0:?}")]
    NoOutput(String),
    /// The output is not a float tensor.
    #[error("onnx runtime: output: {0}")]
    Output(#[source] ort::Error),
    /// The output does not have one row of `dim` values per image.
    #[error("onnx runtime: output shape {shape} is not [{n}, {dim}]")]
    OutputShape {
        /// The shape the network returned.
        shape: String,
        /// Images run.
        n: usize,
        /// The manifest's feature dimension.
        dim: usize,
    },
    /// Fewer output rows than images (a bug, not an input problem).
    #[error("onnx runtime: missing output row")]
    MissingRow,
    /// The network run of a batch failed: every image of the batch carries that failure.
    #[error(transparent)]
    Batch(Arc<EmbedError>),
    /// The image does not decode (corrupt, truncated, or over the size limits).
    #[error("image: {0}")]
    Decode(#[from] urs_vision::DecodeError),
    /// The object's region does not fit in its image.
    #[error(
        "image: region {}x{} at ({}, {}) is outside the {width}x{height} image",
        roi.width, roi.height, roi.x, roi.y
    )]
    RegionOutside {
        /// The region.
        roi: Roi,
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
    },
    /// A decoded buffer that does not hold `w * h` RGB pixels.
    #[error("image: bad decoded buffer: {0}")]
    Buffer(#[source] fast_image_resize::ImageBufferError),
    /// Resizing failed.
    #[error("image: resize failed: {0}")]
    Resize(#[source] fast_image_resize::ResizeError),
    /// A worker's published configuration does not hold its embedding.
    #[error("worker configuration: {0}")]
    ConfigJson(#[source] serde_json::Error),
    /// The device asked for cannot run the network here (no GPU build of ONNX Runtime, no GPU);
    /// the worker does not start rather than run somewhere else.
    #[error("device {device}: {reason}")]
    DeviceUnavailable {
        /// The device asked for.
        device: Device,
        /// What is missing and how to get it.
        reason: String,
    },
    /// ONNX Runtime refused to start the device's execution provider (no GPU, no driver, CUDA
    /// or cuDNN libraries missing).
    #[error("device {device}: ONNX Runtime could not start its {provider}: {source} (is there a GPU, its driver, and the CUDA/cuDNN wheels of URS_GPU=1 tools/setup.sh?)")]
    DeviceFailed {
        /// The device asked for.
        device: Device,
        /// The execution provider.
        provider: &'static str,
        /// Why.
        #[source]
        source: ort::Error,
    },
}
