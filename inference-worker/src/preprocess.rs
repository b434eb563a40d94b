//! Image bytes to the model's input: decode, choose the region fed to the network ([`Crop`]; by
//! default the whole image squashed to SxS, as the reference features were made), normalise per
//! channel, lay out as CHW.

use fast_image_resize::images::Image;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::ImageFormat;
use serde::{Deserialize, Serialize};
use urs_protocol::{limits, ImageEncoding};

use crate::model::ModelSpec;
use crate::WorkerError;

/// Decodes an encoded image to RGB8, refusing images whose header declares absurd sizes before
/// any pixel buffer is allocated.
pub fn decode_rgb(
    data: &[u8],
    encoding: ImageEncoding,
) -> Result<(u32, u32, Vec<u8>), WorkerError> {
    // The JPEG decoder fills a truncated image with grey instead of failing; a frame cut short in
    // transit or on disk must be refused, not embedded.
    if encoding == ImageEncoding::Jpeg && !has_jpeg_end_marker(data) {
        return Err(WorkerError::Image(
            "cannot decode jpeg: truncated (no end-of-image marker)".into(),
        ));
    }
    let format = match encoding {
        ImageEncoding::Jpeg => ImageFormat::Jpeg,
        ImageEncoding::Png => ImageFormat::Png,
    };
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(data), format);
    let mut limits_cfg = image::Limits::default();
    limits_cfg.max_image_width = Some(limits::MAX_IMAGE_SIDE);
    limits_cfg.max_image_height = Some(limits::MAX_IMAGE_SIDE);
    limits_cfg.max_alloc = Some(512 * 1024 * 1024);
    reader.limits(limits_cfg);
    let img = reader
        .decode()
        .map_err(|e| WorkerError::Image(format!("cannot decode {}: {e}", encoding.as_str())))?;
    let rgb = img.into_rgb8();
    let (w, h) = rgb.dimensions();
    Ok((w, h, rgb.into_raw()))
}

