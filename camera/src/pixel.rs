//! Pixel conversion to RGB in pure Rust (Mono8, Mono16, RGB8, the four 8-bit Bayer patterns,
//! YUYV) and JPEG encoding and decoding.
//!
//! Buffers are tightly packed (no row padding): a buffer whose length is not exactly what its
//! format and size need is refused, never read past.

use std::fmt;
use std::str::FromStr;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::CameraError;

/// Pixel formats (GenICam PFNC names, which the settings file uses).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum PixelFormat {
    /// The camera's best format this build converts: RGB8, then a Bayer pattern, then Mono8,
    /// then Mono16, in the order the camera offers them.
    #[default]
    Auto,
    /// 8-bit grey.
    Mono8,
    /// 16-bit grey, little-endian (the high byte is kept).
    Mono16,
    /// 8-bit RGB, packed.
    #[serde(rename = "RGB8")]
    Rgb8,
    /// 8-bit Bayer, R G / G B.
    #[serde(rename = "BayerRG8")]
    BayerRg8,
    /// 8-bit Bayer, G R / B G.
    #[serde(rename = "BayerGR8")]
    BayerGr8,
    /// 8-bit Bayer, G B / R G.
    #[serde(rename = "BayerGB8")]
    BayerGb8,
    /// 8-bit Bayer, B G / G R.
    #[serde(rename = "BayerBG8")]
    BayerBg8,
}

impl PixelFormat {
    /// Every concrete format, in the preference order of [`PixelFormat::Auto`].
    pub const CONCRETE: [PixelFormat; 7] = [
        PixelFormat::Rgb8,
        PixelFormat::BayerRg8,
        PixelFormat::BayerGr8,
        PixelFormat::BayerGb8,
        PixelFormat::BayerBg8,
        PixelFormat::Mono8,
        PixelFormat::Mono16,
    ];

    /// The GenICam name (`Mono8`, `RGB8`, `BayerRG8`, ...; `Auto`).
    pub fn genicam_name(self) -> &'static str {
        match self {
            Self::Auto => "Auto",
            Self::Mono8 => "Mono8",
            Self::Mono16 => "Mono16",
            Self::Rgb8 => "RGB8",
            Self::BayerRg8 => "BayerRG8",
            Self::BayerGr8 => "BayerGR8",
            Self::BayerGb8 => "BayerGB8",
            Self::BayerBg8 => "BayerBG8",
        }
    }

    /// Bytes per pixel (0 for `Auto`).
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Auto => 0,
            Self::Mono8 | Self::BayerRg8 | Self::BayerGr8 | Self::BayerGb8 | Self::BayerBg8 => 1,
            Self::Mono16 => 2,
            Self::Rgb8 => 3,
        }
    }

    /// The Bayer pattern, for the Bayer formats.
    fn bayer(self) -> Option<Bayer> {
        match self {
            Self::BayerRg8 => Some(Bayer::Rg),
            Self::BayerGr8 => Some(Bayer::Gr),
            Self::BayerGb8 => Some(Bayer::Gb),
            Self::BayerBg8 => Some(Bayer::Bg),
            _ => None,
        }
    }
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.genicam_name())
    }
}

impl FromStr for PixelFormat {
    type Err = CameraError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [PixelFormat::Auto]
            .into_iter()
            .chain(PixelFormat::CONCRETE)
            .find(|f| f.genicam_name().eq_ignore_ascii_case(s))
            .ok_or_else(|| CameraError::UnsupportedFormat(s.to_string()))
    }
}

/// The colour of the top-left 2x2 cell of a Bayer mosaic, row by row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Bayer {
    Rg,
    Gr,
    Gb,
    Bg,
}

impl Bayer {
    /// The channel (0 R, 1 G, 2 B) sensed at pixel (x, y).
    fn channel(self, x: usize, y: usize) -> usize {
        // The 2x2 cell, indexed by (y & 1) * 2 + (x & 1).
        let cell: [usize; 4] = match self {
            Bayer::Rg => [0, 1, 1, 2],
            Bayer::Gr => [1, 0, 2, 1],
            Bayer::Gb => [1, 2, 0, 1],
            Bayer::Bg => [2, 1, 1, 0],
        };
        cell[(y & 1) * 2 + (x & 1)]
    }
}

