//! Feature extraction through the pipeline's own decode, preprocessing and ONNX model, cached on
//! disk.
//!
//! A cache file is keyed by the model's sha256, the preprocessing variant and the sha256 of every
//! image's bytes in order, so a changed model, option or image can never be served stale features.

use std::io::Write;
use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use urs_embed::{
    flip_horizontal, ort_environment, Crop, EmbedError, Embedder, Preprocessor, ResolvedModel,
};
use urs_vision::ViewImage;

use crate::EvalError;

/// Images per network run.
const BATCH: usize = 8;

/// How an image becomes a feature vector, beyond the model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FeatureOptions {
    /// Region fed to the network.
    pub crop: Crop,
    /// Test-time augmentation: average the features of the image and its mirror image.
    pub flip: bool,
    /// Brightness factor on RGB before anything else (`round(v * f)` clamped to 0..255).
    pub brightness: f32,
    /// Crop each image to its object as camera-edge locates it (`urs_vision::locate`), a
    /// square grown by 15 %, before `crop` applies to what is left.
    #[serde(default)]
    pub locate: Option<LocateWith>,
}

/// What the localisation of `--locate` compares each image with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LocateWith {
    /// The per-pixel median of all the images of a condition (a fixed camera over one table,
    /// objects in different places).
    Median,
    /// The border of each image.
    Border,
}

impl Default for FeatureOptions {
    fn default() -> Self {
        FeatureOptions {
            crop: Crop::Whole,
            flip: false,
            brightness: 1.0,
            locate: None,
        }
    }
}

impl FeatureOptions {
    /// Short stable name of the variant, part of the cache key and file name.
    pub fn variant(&self) -> String {
        let mut v = format!(
            "crop-{}_flip-{}_bright-{:.3}",
            self.crop.as_str(),
            u8::from(self.flip),
            self.brightness
        );
        match self.locate {
            Some(LocateWith::Median) => v.push_str("_located"),
            Some(LocateWith::Border) => v.push_str("_located-border"),
            None => {}
        }
        v
    }
}

/// The square object box (left, top, side, side) of each image: camera-edge's localisation against
/// the median of all the images (or each image's border where sizes differ); the whole image when
/// nothing plausible is found.
fn located_boxes(
    images: &[&ViewImage],
    brightness: f32,
    with: LocateWith,
) -> Result<Vec<urs_protocol::Roi>, EvalError> {
    use urs_vision::{Background, LocateParams, RoiExt};
    let decoded: Vec<image::RgbImage> = images
        .par_iter()
        .map(|img| {
            let (w, h, mut rgb) = decode(img)?;
            apply_brightness(&mut rgb, brightness);
            image::RgbImage::from_raw(w, h, rgb)
                .ok_or_else(|| EvalError::Dataset("bad decoded buffer".into()))
        })
        .collect::<Result<_, EvalError>>()?;
    let refs: Vec<&image::RgbImage> = decoded.iter().collect();
    let median = match with {
        LocateWith::Median => urs_vision::median_background(&refs).ok(),
        LocateWith::Border => None,
    };
    let params = LocateParams::default();
    Ok(decoded
        .par_iter()
        .map(|img| {
            let (w, h) = img.dimensions();
            let background = match &median {
                Some(m) => Background::Reference(m),
                None => Background::Border,
            };
            urs_vision::object_region(img, background, &params)
                .unwrap_or_else(|| urs_protocol::Roi::whole(w, h))
        })
        .collect())
}

/// An image's RGB8 pixels (`urs_vision::decode_rgb`) as width, height and bytes.
fn decode(img: &ViewImage) -> Result<(u32, u32, Vec<u8>), EvalError> {
    let rgb = urs_vision::decode_rgb(&img.data, img.encoding).map_err(EmbedError::from)?;
    let (w, h) = rgb.dimensions();
    Ok((w, h, rgb.into_raw()))
}

/// Multiplies every RGB byte by `factor`, rounding and clamping to 0..255.
pub fn apply_brightness(rgb: &mut [u8], factor: f32) {
    if factor == 1.0 {
        return;
    }
    for v in rgb {
        *v = (f32::from(*v) * factor).round().clamp(0.0, 255.0) as u8;
    }
}

/// The model, its runtime and the cache.
pub struct Extractor {
    embedder: Embedder,
    cache_dir: PathBuf,
}

