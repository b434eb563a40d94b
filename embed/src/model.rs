//! The model manifest (`models/<id>.json`, written by `tools/convert_model.py`) and the ONNX
//! Runtime library the embedder loads.

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::EmbedError;

/// What the worker needs to know to feed a model: where it is, what it expects, what it returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSpec {
    /// Model id, e.g. `efficientnet_lite0`.
    pub id: String,
    /// ONNX file, relative to the manifest's folder.
    pub onnx: String,
    /// sha256 of the ONNX file, hex; checked when the model is loaded.
    pub sha256: String,
    /// Name of the input tensor (NCHW float32).
    pub input_name: String,
    /// Name of the feature output ([N, feature_dim]).
    pub output_name: String,
    /// Side of the square input, pixels.
    pub input_size: u32,
    /// Per-channel value subtracted from 0..255 RGB.
    pub mean: [f32; 3],
    /// Per-channel divisor applied after the mean.
    pub std: [f32; 3],
    /// Length of the feature vector.
    pub feature_dim: usize,
}

/// A model spec with its resolved file.
#[derive(Debug, Clone)]
pub struct ResolvedModel {
    /// The manifest.
    pub spec: ModelSpec,
    /// Absolute path of the ONNX file.
    pub onnx_path: PathBuf,
}

impl ResolvedModel {
    /// Reads a model manifest and checks the ONNX file's hash against it.
    pub fn load(manifest_path: &Path) -> Result<Self, EmbedError> {
        let path = || manifest_path.to_path_buf();
        let text =
            std::fs::read_to_string(manifest_path).map_err(|source| EmbedError::ManifestRead {
                path: path(),
                source,
            })?;
        let spec: ModelSpec =
            serde_json::from_str(&text).map_err(|source| EmbedError::ManifestParse {
                path: path(),
                source,
            })?;
        if spec.input_size == 0 || spec.feature_dim == 0 || spec.std.contains(&0.0) {
            return Err(EmbedError::ManifestInvalid { path: path() });
        }
        let dir = manifest_path.parent().unwrap_or(Path::new("."));
        let onnx_path = dir.join(&spec.onnx);
        let actual = sha256_file(&onnx_path).map_err(|source| EmbedError::ModelRead {
            path: onnx_path.clone(),
            source,
        })?;
        if actual != spec.sha256 {
            return Err(EmbedError::ModelHash {
                path: onnx_path,
                actual,
                expected: spec.sha256,
            });
        }
        Ok(Self { spec, onnx_path })
    }

    /// Finds `<dir>/<id>.json` and loads it.
    pub fn find(model_dir: &Path, id: &str) -> Result<Self, EmbedError> {
        Self::load(&model_dir.join(format!("{id}.json")))
    }
}

/// Hex sha256 of a file, streamed.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hex::encode(hasher.finalize()))
}

/// The default model folder: `$URS_MODEL_DIR`, else `models/` under the current directory.
pub fn default_model_dir() -> PathBuf {
    std::env::var_os("URS_MODEL_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("models"))
}

/// Finds the ONNX Runtime shared library: `explicit`, else `$ORT_DYLIB_PATH`, else the one inside
/// the project's `.venv` (installed from the PyPI `onnxruntime` wheel by `tools/setup.sh`).
pub fn find_onnxruntime(explicit: Option<&Path>) -> Result<PathBuf, EmbedError> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return Ok(PathBuf::from(p));
    }
    onnxruntime_in_venv(Path::new(".venv")).ok_or(EmbedError::OrtNotFound)
}

/// Where `URS_GPU=1 tools/setup.sh` installs the `onnxruntime-gpu` wheel and NVIDIA's CUDA and
/// cuDNN wheels (`pip install --target`): apart from `.venv`, whose `onnxruntime` is the CPU
/// build (the two wheels install the same Python package).
pub const GPU_RUNTIME_DIR: &str = ".venv-gpu";

/// The ONNX Runtime library for [`crate::Device::Cuda`]: `explicit`, else `$ORT_DYLIB_PATH`,
/// else the `onnxruntime-gpu` wheel's under [`GPU_RUNTIME_DIR`]; without one,
/// [`EmbedError::DeviceUnavailable`] saying how to install it.
pub fn find_onnxruntime_gpu(explicit: Option<&Path>) -> Result<PathBuf, EmbedError> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return Ok(PathBuf::from(p));
    }
    onnxruntime_in_dir(&Path::new(GPU_RUNTIME_DIR).join("onnxruntime/capi")).ok_or_else(|| {
        EmbedError::DeviceUnavailable {
            device: crate::Device::Cuda,
            reason: format!(
                "no GPU build of ONNX Runtime: {GPU_RUNTIME_DIR}/onnxruntime/capi has no \
                 libonnxruntime.so (install it with URS_GPU=1 tools/setup.sh, or name one with \
                 --ort-lib / ORT_DYLIB_PATH)"
            ),
        }
    })
}

/// Whether a file name is ONNX Runtime's shared library: `libonnxruntime.so*` (Linux) or
/// `libonnxruntime*.dylib` (macOS), as the PyPI wheels ship it.
fn is_onnxruntime_lib(name: &str) -> bool {
    name.starts_with("libonnxruntime.so")
        || (name.starts_with("libonnxruntime.") && name.ends_with(".dylib"))
}

/// The newest ONNX Runtime library in a wheel's `onnxruntime/capi` folder.
fn onnxruntime_in_dir(capi: &Path) -> Option<PathBuf> {
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(capi)
        .ok()?
        .flatten()
        .map(|f| f.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(is_onnxruntime_lib)
        })
        .collect();
    candidates.sort();
    candidates.pop()
}

/// The newest ONNX Runtime library (`libonnxruntime.so*`, or `libonnxruntime*.dylib` on macOS)
/// of the `onnxruntime` wheel installed in a virtual environment.
pub fn onnxruntime_in_venv(venv: &Path) -> Option<PathBuf> {
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(venv.join("lib"))
        .ok()?
        .flatten()
        .filter_map(|e| onnxruntime_in_dir(&e.path().join("site-packages/onnxruntime/capi")))
        .collect();
    candidates.sort();
    candidates.pop()
}

#[cfg(test)]
mod library_name_tests {
    use super::is_onnxruntime_lib;

    #[test]
    fn the_wheels_library_is_found_on_linux_and_macos() {
        assert!(is_onnxruntime_lib("libonnxruntime.so.1.23.2"));
        assert!(is_onnxruntime_lib("libonnxruntime.so"));
        assert!(is_onnxruntime_lib("libonnxruntime.1.23.2.dylib"));
        assert!(!is_onnxruntime_lib("libonnxruntime_providers_shared.so"));
        assert!(!is_onnxruntime_lib("onnxruntime_pybind11_state.so"));
        assert!(!is_onnxruntime_lib("libonnxruntime_providers_shared.dylib"));
    }
}
