//! A worker's configuration (what `urs node inference-worker` parses its options into) and what
//! it publishes of it when it starts.

use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use urs_embed::{
    default_model_dir, Backend, BackendKind, EmbedConfig, EmbedError, Embedder, Synthetic,
};

/// Configuration of a worker (what `urs node inference-worker` parses its options into).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct WorkerConfig {
    /// Cell id (default `cell0`).
    pub cell: String,
    /// Worker id, unique in the cell (default: `worker-<pid>`).
    pub id: Option<String>,
    /// Model, recipe and ONNX Runtime threads (default: [`EmbedConfig::default`]).
    pub embed: EmbedConfig,
    /// Folder of model manifests (default: `$URS_MODEL_DIR` or `./models`).
    pub model_dir: Option<PathBuf>,
    /// ONNX Runtime shared library (default: `$ORT_DYLIB_PATH` or the one in `./.venv`).
    pub ort_lib: Option<PathBuf>,
    /// Largest batch run through the network at once (default 4).
    pub batch: usize,
    /// Frames this worker accepts in flight, announced to camera-edge (default 8; 1 to
    /// [`urs_protocol::limits::MAX_WORKER_CAPACITY`], a value outside clamped).
    pub capacity: u32,
    /// The ONNX model, or a synthetic backend for benchmarking dispatch (default onnx).
    pub backend: BackendKind,
    /// Synthetic backend: time each frame takes, milliseconds (default 20).
    pub hold_ms: u64,
    /// Synthetic backend: feature dimension (default 64).
    pub synthetic_dim: usize,
    /// How long to wait for camera-edge to send a damaged frame again, milliseconds; 0 rejects a
    /// damaged frame at once (default 1000).
    pub refetch_timeout_ms: u64,
    /// Frames waiting for the network at most; more are shed, counted and logged (camera-edge
    /// sends them again) (default 64).
    pub queue_frames: usize,
    /// Bytes of frames waiting for the network at most (default 128 MiB).
    pub queue_bytes: usize,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self {
            cell: "cell0".into(),
            id: None,
            embed: EmbedConfig::default(),
            model_dir: None,
            ort_lib: None,
            batch: 4,
            capacity: 8,
            backend: BackendKind::Onnx,
            hold_ms: 20,
            synthetic_dim: 64,
            refetch_timeout_ms: 1000,
            queue_frames: 64,
            queue_bytes: 128 * 1024 * 1024,
        }
    }
}

impl WorkerConfig {
    /// The worker id, defaulted from the process id.
    pub fn worker_id(&self) -> String {
        self.id
            .clone()
            .unwrap_or_else(|| format!("worker-{}", std::process::id()))
    }

    /// The backend this configuration names (loads the model for ONNX).
    pub fn load_backend(&self) -> Result<Backend, EmbedError> {
        match self.backend {
            BackendKind::Onnx => Ok(self.load_embedder()?.into()),
            BackendKind::Synthetic => Ok(Backend::Synthetic(Synthetic {
                hold: Duration::from_millis(self.hold_ms),
                dim: self
                    .synthetic_dim
                    .clamp(1, urs_protocol::limits::MAX_FEATURE_DIM),
            })),
        }
    }

    /// Loads the model and ONNX Runtime this configuration names.
    pub fn load_embedder(&self) -> Result<Embedder, EmbedError> {
        let dir = self.model_dir.clone().unwrap_or_else(default_model_dir);
        Embedder::from_config(&self.embed, &dir, self.ort_lib.as_deref())
    }
}

/// What a worker publishes as its effective configuration: the configuration (its id filled in)
/// and the model it loaded, read back by [`urs_embed::WorkerEmbedding::from_config_json`].
#[derive(Debug, Serialize)]
pub struct EffectiveConfig<'a> {
    /// The configuration.
    #[serde(flatten)]
    pub config: &'a WorkerConfig,
    /// The feature space the features carry (model id and recipe).
    pub model_id: String,
    /// The sha256 of the model file.
    pub model_sha256: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_published_configuration_names_the_embedding() {
        let config = WorkerConfig {
            id: Some("worker-3".into()),
            embed: EmbedConfig {
                model: "m".into(),
                flip: false,
                ..EmbedConfig::default()
            },
            ..WorkerConfig::default()
        };
        let json = serde_json::to_string(&EffectiveConfig {
            config: &config,
            model_id: config.embed.feature_space(),
            model_sha256: "ab".into(),
        })
        .unwrap();
        let back: WorkerConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, config);
        let embedding = urs_embed::WorkerEmbedding::from_config_json(&json).unwrap();
        assert_eq!(embedding.embed, config.embed);
        assert_eq!(embedding.model_id, "m+sqrt+l2");
        assert_eq!(embedding.model_sha256, "ab");
        assert_eq!(embedding.backend, BackendKind::Onnx);
    }

    #[test]
    fn defaults_fill_what_a_configuration_leaves_out() {
        let c: WorkerConfig = serde_json::from_str(r#"{"cell":"line1"}"#).unwrap();
        assert_eq!(
            c,
            WorkerConfig {
                cell: "line1".into(),
                ..WorkerConfig::default()
            }
        );
        assert!(c.worker_id().starts_with("worker-"));
    }
}
