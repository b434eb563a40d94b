//! Backgrounds learnt from a session's views: the per-pixel median of views of one size.

use image::RgbImage;

use super::LocateError;

/// Per-pixel, per-channel median of images of one size: the empty table, when the object lies
/// elsewhere in most of them.
pub fn median_background(images: &[&RgbImage]) -> Result<RgbImage, LocateError> {
    let Some(first) = images.first() else {
        return Err(LocateError::Median("no image given".into()));
    };
    let (w, h) = first.dimensions();
    if let Some(other) = images.iter().find(|i| i.dimensions() != (w, h)) {
        return Err(LocateError::Median(format!(
            "images of {}x{} and {w}x{h} pixels",
            other.width(),
            other.height()
        )));
    }
    let raws: Vec<&[u8]> = images.iter().map(|i| i.as_raw().as_slice()).collect();
    let len = raws.iter().map(|r| r.len()).min().unwrap_or(0);
    let mut values = Vec::with_capacity(raws.len());
    let mut out = Vec::with_capacity(len);
    for k in 0..len {
        values.clear();
        values.extend(raws.iter().map(|r| r[k]));
        let mid = values.len() / 2;
        let (_, m, _) = values.select_nth_unstable(mid);
        out.push(*m);
    }
    RgbImage::from_raw(w, h, out)
        .ok_or_else(|| LocateError::Median("inconsistent image buffers".into()))
}
