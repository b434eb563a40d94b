//! The CNN: an ONNX Runtime session over a model manifest, images in, feature vectors out.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use ort::environment::Environment;
use ort::session::Session;

use crate::Device;
use ort::value::TensorRef;
use urs_protocol::{ImageEncoding, Roi};

use crate::model::ResolvedModel;
use crate::preprocess::{decode_pixels, flip_horizontal, Preprocessor};
use crate::EmbedError;

/// What the embedder does around the network, in this order: test-time flip averaging, power
/// normalisation (the signed square root of every component) and L2 normalisation. Part of the
/// feature space: features made with different recipes do not mix, so the recipe is written into
/// the model id the features carry (`efficientnet_lite2+flip+sqrt+l2`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Recipe {
    /// Average the features of the image and of its mirror image.
    pub flip: bool,
    /// Replace every component `x` by `sign(x) * sqrt(|x|)`, which evens out the few large
    /// activations of a pooled CNN vector against the many small ones.
    pub sqrt: bool,
    /// Scale the feature vector to unit length.
    pub l2: bool,
}

impl Recipe {
    /// The pipeline's default: all three (see the README's evaluation of the variants).
    pub const DEFAULT: Recipe = Recipe {
        flip: true,
        sqrt: true,
        l2: true,
    };

    /// The model id with the recipe appended (`id`, `id+flip`, `id+sqrt+l2`, `id+flip+sqrt+l2`,
    /// ...): the steps in the order they apply.
    pub fn feature_space(&self, model_id: &str) -> String {
        let mut id = model_id.to_string();
        if self.flip {
            id.push_str("+flip");
        }
        if self.sqrt {
            id.push_str("+sqrt");
        }
        if self.l2 {
            id.push_str("+l2");
        }
        id
    }

    /// Applies the normalisation steps to an (already flip-averaged) feature vector.
    pub fn normalise(&self, v: &mut [f32]) {
        if self.sqrt {
            signed_sqrt(v);
        }
        if self.l2 {
            l2_normalise(v);
        }
    }

    /// Splits a feature-space id back into the model id and the recipe; `None` for an unknown
    /// `+` suffix.
    pub fn parse(feature_space: &str) -> Option<(&str, Recipe)> {
        let mut parts = feature_space.split('+');
        let model = parts.next()?;
        let mut recipe = Recipe::default();
        for p in parts {
            match p {
                "flip" => recipe.flip = true,
                "sqrt" => recipe.sqrt = true,
                "l2" => recipe.l2 = true,
                _ => return None,
            }
        }
        Some((model, recipe))
    }
}

/// One image to embed: the encoded bytes and, optionally, the region of the object in it.
#[derive(Debug, Clone, Copy)]
pub struct EmbedInput<'a> {
    /// Encoded image.
    pub data: &'a [u8],
    /// Its encoding.
    pub encoding: ImageEncoding,
    /// The object's region; `None` for the whole image.
    pub roi: Option<Roi>,
}

impl<'a> EmbedInput<'a> {
    /// The whole of an encoded image.
    pub fn whole(data: &'a [u8], encoding: ImageEncoding) -> Self {
        EmbedInput {
            data,
            encoding,
            roi: None,
        }
    }
}

/// Replaces every component `x` of `v` by `sign(x) * sqrt(|x|)` (power normalisation).
pub fn signed_sqrt(v: &mut [f32]) {
    for x in v {
        *x = x.signum() * x.abs().sqrt();
    }
}

/// Scales `v` to unit Euclidean length (left as is when it is all zeros).
pub fn l2_normalise(v: &mut [f32]) {
    let norm = v
        .iter()
        .map(|x| f64::from(*x) * f64::from(*x))
        .sum::<f64>()
        .sqrt();
    if norm > 0.0 {
        for x in v {
            *x = (f64::from(*x) / norm) as f32;
        }
    }
}

/// The mean of the network's outputs for the copies of one image, added in order.
pub fn average_copies(rows: &[Vec<f32>], dim: usize) -> Vec<f32> {
    let mut v = vec![0.0f32; dim];
    let copies = rows.len().max(1) as f32;
    for row in rows {
        for (a, b) in v.iter_mut().zip(row) {
            *a += b / copies;
        }
    }
    v
}

/// Why the process's environment could not be created (kept: ONNX Runtime is set up once).
#[derive(Debug, Clone)]
enum EnvFailure {
    Load(PathBuf, Arc<ort::LoadDynamicError>),
    Build(Arc<ort::Error>),
}

static ORT_ENV: OnceLock<Result<Environment, EnvFailure>> = OnceLock::new();