fn check_len(
    format: &str,
    width: u32,
    height: u32,
    expected: usize,
    data: &[u8],
) -> Result<(), CameraError> {
    if data.len() == expected {
        Ok(())
    } else {
        Err(CameraError::BufferLength {
            format: format.to_string(),
            width,
            height,
            expected,
            actual: data.len(),
        })
    }
}

fn pixel_count(width: u32, height: u32) -> Result<usize, CameraError> {
    (width as usize)
        .checked_mul(height as usize)
        .ok_or_else(|| CameraError::Capture(format!("image of {width}x{height} is too large")))
}

fn rgb_image(width: u32, height: u32, data: Vec<u8>) -> Result<RgbImage, CameraError> {
    RgbImage::from_raw(width, height, data)
        .ok_or_else(|| CameraError::Capture(format!("cannot build a {width}x{height} RGB image")))
}

/// Converts a packed buffer of `format` to RGB. `Auto` is refused (it is not a buffer format).
pub fn to_rgb(
    format: PixelFormat,
    width: u32,
    height: u32,
    data: &[u8],
) -> Result<RgbImage, CameraError> {
    if format == PixelFormat::Auto {
        return Err(CameraError::UnsupportedFormat("Auto".into()));
    }
    let expected = pixel_count(width, height)?
        .checked_mul(format.bytes_per_pixel())
        .ok_or_else(|| CameraError::Capture(format!("image of {width}x{height} is too large")))?;
    check_len(format.genicam_name(), width, height, expected, data)?;
    let out = match format {
        PixelFormat::Auto => return Err(CameraError::UnsupportedFormat("Auto".into())),
        PixelFormat::Rgb8 => data.to_vec(),
        PixelFormat::Mono8 => data.iter().flat_map(|&v| [v, v, v]).collect(),
        PixelFormat::Mono16 => data
            .chunks_exact(2)
            .flat_map(|p| {
                let v = (u16::from_le_bytes([p[0], p[1]]) >> 8) as u8;
                [v, v, v]
            })
            .collect(),
        PixelFormat::BayerRg8
        | PixelFormat::BayerGr8
        | PixelFormat::BayerGb8
        | PixelFormat::BayerBg8 => match format.bayer() {
            Some(pattern) => demosaic(pattern, width as usize, height as usize, data),
            None => return Err(CameraError::UnsupportedFormat(format.to_string())),
        },
    };
    rgb_image(width, height, out)
}

/// Bilinear demosaic: a channel a pixel does not sense is the mean of the pixels of that
/// channel in its 3x3 neighbourhood (inside the image, so borders and odd sizes need no
/// padding). A channel with no such neighbour (1-pixel-wide images) is 0.
fn demosaic(pattern: Bayer, w: usize, h: usize, data: &[u8]) -> Vec<u8> {
    let mut out = vec![0u8; w * h * 3];
    // Inside the frame every pixel has all 8 neighbours, and which channel each of the 9 cells
    // senses depends only on the pixel's parity: one table per parity instead of a lookup per
    // neighbour. Same sums and rounding as `demosaic_pixel`, so the same output.
    let mut tables = [[0usize; 9]; 4];
    let mut counts = [[0u32; 3]; 4];
    for (parity, (table, count)) in tables.iter_mut().zip(counts.iter_mut()).enumerate() {
        let (px, py) = (2 + (parity & 1), 2 + (parity >> 1));
        for (k, cell) in table.iter_mut().enumerate() {
            let c = pattern.channel(px + k % 3 - 1, py + k / 3 - 1);
            *cell = c;
            count[c] += 1;
        }
    }
    for y in 0..h {
        let interior_row = y > 0 && y + 1 < h;
        for x in 0..w {
            let o = (y * w + x) * 3;
            if !(interior_row && x > 0 && x + 1 < w) {
                demosaic_pixel(pattern, w, h, data, x, y, &mut out[o..o + 3]);
                continue;
            }
            let parity = (y & 1) * 2 + (x & 1);
            let (table, count) = (&tables[parity], &counts[parity]);
            let mut sum = [0u32; 3];
            let mut k = 0;
            for ny in y - 1..=y + 1 {
                let row = &data[ny * w + x - 1..ny * w + x + 2];
                for &v in row {
                    sum[table[k]] += u32::from(v);
                    k += 1;
                }
            }
            let own = table[4];
            for c in 0..3 {
                out[o + c] = if c == own {
                    data[y * w + x]
                } else {
                    (sum[c] + count[c] / 2).checked_div(count[c]).unwrap_or(0) as u8
                };
            }
        }
    }
    out
}