impl Extractor {
    /// Loads the model on ONNX Runtime with `threads` intra-op threads.
    pub fn new(
        model: ResolvedModel,
        ort_lib: &Path,
        threads: usize,
        cache_dir: PathBuf,
    ) -> Result<Self, EvalError> {
        let env = ort_environment(ort_lib)?;
        let embedder = Embedder::new(&env, model, threads)?;
        Ok(Extractor {
            embedder,
            cache_dir,
        })
    }

    /// The model in use.
    pub fn model(&self) -> &ResolvedModel {
        self.embedder.model()
    }

    /// Features of `images` (one vector each, in order), from the cache when present.
    pub fn features(
        &mut self,
        images: &[&ViewImage],
        opts: &FeatureOptions,
        what: &str,
    ) -> Result<Vec<Vec<f32>>, EvalError> {
        let spec = self.embedder.model().spec.clone();
        let dim = spec.feature_dim;
        let mut hasher = Sha256::new();
        hasher.update(spec.sha256.as_bytes());
        hasher.update(opts.variant().as_bytes());
        for img in images {
            hasher.update(Sha256::digest(&img.data));
        }
        let key = hex::encode(hasher.finalize());
        let path =
            self.cache_dir
                .join(format!("{}-{}-{}.f32", spec.id, opts.variant(), &key[..16]));
        if let Ok(bytes) = std::fs::read(&path) {
            if bytes.len() == images.len() * dim * 4 {
                let values: Vec<f32> = bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                return Ok(values.chunks_exact(dim).map(<[f32]>::to_vec).collect());
            }
        }

        let bar = ProgressBar::new(images.len() as u64);
        bar.set_style(
            ProgressStyle::with_template("{msg:>28} [{bar:30}] {pos}/{len} images, eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_message(format!("{what} {}", opts.variant()));
        let copies = if opts.flip { 2 } else { 1 };
        let boxes = match opts.locate {
            Some(with) => Some(
                located_boxes(images, opts.brightness, with)
                    .map_err(|e| EvalError::Dataset(format!("{what}: {e}")))?,
            ),
            None => None,
        };
        let mut out = Vec::with_capacity(images.len());
        for (b, batch) in images.chunks(BATCH).enumerate() {
            let inputs: Vec<Vec<f32>> = batch
                .par_iter()
                .enumerate()
                .map(|(i, img)| {
                    let (w, h, mut rgb) = decode(img)?;
                    apply_brightness(&mut rgb, opts.brightness);
                    let (w, h, rgb) = match &boxes {
                        Some(boxes) => urs_vision::crop_rgb(w, h, &rgb, boxes[b * BATCH + i]),
                        None => (w, h, rgb),
                    };
                    let mut pre = Preprocessor::with_crop(&spec, opts.crop);
                    let mut input = Vec::with_capacity(copies * pre.input_len());
                    if opts.flip {
                        let mirrored = flip_horizontal(w, &rgb);
                        pre.push_rgb(w, h, mirrored, &mut input)?;
                    }
                    pre.push_rgb(w, h, rgb, &mut input)?;
                    Ok(input)
                })
                .collect::<Result<_, EvalError>>()
                .map_err(|e| EvalError::Dataset(format!("{what}: {e}")))?;
            let input: Vec<f32> = inputs.concat();
            let rows = self
                .embedder
                .run_preprocessed(input, batch.len() * copies)?;
            for pair in rows.chunks_exact(copies) {
                let mut v = vec![0.0f32; dim];
                for row in pair {
                    for (a, b) in v.iter_mut().zip(row) {
                        *a += b / copies as f32;
                    }
                }
                out.push(v);
            }
            bar.inc(batch.len() as u64);
        }
        bar.finish_and_clear();

        std::fs::create_dir_all(&self.cache_dir).map_err(|source| EvalError::Io {
            path: self.cache_dir.clone(),
            source,
        })?;
        let tmp = path.with_extension("tmp");
        let mut file = std::fs::File::create(&tmp).map_err(|source| EvalError::Io {
            path: tmp.clone(),
            source,
        })?;
        let mut bytes = Vec::with_capacity(out.len() * dim * 4);
        for v in &out {
            for x in v {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        }
        file.write_all(&bytes)
            .and_then(|()| file.sync_all())
            .map_err(|source| EvalError::Io {
                path: tmp.clone(),
                source,
            })?;
        std::fs::rename(&tmp, &path).map_err(|source| EvalError::Io {
            path: path.clone(),
            source,
        })?;
        Ok(out)
    }
}
