//! Encoded image bytes to pixels: the one mapping of [`ImageEncoding`] to the `image` crate's
//! formats, and the one decoder every component uses, with the protocol's size limits.

use image::{ImageFormat, RgbImage};
use urs_protocol::{limits, ImageEncoding};

/// Most bytes a decoder may allocate for one image (a 16384² RGBA image and its scratch).
pub const MAX_DECODE_ALLOC: u64 = 512 * 1024 * 1024;

/// Most pixels (width × height, from the header) an image may declare to be decoded: 25
/// megapixels, about 75 MB of RGB8, more than a 20 MP industrial camera's 5472×3648. A small file
/// that declares more (a PNG of 195 KB that inflates to 8192×8192, 67 Mpx) is refused from its
/// header, before any pixel buffer is allocated.
pub const MAX_DECODE_PIXELS: u64 = 25_000_000;

/// Why encoded bytes give no image.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// A JPEG without its end-of-image marker: cut short in transit or on disk (the decoder would
    /// fill the missing part with grey instead of failing).
    #[error("cannot decode jpeg: truncated (no end-of-image marker)")]
    Truncated,
    /// The decoder refused the bytes (corrupt data, or a header declaring a size over the
    /// limits).
    #[error("cannot decode {}: {source}", .encoding.as_str())]
    Image {
        /// What the bytes were said to be.
        encoding: ImageEncoding,
        /// The decoder's error.
        #[source]
        source: image::ImageError,
    },
    /// The header declares more pixels than [`MAX_DECODE_PIXELS`]: refused before decoding.
    #[error(
        "cannot decode {}: the header declares {width}x{height} pixels, over the limit of {limit} pixels",
        .encoding.as_str()
    )]
    TooManyPixels {
        /// What the bytes were said to be.
        encoding: ImageEncoding,
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// [`MAX_DECODE_PIXELS`].
        limit: u64,
    },
}

/// The `image` crate's format of an encoding.
pub fn image_format(encoding: ImageEncoding) -> ImageFormat {
    match encoding {
        ImageEncoding::Jpeg => ImageFormat::Jpeg,
        ImageEncoding::Png => ImageFormat::Png,
    }
}

/// The encoding of an `image` crate format, when the protocol carries it.
pub fn encoding_of(format: ImageFormat) -> Option<ImageEncoding> {
    match format {
        ImageFormat::Jpeg => Some(ImageEncoding::Jpeg),
        ImageFormat::Png => Some(ImageEncoding::Png),
        _ => None,
    }
}

/// The decoder's limits: at most [`limits::MAX_IMAGE_SIDE`] pixels per side and
/// [`MAX_DECODE_ALLOC`] bytes, checked from the header before any pixel buffer is allocated.
fn decode_limits() -> image::Limits {
    let mut l = image::Limits::default();
    l.max_image_width = Some(limits::MAX_IMAGE_SIDE);
    l.max_image_height = Some(limits::MAX_IMAGE_SIDE);
    l.max_alloc = Some(MAX_DECODE_ALLOC);
    l
}

fn reader(data: &[u8], encoding: ImageEncoding) -> image::ImageReader<std::io::Cursor<&[u8]>> {
    let mut r = image::ImageReader::with_format(std::io::Cursor::new(data), image_format(encoding));
    r.limits(decode_limits());
    r
}

/// Decodes an encoded image to RGB8, refusing truncated JPEGs and images whose header declares a
/// size over the protocol's limits or more than [`MAX_DECODE_PIXELS`] pixels (both before any
/// pixel buffer is allocated).
pub fn decode_rgb(data: &[u8], encoding: ImageEncoding) -> Result<RgbImage, DecodeError> {
    if encoding == ImageEncoding::Jpeg && !has_jpeg_end_marker(data) {
        return Err(DecodeError::Truncated);
    }
    let (width, height) = header_size(data, encoding)?;
    if u64::from(width) * u64::from(height) > MAX_DECODE_PIXELS {
        return Err(DecodeError::TooManyPixels {
            encoding,
            width,
            height,
            limit: MAX_DECODE_PIXELS,
        });
    }
    reader(data, encoding)
        .decode()
        .map(|i| i.into_rgb8())
        .map_err(|source| DecodeError::Image { encoding, source })
}

/// Width and height from the image's header (nothing is decoded).
pub fn header_size(data: &[u8], encoding: ImageEncoding) -> Result<(u32, u32), DecodeError> {
    reader(data, encoding)
        .into_dimensions()
        .map_err(|source| DecodeError::Image { encoding, source })
}

/// Whether a JPEG ends with its EOI marker (FF D9), allowing the few padding bytes some cameras
/// append after it.
pub fn has_jpeg_end_marker(data: &[u8]) -> bool {
    let tail = &data[data.len().saturating_sub(64)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn encoded(encoding: ImageEncoding) -> Vec<u8> {
        let img = RgbImage::from_fn(24, 16, |x, y| image::Rgb([x as u8 * 9, y as u8 * 13, 77]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image_format(encoding)).unwrap();
        out.into_inner()
    }

    #[test]
    fn both_encodings_decode_and_report_their_size() {
        for enc in [ImageEncoding::Jpeg, ImageEncoding::Png] {
            let data = encoded(enc);
            assert_eq!(header_size(&data, enc).unwrap(), (24, 16));
            assert_eq!(decode_rgb(&data, enc).unwrap().dimensions(), (24, 16));
        }
    }

    #[test]
    fn truncated_and_garbage_bytes_are_refused() {
        let data = encoded(ImageEncoding::Jpeg);
        let cut = &data[..data.len() / 2];
        assert!(matches!(
            decode_rgb(cut, ImageEncoding::Jpeg),
            Err(DecodeError::Truncated)
        ));
        let err = decode_rgb(b"not a png", ImageEncoding::Png).unwrap_err();
        assert!(err.to_string().starts_with("cannot decode png: "), "{err}");
        assert!(std::error::Error::source(&err).is_some());
    }

    /// A PNG bomb: 8192×8192 of one colour compresses to a few hundred KB; it is refused from its
    /// header, fast and without allocating its 200 MB of pixels.
    #[test]
    fn an_image_declaring_too_many_pixels_is_refused_before_decoding() {
        let img = image::GrayImage::new(8192, 8192);
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, ImageFormat::Png).unwrap();
        let png = out.into_inner();
        assert!(png.len() < 400_000, "{} bytes", png.len());
        let started = std::time::Instant::now();
        let err = decode_rgb(&png, ImageEncoding::Png).unwrap_err();
        assert!(
            matches!(
                err,
                DecodeError::TooManyPixels {
                    width: 8192,
                    height: 8192,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("8192x8192"), "{err}");
        assert!(started.elapsed() < std::time::Duration::from_millis(200));
    }
}
