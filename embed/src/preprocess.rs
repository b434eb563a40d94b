//! Image bytes to the model's input: decode, choose the region fed to the network ([`Crop`]; by
//! default the whole image squashed to SxS, as the reference features were made), normalise per
//! channel, lay out as CHW.

use fast_image_resize::images::Image;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use serde::{Deserialize, Serialize};
use urs_protocol::{ImageEncoding, Roi};
use urs_vision::RoiExt;

use crate::model::ModelSpec;
use crate::EmbedError;

/// Which part of the decoded image is resized to the network's square input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Crop {
    /// The whole image, squashed to SxS (aspect ratio not kept).
    #[default]
    Whole,
    /// The largest centred square.
    Centre,
    /// A square around the object, segmented against the background (see
    /// [`urs_vision::object_box`]).
    Object,
}

impl Crop {
    /// The lowercase name used by serde and the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Crop::Whole => "whole",
            Crop::Centre => "centre",
            Crop::Object => "object",
        }
    }

    /// Every crop, in the order the command line lists them.
    pub const ALL: [Crop; 3] = [Crop::Whole, Crop::Centre, Crop::Object];
}

impl std::fmt::Display for Crop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A crop name that is not one of [`Crop::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown crop {0:?} (expected whole, centre or object)")]
pub struct UnknownCrop(pub String);

impl std::str::FromStr for Crop {
    type Err = UnknownCrop;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Crop::ALL
            .into_iter()
            .find(|c| c.as_str() == s)
            .ok_or_else(|| UnknownCrop(s.to_string()))
    }
}

/// Turns decoded images into model input, reusing its resizer between calls.
pub struct Preprocessor {
    resizer: Resizer,
    size: u32,
    mean: [f32; 3],
    std: [f32; 3],
    crop: Crop,
}

impl Preprocessor {
    /// A preprocessor for a model, whole image. Catmull-Rom is the bicubic filter the reference
    /// features used.
    pub fn new(spec: &ModelSpec) -> Self {
        Self::with_crop(spec, Crop::Whole)
    }

    /// A preprocessor for a model that feeds it the region `crop` selects.
    pub fn with_crop(spec: &ModelSpec, crop: Crop) -> Self {
        Self {
            resizer: Resizer::new(),
            size: spec.input_size,
            mean: spec.mean,
            std: spec.std,
            crop,
        }
    }

    /// The crop in use.
    pub fn crop(&self) -> Crop {
        self.crop
    }

    /// Floats per image (3 x S x S).
    pub fn input_len(&self) -> usize {
        3 * (self.size as usize) * (self.size as usize)
    }

    /// Appends the CHW input of one encoded image to `out`.
    pub fn push(
        &mut self,
        data: &[u8],
        encoding: ImageEncoding,
        out: &mut Vec<f32>,
    ) -> Result<(), EmbedError> {
        let (w, h, rgb) = decode_pixels(data, encoding)?;
        self.push_rgb(w, h, rgb, out)
    }

    /// Appends the CHW input of one decoded RGB8 image (`w * h * 3` bytes) to `out`.
    pub fn push_rgb(
        &mut self,
        w: u32,
        h: u32,
        rgb: Vec<u8>,
        out: &mut Vec<f32>,
    ) -> Result<(), EmbedError> {
        let region = match self.crop {
            Crop::Whole => Roi::whole(w, h),
            Crop::Centre => {
                let side = w.min(h);
                Roi {
                    x: (w - side) / 2,
                    y: (h - side) / 2,
                    width: side,
                    height: side,
                }
            }
            Crop::Object => urs_vision::object_box(w, h, &rgb),
        };
        let src = Image::from_vec_u8(w, h, rgb, PixelType::U8x3).map_err(EmbedError::Buffer)?;
        let mut dst = Image::new(self.size, self.size, PixelType::U8x3);
        let options = ResizeOptions::new()
            .resize_alg(ResizeAlg::Convolution(FilterType::CatmullRom))
            .crop(
                f64::from(region.x),
                f64::from(region.y),
                f64::from(region.width),
                f64::from(region.height),
            );
        self.resizer
            .resize(&src, &mut dst, &options)
            .map_err(EmbedError::Resize)?;
        let pixels = dst.buffer();
        let plane = (self.size as usize) * (self.size as usize);
        let start = out.len();
        out.resize(start + 3 * plane, 0.0);
        let chw = &mut out[start..];
        for (i, px) in pixels.chunks_exact(3).enumerate() {
            for c in 0..3 {
                chw[c * plane + i] = (px[c] as f32 - self.mean[c]) / self.std[c];
            }
        }
        Ok(())
    }
}

/// An encoded image through `urs-vision`'s decoder (its size limits; truncated JPEGs refused) as
/// the preprocessing takes it: width, height and the `w * h * 3` bytes.
pub(crate) fn decode_pixels(
    data: &[u8],
    encoding: ImageEncoding,
) -> Result<(u32, u32, Vec<u8>), EmbedError> {
    let img = urs_vision::decode_rgb(data, encoding)?;
    let (w, h) = img.dimensions();
    Ok((w, h, img.into_raw()))
}

/// Mirrors an RGB8 image left to right.
pub fn flip_horizontal(w: u32, rgb: &[u8]) -> Vec<u8> {
    let row = w as usize * 3;
    let mut out = Vec::with_capacity(rgb.len());
    for line in rgb.chunks_exact(row.max(1)) {
        for px in line.chunks_exact(3).rev() {
            out.extend_from_slice(px);
        }
    }
    out
}