/// Whether a JPEG ends with its EOI marker (FF D9), allowing the few padding bytes some cameras
/// append after it.
fn has_jpeg_end_marker(data: &[u8]) -> bool {
    let tail = &data[data.len().saturating_sub(64)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

/// Which part of the decoded image is resized to the network's square input.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Crop {
    /// The whole image, squashed to SxS (aspect ratio not kept).
    #[default]
    Whole,
    /// The largest centred square.
    Centre,
    /// A square around the object, segmented against the background (see [`object_box`]).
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
    ) -> Result<(), WorkerError> {
        let (w, h, rgb) = decode_rgb(data, encoding)?;
        self.push_rgb(w, h, rgb, out)
    }

    /// Appends the CHW input of one decoded RGB8 image (`w * h * 3` bytes) to `out`.
    pub fn push_rgb(
        &mut self,
        w: u32,
        h: u32,
        rgb: Vec<u8>,
        out: &mut Vec<f32>,
    ) -> Result<(), WorkerError> {
        let region = match self.crop {
            Crop::Whole => (0, 0, w, h),
            Crop::Centre => {
                let side = w.min(h);
                ((w - side) / 2, (h - side) / 2, side, side)
            }
            Crop::Object => object_box(w, h, &rgb),
        };
        let src = Image::from_vec_u8(w, h, rgb, PixelType::U8x3)
            .map_err(|e| WorkerError::Image(format!("bad decoded buffer: {e}")))?;
        let mut dst = Image::new(self.size, self.size, PixelType::U8x3);
        let options = ResizeOptions::new()
            .resize_alg(ResizeAlg::Convolution(FilterType::CatmullRom))
            .crop(
                f64::from(region.0),
                f64::from(region.1),
                f64::from(region.2),
                f64::from(region.3),
            );
        self.resizer
            .resize(&src, &mut dst, &options)
            .map_err(|e| WorkerError::Image(format!("resize failed: {e}")))?;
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

/// Square region `(left, top, width, height)` around the object in an RGB8 image.
///
/// The background is taken to be the per-channel median of a border strip (4 % of each side, where
/// a camera looking down on a table sees only table); a pixel is foreground when its summed absolute
/// difference to that colour exceeds 60 (out of 765). The box spans the 2nd to 98th percentile of the
/// foreground coordinates (so that specks and shadows at the edge do not stretch it), is grown by
/// 15 % on every side and made square around its centre, clamped to the image. With fewer than 0.2 %
/// foreground pixels nothing was found and the whole image is used.
pub fn object_box(w: u32, h: u32, rgb: &[u8]) -> (u32, u32, u32, u32) {
    let whole = (0, 0, w, h);
    let (wu, hu) = (w as usize, h as usize);
    if wu < 8 || hu < 8 || rgb.len() < wu * hu * 3 {
        return whole;
    }
    let px = |x: usize, y: usize| {
        let i = (y * wu + x) * 3;
        [rgb[i], rgb[i + 1], rgb[i + 2]]
    };
    let bx = (wu / 25).max(1);
    let by = (hu / 25).max(1);
    let mut border: [Vec<u8>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    for y in 0..hu {
        for x in 0..wu {
            if x < bx || x >= wu - bx || y < by || y >= hu - by {
                let p = px(x, y);
                for c in 0..3 {
                    border[c].push(p[c]);
                }
            }
        }
    }
    let mut bg = [0i32; 3];
    for c in 0..3 {
        border[c].sort_unstable();
        bg[c] = i32::from(border[c][border[c].len() / 2]);
    }
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for y in 0..hu {
        for x in 0..wu {
            let p = px(x, y);
            let diff: i32 = (0..3).map(|c| (i32::from(p[c]) - bg[c]).abs()).sum();
            if diff > 60 {
                xs.push(x);
                ys.push(y);
            }
        }
    }
    if xs.len() * 500 < wu * hu {
        return whole;
    }
    xs.sort_unstable();
    ys.sort_unstable();
    let pct = |v: &[usize], q: usize| v[(v.len() - 1) * q / 100];
    let (x0, x1) = (pct(&xs, 2) as f64, pct(&xs, 98) as f64 + 1.0);
    let (y0, y1) = (pct(&ys, 2) as f64, pct(&ys, 98) as f64 + 1.0);
    let side = ((x1 - x0).max(y1 - y0) * 1.3)
        .min(wu.min(hu) as f64)
        .max(8.0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let left = (cx - side / 2.0).clamp(0.0, wu as f64 - side);
    let top = (cy - side / 2.0).clamp(0.0, hu as f64 - side);
    (left as u32, top as u32, side as u32, side as u32)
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

/// The pixels of `region` (left, top, width, height) of an RGB8 image; the whole image when the
/// region is empty or starts outside it (a region reaching past the edge is cut there).
pub fn crop_rgb(w: u32, h: u32, rgb: &[u8], region: (u32, u32, u32, u32)) -> (u32, u32, Vec<u8>) {
    let (l, t, rw, rh) = region;
    let (rw, rh) = (rw.min(w.saturating_sub(l)), rh.min(h.saturating_sub(t)));
    if rw == 0 || rh == 0 || rgb.len() < (w as usize) * (h as usize) * 3 {
        return (w, h, rgb.to_vec());
    }
    let mut out = Vec::with_capacity((rw as usize) * (rh as usize) * 3);
    for y in t..t + rh {
        let start = ((y as usize) * (w as usize) + l as usize) * 3;
        out.extend_from_slice(&rgb[start..start + (rw as usize) * 3]);
    }
    (rw, rh, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn object_box_finds_a_square_on_a_table() {
        let (w, h) = (200u32, 100u32);
        let mut rgb = vec![200u8; (w * h * 3) as usize];
        // A dark 20x10 object at x 150..170, y 40..50.
        for y in 40..50 {
            for x in 150..170 {
                let i = ((y * w + x) * 3) as usize;
                rgb[i..i + 3].copy_from_slice(&[10, 20, 30]);
            }
        }
        let (l, t, bw, bh) = object_box(w, h, &rgb);
        assert_eq!(bw, bh);
        assert!(l <= 150 && l + bw >= 170, "{l} {bw}");
        assert!(t <= 40 && t + bh >= 50, "{t} {bh}");
        assert!(bw < 40, "{bw}");
        // Nothing on the table: the whole image.
        let empty = vec![200u8; (w * h * 3) as usize];
        assert_eq!(object_box(w, h, &empty), (0, 0, w, h));
    }
}