/// The process's ONNX Runtime environment (ONNX Runtime allows one per process; every worker of
/// a process shares it). The library path of the first call wins.
pub fn ort_environment(library: &Path) -> Result<Environment, EmbedError> {
    ORT_ENV
        .get_or_init(|| {
            ort::init_from(library)
                .map_err(|e| EnvFailure::Load(library.to_path_buf(), Arc::new(e)))?
                .with_name("urs")
                .build()
                .map_err(|e| EnvFailure::Build(Arc::new(e)))
        })
        .clone()
        .map_err(|failure| match failure {
            EnvFailure::Load(library, source) => EmbedError::OrtLoad { library, source },
            EnvFailure::Build(source) => EmbedError::OrtEnvironment { source },
        })
}

/// A loaded model ready to embed images.
pub struct Embedder {
    model: ResolvedModel,
    session: Session,
    pre: Preprocessor,
    recipe: Recipe,
}

impl std::fmt::Debug for Embedder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Embedder")
            .field("model", &self.model.spec.id)
            .finish()
    }
}

impl Embedder {
    /// Loads a model with `threads` intra-op threads, on the CPU.
    pub fn new(
        env: &Environment,
        model: ResolvedModel,
        threads: usize,
    ) -> Result<Self, EmbedError> {
        Self::on_device(env, model, threads, Device::Cpu)
    }

    /// Loads a model with `threads` intra-op threads on `device`. [`Device::Cuda`] registers
    /// ONNX Runtime's CUDA execution provider and fails (never falls back to the CPU) when the
    /// loaded ONNX Runtime has none ([`EmbedError::DeviceUnavailable`]) or it cannot start
    /// ([`EmbedError::DeviceFailed`]).
    pub fn on_device(
        env: &Environment,
        model: ResolvedModel,
        threads: usize,
        device: Device,
    ) -> Result<Self, EmbedError> {
        let mut builder = Session::builder(env)
            .map_err(EmbedError::SessionOptions)?
            .with_intra_threads(threads.max(1))
            .map_err(|e| EmbedError::SessionOptions(e.into()))?
            .with_inter_threads(1)
            .map_err(|e| EmbedError::SessionOptions(e.into()))?;
        if device == Device::Cuda {
            use ort::ep::ExecutionProvider;
            let cuda = ort::ep::CUDA::default();
            let compiled_in = ort::ep::CUDA::is_available().unwrap_or(false);
            if !compiled_in {
                return Err(EmbedError::DeviceUnavailable {
                    device,
                    reason: "the ONNX Runtime library loaded has no CUDA execution provider \
                             (it is the CPU build; install the GPU one with URS_GPU=1 \
                             tools/setup.sh and pass --ort-lib or ORT_DYLIB_PATH, or let the \
                             worker find it under .venv-gpu)"
                        .into(),
                });
            }
            cuda.register(&mut builder)
                .map_err(|source| EmbedError::DeviceFailed {
                    device,
                    provider: "CUDAExecutionProvider",
                    source,
                })?;
        }
        let session = builder
            .commit_from_file(&model.onnx_path)
            .map_err(|source| EmbedError::ModelLoad {
                path: model.onnx_path.clone(),
                source,
            })?;
        let pre = Preprocessor::new(&model.spec);
        Ok(Self {
            model,
            session,
            pre,
            recipe: Recipe::default(),
        })
    }

    /// The same embedder with another recipe.
    pub fn with_recipe(mut self, recipe: Recipe) -> Self {
        self.recipe = recipe;
        self
    }

    /// The recipe in use.
    pub fn recipe(&self) -> Recipe {
        self.recipe
    }

    /// The id of the feature space: the model id with the recipe (see [`Recipe::feature_space`]).
    pub fn feature_space(&self) -> String {
        self.recipe.feature_space(&self.model.spec.id)
    }

    /// The model in use.
    pub fn model(&self) -> &ResolvedModel {
        &self.model
    }

    /// Runs the network on already-preprocessed NCHW input of `n` images.
    pub fn run_preprocessed(
        &mut self,
        input: Vec<f32>,
        n: usize,
    ) -> Result<Vec<Vec<f32>>, EmbedError> {
        let s = self.model.spec.input_size as usize;
        let dim = self.model.spec.feature_dim;
        let array =
            ndarray::Array4::from_shape_vec((n, 3, s, s), input).map_err(EmbedError::InputShape)?;
        let tensor = TensorRef::from_array_view(&array).map_err(EmbedError::InputTensor)?;
        let outputs = self
            .session
            .run(ort::inputs![self.model.spec.input_name.as_str() => tensor])
            .map_err(EmbedError::Inference)?;
        let output = outputs
            .get(self.model.spec.output_name.as_str())
            .ok_or_else(|| EmbedError::NoOutput(self.model.spec.output_name.clone()))?;
        let (shape, data) = output
            .try_extract_tensor::<f32>()
            .map_err(EmbedError::Output)?;
        if data.len() != n * dim {
            return Err(EmbedError::OutputShape {
                shape: format!("{shape:?}"),
                n,
                dim,
            });
        }
        Ok(data.chunks_exact(dim).map(<[f32]>::to_vec).collect())
    }