/// One pixel of [`demosaic`] from whatever neighbours it has (the frame's border).
fn demosaic_pixel(
    pattern: Bayer,
    w: usize,
    h: usize,
    data: &[u8],
    x: usize,
    y: usize,
    out: &mut [u8],
) {
    let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
    let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
    let own = pattern.channel(x, y);
    let mut sum = [0u32; 3];
    let mut count = [0u32; 3];
    for ny in y0..=y1 {
        let row = &data[ny * w..ny * w + w];
        for (nx, &v) in row.iter().enumerate().take(x1 + 1).skip(x0) {
            let c = pattern.channel(nx, ny);
            sum[c] += u32::from(v);
            count[c] += 1;
        }
    }
    for (c, o) in out.iter_mut().enumerate() {
        *o = if c == own {
            data[y * w + x]
        } else {
            (sum[c] + count[c] / 2).checked_div(count[c]).unwrap_or(0) as u8
        };
    }
}

/// Converts packed YUYV 4:2:2 (V4L2 `YUYV`: Y0 U Y1 V per two pixels; an odd width has a last
/// half-used pair) to RGB, BT.601 limited range.
pub fn yuyv_to_rgb(width: u32, height: u32, data: &[u8]) -> Result<RgbImage, CameraError> {
    let pairs = (width as usize).div_ceil(2);
    let expected = pairs
        .checked_mul(4)
        .and_then(|row| row.checked_mul(height as usize))
        .ok_or_else(|| CameraError::Capture(format!("image of {width}x{height} is too large")))?;
    check_len("YUYV", width, height, expected, data)?;
    let w = width as usize;
    let mut out = Vec::with_capacity(pixel_count(width, height)? * 3);
    for row in data.chunks_exact(pairs * 4) {
        for (i, q) in row.chunks_exact(4).enumerate() {
            let (u, v) = (q[1], q[3]);
            out.extend_from_slice(&yuv_to_rgb(q[0], u, v));
            if i * 2 + 1 < w {
                out.extend_from_slice(&yuv_to_rgb(q[2], u, v));
            }
        }
    }
    rgb_image(width, height, out)
}

/// One BT.601 limited-range YCbCr pixel to RGB (integer arithmetic, as libv4l does).
fn yuv_to_rgb(y: u8, u: u8, v: u8) -> [u8; 3] {
    let c = i32::from(y) - 16;
    let d = i32::from(u) - 128;
    let e = i32::from(v) - 128;
    let clamp = |x: i32| ((x + 128) >> 8).clamp(0, 255) as u8;
    [
        clamp(298 * c + 409 * e),
        clamp(298 * c - 100 * d - 208 * e),
        clamp(298 * c + 516 * d),
    ]
}

/// Encodes RGB as a baseline JPEG at `quality` (clamped to 1-100).
pub fn encode_jpeg(img: &RgbImage, quality: u8) -> Result<Vec<u8>, CameraError> {
    let (w, h) = img.dimensions();
    let (Ok(w16), Ok(h16)) = (u16::try_from(w), u16::try_from(h)) else {
        return Err(CameraError::Jpeg(format!(
            "{w}x{h} is larger than JPEG's 65535 pixels per side"
        )));
    };
    // jpeg-encoder (SIMD with runtime CPU detection): 4:2:0 below quality 90, 4:4:4 from 90.
    let mut out = Vec::with_capacity(img.as_raw().len() / 8);
    jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100))
        .encode(img.as_raw(), w16, h16, jpeg_encoder::ColorType::Rgb)
        .map_err(CameraError::JpegEncode)?;
    Ok(out)
}

