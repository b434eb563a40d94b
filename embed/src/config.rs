//! The embedding as a value: which model, which recipe, how many threads. A worker runs it and
//! announces it ([`WorkerEmbedding`], in its published configuration); `urs verify` reads it back
//! from a recording and rebuilds exactly that embedder with [`Embedder::from_config`].

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{
    find_onnxruntime, find_onnxruntime_gpu, ort_environment, BackendKind, EmbedError, Embedder,
    Recipe, ResolvedModel,
};

/// Which model and recipe turn images into features.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
#[serde(default)]
pub struct EmbedConfig {
    /// Model id: `<model-dir>/<id>.json` is its manifest (default `efficientnet_lite2_300`).
    pub model: String,
    /// Average the features of each image and of its mirror image (default true).
    pub flip: bool,
    /// Power-normalise every feature vector: signed square root of each component, before L2
    /// (default true).
    pub sqrt: bool,
    /// Scale every feature vector to unit length (default true).
    pub l2: bool,
    /// ONNX Runtime intra-op threads (default 1).
    pub threads: usize,
    /// Where the network runs (default the CPU). Not part of the feature space: a GPU computes
    /// the same features to rounding.
    pub device: Device,
}

/// Where a worker runs the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    /// ONNX Runtime's CPU execution provider.
    #[default]
    Cpu,
    /// ONNX Runtime's CUDA execution provider (the `onnxruntime-gpu` wheel and NVIDIA's CUDA and
    /// cuDNN wheels, installed by `URS_GPU=1 tools/setup.sh`). Without a usable GPU the embedder
    /// fails to load with [`EmbedError::DeviceUnavailable`], never falls back to the CPU.
    Cuda,
}

impl Device {
    /// Every device, in the order the command line lists them.
    pub const ALL: [Device; 2] = [Device::Cpu, Device::Cuda];

    /// The lowercase name used by serde and the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Device::Cpu => "cpu",
            Device::Cuda => "cuda",
        }
    }
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A device name that is not one of [`Device::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown device {0:?} (expected cpu or cuda)")]
pub struct UnknownDevice(pub String);

impl std::str::FromStr for Device {
    type Err = UnknownDevice;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Device::ALL
            .into_iter()
            .find(|d| d.as_str() == s)
            .ok_or_else(|| UnknownDevice(s.to_string()))
    }
}

impl Default for EmbedConfig {
    fn default() -> Self {
        Self {
            model: Self::DEFAULT_MODEL.to_string(),
            flip: Recipe::DEFAULT.flip,
            sqrt: Recipe::DEFAULT.sqrt,
            l2: Recipe::DEFAULT.l2,
            threads: 1,
            device: Device::Cpu,
        }
    }
}

impl EmbedConfig {
    /// The model a worker runs unless told otherwise.
    pub const DEFAULT_MODEL: &'static str = "efficientnet_lite2_300";

    /// The recipe around the network.
    pub fn recipe(&self) -> Recipe {
        Recipe {
            flip: self.flip,
            sqrt: self.sqrt,
            l2: self.l2,
        }
    }

    /// The id of the feature space this configuration produces (`<model>+flip+sqrt+l2`...).
    pub fn feature_space(&self) -> String {
        self.recipe().feature_space(&self.model)
    }

    /// The configuration whose feature space is `space` (the model id the features carry), with
    /// the default thread count; `None` for an unknown recipe suffix.
    pub fn from_feature_space(space: &str) -> Option<Self> {
        let (model, recipe) = Recipe::parse(space)?;
        Some(Self {
            model: model.to_string(),
            flip: recipe.flip,
            sqrt: recipe.sqrt,
            l2: recipe.l2,
            ..Self::default()
        })
    }
}

impl Embedder {
    /// Loads the embedder `config` names: the manifest `<model_dir>/<model>.json` (its ONNX
    /// file's sha256 checked), ONNX Runtime from `ort_lib` (default: [`find_onnxruntime`], or
    /// for [`Device::Cuda`] [`find_onnxruntime_gpu`]), the device, the thread count and the
    /// recipe. The same call a worker makes, so `urs verify` given a
    /// worker's recorded [`EmbedConfig`] runs exactly the embedder that worker ran.
    pub fn from_config(
        config: &EmbedConfig,
        model_dir: &Path,
        ort_lib: Option<&Path>,
    ) -> Result<Self, EmbedError> {
        let model = ResolvedModel::find(model_dir, &config.model)?;
        let lib = match config.device {
            Device::Cpu => find_onnxruntime(ort_lib)?,
            Device::Cuda => find_onnxruntime_gpu(ort_lib)?,
        };
        let env = ort_environment(&lib)?;
        Ok(
            Embedder::on_device(&env, model, config.threads, config.device)?
                .with_recipe(config.recipe()),
        )
    }
}

/// What an inference worker's published configuration (`NodeConfig::config_json` of role
/// `inference-worker`) says about its features: read from the whole JSON, other keys ignored.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct WorkerEmbedding {
    /// The model, recipe and threads it ran.
    pub embed: EmbedConfig,
    /// The backend (features of the synthetic one are not the model's).
    #[serde(default)]
    pub backend: BackendKind,
    /// The feature space its features carry as `model_id`.
    pub model_id: String,
    /// The sha256 of the ONNX file it loaded (its features carry the same).
    pub model_sha256: String,
}

impl WorkerEmbedding {
    /// Reads the embedding out of a worker's published configuration JSON.
    pub fn from_config_json(json: &str) -> Result<Self, EmbedError> {
        serde_json::from_str(json).map_err(EmbedError::ConfigJson)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_pipeline_recipe() {
        let c = EmbedConfig::default();
        assert_eq!(c.recipe(), Recipe::DEFAULT);
        assert_eq!(c.feature_space(), "efficientnet_lite2_300+flip+sqrt+l2");
        assert_eq!(EmbedConfig::from_feature_space(&c.feature_space()), Some(c));
        assert_eq!(EmbedConfig::from_feature_space("m+blur"), None);
        let partial: EmbedConfig = serde_json::from_str(r#"{"model":"m","sqrt":false}"#).unwrap();
        assert_eq!(
            partial,
            EmbedConfig {
                model: "m".into(),
                sqrt: false,
                ..EmbedConfig::default()
            }
        );
    }

    #[test]
    fn a_worker_configuration_yields_its_embedding() {
        let json = r#"{"cell":"c","id":"w","embed":{"model":"m","flip":false,"sqrt":true,"l2":true,"threads":2},
            "backend":"onnx","batch":4,"model_id":"m+sqrt+l2","model_sha256":"ab"}"#;
        let e = WorkerEmbedding::from_config_json(json).unwrap();
        assert_eq!(e.embed.feature_space(), e.model_id);
        assert_eq!(e.embed.threads, 2);
        assert_eq!(e.backend, BackendKind::Onnx);
        assert!(WorkerEmbedding::from_config_json("{}").is_err());
    }
}