    /// Embeds a batch of encoded images (each cropped to its region, then mirrored and averaged
    /// and normalised as the recipe says). An image that cannot be decoded gets its own error and
    /// does not spoil the others.
    pub fn embed(&mut self, images: &[EmbedInput<'_>]) -> Vec<Result<Vec<f32>, EmbedError>> {
        let copies = if self.recipe.flip { 2 } else { 1 };
        let mut input = Vec::with_capacity(images.len() * copies * self.pre.input_len());
        let mut results: Vec<Option<Result<Vec<f32>, EmbedError>>> = Vec::new();
        let mut good = 0;
        for img in images {
            match self.push(img, &mut input) {
                Ok(()) => {
                    good += 1;
                    results.push(None);
                }
                Err(e) => results.push(Some(Err(e))),
            }
        }
        let dim = self.model.spec.feature_dim;
        let mut features = if good == 0 {
            Vec::new().into_iter()
        } else {
            match self.run_preprocessed(input, good * copies) {
                Ok(rows) => {
                    let mut out = Vec::with_capacity(good);
                    for group in rows.chunks_exact(copies) {
                        let mut v = average_copies(group, dim);
                        self.recipe.normalise(&mut v);
                        out.push(v);
                    }
                    out.into_iter()
                }
                Err(e) => {
                    let e = Arc::new(e);
                    return results
                        .into_iter()
                        .map(|r| r.unwrap_or_else(|| Err(EmbedError::Batch(e.clone()))))
                        .collect();
                }
            }
        };
        results
            .into_iter()
            .map(|r| match r {
                Some(err) => err,
                None => features.next().ok_or(EmbedError::MissingRow),
            })
            .collect()
    }

    /// Appends the network input of one image (its mirror image first when flipping).
    fn push(&mut self, img: &EmbedInput<'_>, input: &mut Vec<f32>) -> Result<(), EmbedError> {
        let (w, h, rgb) = decode_pixels(img.data, img.encoding)?;
        let (w, h, rgb) = match img.roi {
            Some(r) => {
                if !r.fits(w, h) {
                    return Err(EmbedError::RegionOutside {
                        roi: r,
                        width: w,
                        height: h,
                    });
                }
                urs_vision::crop_rgb(w, h, &rgb, r)
            }
            None => (w, h, rgb),
        };
        let start = input.len();
        let pushed = if self.recipe.flip {
            let mirrored = flip_horizontal(w, &rgb);
            self.pre
                .push_rgb(w, h, mirrored, input)
                .and_then(|()| self.pre.push_rgb(w, h, rgb, input))
        } else {
            self.pre.push_rgb(w, h, rgb, input)
        };
        if pushed.is_err() {
            input.truncate(start);
        }
        pushed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feature_space_ids_round_trip() {
        for flip in [false, true] {
            for sqrt in [false, true] {
                for l2 in [false, true] {
                    let r = Recipe { flip, sqrt, l2 };
                    let id = r.feature_space("efficientnet_lite2");
                    assert_eq!(Recipe::parse(&id), Some(("efficientnet_lite2", r)));
                }
            }
        }
        assert_eq!(
            Recipe::DEFAULT.feature_space("m"),
            "m+flip+sqrt+l2".to_string()
        );
        // Recordings made before power normalisation keep their meaning.
        assert_eq!(
            Recipe::parse("m+flip+l2"),
            Some((
                "m",
                Recipe {
                    flip: true,
                    sqrt: false,
                    l2: true
                }
            ))
        );
        assert_eq!(Recipe::parse("m+sharpen"), None);
    }

    #[test]
    fn averaging_and_normalising() {
        let v = average_copies(&[vec![1.0, 2.0], vec![3.0, 6.0]], 2);
        assert_eq!(v, vec![2.0, 4.0]);
        let mut w = vec![3.0f32, 4.0];
        l2_normalise(&mut w);
        assert!((w[0] - 0.6).abs() < 1e-7 && (w[1] - 0.8).abs() < 1e-7);
        let mut zero = vec![0.0f32; 3];
        l2_normalise(&mut zero);
        assert_eq!(zero, vec![0.0; 3]);
        let mut p = vec![4.0f32, -9.0, 0.0, 0.25];
        signed_sqrt(&mut p);
        assert_eq!(p, vec![2.0, -3.0, 0.0, 0.5]);
        let mut q = vec![9.0f32, 16.0];
        Recipe::DEFAULT.normalise(&mut q);
        assert!((q[0] - 0.6).abs() < 1e-7 && (q[1] - 0.8).abs() < 1e-7);
    }
}