/// Decodes a JPEG to RGB ([`urs_vision::decode_rgb`]).
pub fn decode_jpeg(bytes: &[u8]) -> Result<RgbImage, CameraError> {
    Ok(urs_vision::decode_rgb(
        bytes,
        urs_protocol::ImageEncoding::Jpeg,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interior_fast_path_equals_the_per_pixel_rule() {
        let (w, h) = (37usize, 23usize);
        let data: Vec<u8> = (0..w * h).map(|i| ((i * 7919 + 13) % 251) as u8).collect();
        for pattern in [Bayer::Rg, Bayer::Gr, Bayer::Gb, Bayer::Bg] {
            let fast = demosaic(pattern, w, h, &data);
            let mut slow = vec![0u8; w * h * 3];
            for y in 0..h {
                for x in 0..w {
                    let o = (y * w + x) * 3;
                    demosaic_pixel(pattern, w, h, &data, x, y, &mut slow[o..o + 3]);
                }
            }
            assert_eq!(fast, slow, "{pattern:?}");
        }
    }

    /// Samples an RGB image through a Bayer mosaic (what the sensor sees).
    fn mosaic(img: &RgbImage, pattern: Bayer) -> Vec<u8> {
        let (w, h) = img.dimensions();
        let mut out = Vec::new();
        for y in 0..h {
            for x in 0..w {
                out.push(img.get_pixel(x, y)[pattern.channel(x as usize, y as usize)]);
            }
        }
        out
    }

    const BAYERS: [PixelFormat; 4] = [
        PixelFormat::BayerRg8,
        PixelFormat::BayerGr8,
        PixelFormat::BayerGb8,
        PixelFormat::BayerBg8,
    ];

    #[test]
    fn bayer_of_flat_colours_recovers_them_exactly_including_borders_and_odd_sizes() {
        for format in BAYERS {
            let pattern = format.bayer().unwrap();
            for (w, h) in [(8, 6), (7, 5), (2, 2), (3, 1), (17, 9)] {
                // Four flat quadrants of different colours: away from the lines between them
                // (more than one pixel) the demosaic must give each colour back exactly.
                let colours = [[200u8, 30, 90], [10, 250, 40], [120, 120, 5], [0, 60, 255]];
                let quadrant =
                    |x: u32, y: u32| usize::from(x >= w / 2) + 2 * usize::from(y >= h / 2);
                let img = RgbImage::from_fn(w, h, |x, y| image::Rgb(colours[quadrant(x, y)]));
                let raw = mosaic(&img, pattern);
                let rgb = to_rgb(format, w, h, &raw).unwrap();
                assert_eq!(rgb.dimensions(), (w, h));
                for (x, y, p) in rgb.enumerate_pixels() {
                    let near_edge = |v: u32, half: u32| v + 2 > half && v < half + 2;
                    if !near_edge(x, w / 2) && !near_edge(y, h / 2) {
                        assert_eq!(p.0, colours[quadrant(x, y)], "{format} {w}x{h} at {x},{y}");
                    }
                }
                if w >= 2 && h >= 2 {
                    let flat = RgbImage::from_pixel(w, h, image::Rgb([33, 144, 222]));
                    let back = to_rgb(format, w, h, &mosaic(&flat, pattern)).unwrap();
                    assert_eq!(back, flat, "{format} {w}x{h}");
                }
            }
        }
    }

    #[test]
    fn bayer_keeps_sensed_values_and_distinguishes_patterns() {
        let img = RgbImage::from_pixel(6, 4, image::Rgb([255, 0, 0]));
        let raw = mosaic(&img, Bayer::Rg);
        let right = to_rgb(PixelFormat::BayerRg8, 6, 4, &raw).unwrap();
        assert_eq!(right, img);
        // Read as the wrong pattern, red is not red.
        let wrong = to_rgb(PixelFormat::BayerBg8, 6, 4, &raw).unwrap();
        assert_ne!(wrong, img);
    }

    #[test]
    fn bayer_of_a_gradient_is_close() {
        let img = RgbImage::from_fn(32, 24, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 10) as u8, 100])
        });
        for format in BAYERS {
            let raw = mosaic(&img, format.bayer().unwrap());
            let rgb = to_rgb(format, 32, 24, &raw).unwrap();
            for (a, b) in rgb.pixels().zip(img.pixels()) {
                for c in 0..3 {
                    assert!((i32::from(a[c]) - i32::from(b[c])).abs() <= 10, "{format}");
                }
            }
        }
    }

    #[test]
    fn mono_and_rgb() {
        let m8 = to_rgb(PixelFormat::Mono8, 2, 1, &[7, 250]).unwrap();
        assert_eq!(m8.as_raw(), &vec![7, 7, 7, 250, 250, 250]);
        let m16 = to_rgb(PixelFormat::Mono16, 2, 1, &[0xff, 0x12, 0x00, 0xfe]).unwrap();
        assert_eq!(m16.as_raw(), &vec![0x12, 0x12, 0x12, 0xfe, 0xfe, 0xfe]);
        let rgb = to_rgb(PixelFormat::Rgb8, 1, 2, &[1, 2, 3, 4, 5, 6]).unwrap();
        assert_eq!(rgb.as_raw(), &vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(
            to_rgb(PixelFormat::Mono8, 0, 0, &[]).unwrap().dimensions(),
            (0, 0)
        );
    }

    #[test]
    fn wrong_buffer_length_is_an_error() {
        for format in PixelFormat::CONCRETE {
            let need = 5 * 3 * format.bytes_per_pixel();
            for len in [0, need - 1, need + 1] {
                let err = to_rgb(format, 5, 3, &vec![0; len]).unwrap_err();
                assert!(
                    matches!(err, CameraError::BufferLength { expected, actual, .. }
                    if expected == need && actual == len)
                );
            }
        }
        assert!(to_rgb(PixelFormat::Auto, 1, 1, &[0]).is_err());
        assert!(to_rgb(PixelFormat::Mono8, u32::MAX, u32::MAX, &[0]).is_err());
        assert!(yuyv_to_rgb(4, 2, &[0; 15]).is_err());
    }

    #[test]
    fn yuyv_converts_known_colours() {
        // Y U Y V: black (16, 128), white (235, 128); then a red pair (Y 81, U 90, V 240).
        let data = [16, 128, 235, 128, 81, 90, 81, 240];
        let rgb = yuyv_to_rgb(2, 2, &data).unwrap();
        assert_eq!(rgb.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(rgb.get_pixel(1, 0).0, [255, 255, 255]);
        let red = rgb.get_pixel(0, 1).0;
        assert!(red[0] >= 250 && red[1] <= 5 && red[2] <= 5, "{red:?}");
        // Odd width: 3 pixels in two pairs per row.
        let odd = yuyv_to_rgb(3, 1, &[16, 128, 16, 128, 235, 128, 0, 128]).unwrap();
        assert_eq!(odd.dimensions(), (3, 1));
        assert_eq!(odd.get_pixel(2, 0).0, [255, 255, 255]);
    }

    #[test]
    fn jpeg_round_trip_and_quality() {
        let img = RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, 128])
        });
        let hi = encode_jpeg(&img, 95).unwrap();
        let lo = encode_jpeg(&img, 20).unwrap();
        assert!(lo.len() < hi.len());
        let back = decode_jpeg(&hi).unwrap();
        assert_eq!(back.dimensions(), (64, 48));
        // (A truncated JPEG still decodes: the decoder fills the missing blocks.)
        assert!(decode_jpeg(b"not a jpeg").is_err());
    }

    #[test]
    fn names_parse() {
        for f in PixelFormat::CONCRETE {
            assert_eq!(f.genicam_name().parse::<PixelFormat>().unwrap(), f);
            let json = serde_json::to_string(&f).unwrap();
            assert_eq!(json, format!("\"{}\"", f.genicam_name()));
        }
        assert!("YUV422".parse::<PixelFormat>().is_err());
    }
}
