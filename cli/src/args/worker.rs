//! Command-line options of the inference worker (`urs node inference-worker`): the flags of
//! [`urs_inference_worker::WorkerConfig`], with the same defaults.

use std::path::PathBuf;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use urs_embed::{BackendKind, Device, EmbedConfig};
use urs_inference_worker::WorkerConfig;

/// Options of a worker.
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerArgs {
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// Worker id, unique in the cell (default: worker-<pid>).
    #[arg(long)]
    pub id: Option<String>,
    /// Model id: `<model-dir>/<id>.json` is its manifest.
    #[arg(long, default_value = EmbedConfig::DEFAULT_MODEL)]
    pub model: String,
    /// Average the features of each image and of its mirror image (twice the inference).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub flip: bool,
    /// Power-normalise every feature vector (signed square root of each component, before L2).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub sqrt: bool,
    /// Scale every feature vector to unit length.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub l2: bool,
    /// Folder of model manifests (default: $URS_MODEL_DIR or ./models).
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// ONNX Runtime shared library (default: $ORT_DYLIB_PATH or the one in ./.venv).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Where the network runs: cpu, or cuda (ONNX Runtime's CUDA execution provider, from
    /// `URS_GPU=1 tools/setup.sh`); without a usable GPU the worker fails at start.
    #[arg(long, default_value_t = Device::Cpu, value_parser = device_parser())]
    pub device: Device,
    /// Largest batch run through the network at once.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Frames this worker accepts in flight (announced to camera-edge), 1 to 64.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=urs_protocol::limits::MAX_WORKER_CAPACITY as i64))]
    pub capacity: u32,
    /// Backend: the ONNX model, or a synthetic one for benchmarking dispatch.
    #[arg(long, default_value_t = BackendKind::Onnx, value_parser = backend_parser())]
    pub backend: BackendKind,
    /// Synthetic backend: time each frame takes, milliseconds.
    #[arg(long, default_value_t = 20)]
    pub hold_ms: u64,
    /// Synthetic backend: feature dimension.
    #[arg(long, default_value_t = 64)]
    pub synthetic_dim: usize,
    /// How long to wait for camera-edge to send a damaged frame again, milliseconds (0: reject a
    /// damaged frame at once).
    #[arg(long, default_value_t = 1000)]
    pub refetch_timeout_ms: u64,
    /// Frames waiting for the network at most; more are shed (counted, logged).
    #[arg(long, default_value_t = 64)]
    pub queue_frames: usize,
    /// Bytes of frames waiting for the network at most.
    #[arg(long, default_value_t = 128 * 1024 * 1024)]
    pub queue_bytes: usize,
}

/// `--device`: one of [`Device::ALL`], listed in the help.
fn device_parser() -> impl TypedValueParser<Value = Device> {
    PossibleValuesParser::new(Device::ALL.map(Device::as_str)).try_map(|s| s.parse::<Device>())
}

/// `--backend`: one of [`BackendKind::ALL`], listed in the help.
fn backend_parser() -> impl TypedValueParser<Value = BackendKind> {
    PossibleValuesParser::new(BackendKind::ALL.map(BackendKind::as_str))
        .try_map(|s| s.parse::<BackendKind>())
}

impl WorkerArgs {
    /// The worker's configuration; the cell (and the id, when given) must be valid ids.
    pub fn into_config(self) -> anyhow::Result<WorkerConfig> {
        urs_protocol::keys::validate_id("cell", &self.cell)?;
        if let Some(id) = &self.id {
            urs_protocol::keys::validate_id("worker", id)?;
        }
        Ok(WorkerConfig {
            cell: self.cell,
            id: self.id,
            embed: EmbedConfig {
                model: self.model,
                flip: self.flip,
                sqrt: self.sqrt,
                l2: self.l2,
                threads: self.threads,
                device: self.device,
            },
            model_dir: self.model_dir,
            ort_lib: self.ort_lib,
            batch: self.batch,
            capacity: self.capacity,
            backend: self.backend,
            hold_ms: self.hold_ms,
            synthetic_dim: self.synthetic_dim,
            refetch_timeout_ms: self.refetch_timeout_ms,
            queue_frames: self.queue_frames,
            queue_bytes: self.queue_bytes,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_the_configuration_defaults() {
        let args: WorkerArgs = crate::args::parse_args(&[]).unwrap();
        assert_eq!(args.into_config().unwrap(), WorkerConfig::default());
    }

    #[test]
    fn every_flag_reaches_the_configuration() {
        let args: WorkerArgs = crate::args::parse_args(&[
            "--cell",
            "line1",
            "--id",
            "w7",
            "--model",
            "m",
            "--flip",
            "false",
            "--sqrt",
            "false",
            "--l2",
            "false",
            "--threads",
            "3",
            "--device",
            "cuda",
            "--batch",
            "2",
            "--capacity",
            "5",
            "--backend",
            "synthetic",
            "--hold-ms",
            "7",
            "--synthetic-dim",
            "9",
            "--refetch-timeout-ms",
            "0",
            "--model-dir",
            "/m",
            "--ort-lib",
            "/o.so",
        ])
        .unwrap();
        let c = args.into_config().unwrap();
        assert_eq!(
            c,
            WorkerConfig {
                cell: "line1".into(),
                id: Some("w7".into()),
                embed: EmbedConfig {
                    model: "m".into(),
                    flip: false,
                    sqrt: false,
                    l2: false,
                    threads: 3,
                    device: Device::Cuda,
                },
                model_dir: Some("/m".into()),
                ort_lib: Some("/o.so".into()),
                batch: 2,
                capacity: 5,
                backend: BackendKind::Synthetic,
                hold_ms: 7,
                synthetic_dim: 9,
                refetch_timeout_ms: 0,
                ..WorkerConfig::default()
            }
        );
        assert!(crate::args::parse_args::<WorkerArgs>(&["--backend", "gpu"]).is_err());
        let bad: WorkerArgs = crate::args::parse_args(&["--id", "a/b"]).unwrap();
        assert!(bad.into_config().is_err());
    }
}
