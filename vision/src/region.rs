//! Regions of an image as the protocol's [`Roi`] (left, top, width, height): corners, overlap,
//! the square crop around an object, and cropping.

use image::RgbImage;
use urs_protocol::Roi;

/// What a region can do besides crossing the wire (the protocol crate owns [`Roi`]; bring this
/// trait into scope to use `Roi::from_corners`, `roi.right()`, ...).
pub trait RoiExt: Sized {
    /// The region from its corners `(x0, y0)` (inclusive) and `(x1, y1)` (exclusive); an
    /// inverted corner gives an empty side.
    fn from_corners(x0: u32, y0: u32, x1: u32, y1: u32) -> Self;
    /// The whole of a `width` x `height` image.
    fn whole(width: u32, height: u32) -> Self;
    /// The column just right of the region (`x + width`, saturating).
    fn right(&self) -> u32;
    /// The row just below the region (`y + height`, saturating).
    fn bottom(&self) -> u32;
    /// Area, pixels.
    fn area(&self) -> f64;
    /// Intersection over union with another region; 0 when both are empty.
    fn iou(&self, other: &Self) -> f64;
    /// The region's pixels of `img` (cut at the image's edge).
    fn crop(&self, img: &RgbImage) -> RgbImage;
}

impl RoiExt for Roi {
    fn from_corners(x0: u32, y0: u32, x1: u32, y1: u32) -> Roi {
        Roi {
            x: x0,
            y: y0,
            width: x1.saturating_sub(x0),
            height: y1.saturating_sub(y0),
        }
    }

    fn whole(width: u32, height: u32) -> Roi {
        Roi {
            x: 0,
            y: 0,
            width,
            height,
        }
    }

    fn right(&self) -> u32 {
        self.x.saturating_add(self.width)
    }

    fn bottom(&self) -> u32 {
        self.y.saturating_add(self.height)
    }

    fn area(&self) -> f64 {
        f64::from(self.width) * f64::from(self.height)
    }

    fn iou(&self, other: &Roi) -> f64 {
        let ix = self
            .right()
            .min(other.right())
            .saturating_sub(self.x.max(other.x));
        let iy = self
            .bottom()
            .min(other.bottom())
            .saturating_sub(self.y.max(other.y));
        let inter = f64::from(ix) * f64::from(iy);
        let union = self.area() + other.area() - inter;
        if union <= 0.0 {
            0.0
        } else {
            inter / union
        }
    }

    fn crop(&self, img: &RgbImage) -> RgbImage {
        image::imageops::crop_imm(img, self.x, self.y, self.width, self.height).to_image()
    }
}

/// Intersection over union of two regions; 0 when both are empty.
pub fn iou(a: Roi, b: Roi) -> f64 {
    a.iou(&b)
}

/// Margin of the object crop: the box grows by this fraction of its longer side on every side.
pub const CROP_MARGIN: f64 = 0.15;

/// A box grown by `margin` of its longer side on every side and made square around its centre
/// (at least 16 pixels, at most the shorter side of the image), moved inside the `w` x `h` image.
pub fn square_region(b: Roi, w: u32, h: u32, margin: f64) -> Roi {
    let (x0, y0, x1, y1) = (
        f64::from(b.x),
        f64::from(b.y),
        f64::from(b.right()),
        f64::from(b.bottom()),
    );
    let side = ((x1 - x0).max(y1 - y0) * (1.0 + 2.0 * margin))
        .max(16.0)
        .min(f64::from(w.min(h)));
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let left = (cx - side / 2.0).clamp(0.0, f64::from(w) - side);
    let top = (cy - side / 2.0).clamp(0.0, f64::from(h) - side);
    Roi {
        x: left as u32,
        y: top as u32,
        width: side as u32,
        height: side as u32,
    }
}

/// The pixels of `region` of a `w` x `h` RGB8 buffer (`w * h * 3` bytes, row by row) and their
/// size; the whole image when the region is empty or starts outside it (a region reaching past
/// the edge is cut there).
pub fn crop_rgb(w: u32, h: u32, rgb: &[u8], region: Roi) -> (u32, u32, Vec<u8>) {
    let Roi {
        x: l,
        y: t,
        width: rw,
        height: rh,
    } = region;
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
    fn iou_of_regions() {
        let a = Roi::from_corners(0, 0, 10, 10);
        assert_eq!(iou(a, a), 1.0);
        assert!((iou(a, Roi::from_corners(5, 0, 15, 10)) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(iou(a, Roi::from_corners(20, 20, 30, 30)), 0.0);
        let empty = Roi::from_corners(0, 0, 0, 0);
        assert_eq!(iou(empty, empty), 0.0);
        assert_eq!(Roi::from_corners(9, 9, 3, 3).area(), 0.0);
    }

    #[test]
    fn square_regions_stay_inside_the_image() {
        let r = square_region(Roi::from_corners(90, 10, 100, 30), 100, 50, CROP_MARGIN);
        assert_eq!(r.width, r.height);
        assert!(r.fits(100, 50), "{r:?}");
        assert!(r.x <= 90 && r.right() >= 100 && r.y <= 10 && r.bottom() >= 30);
        let tiny = square_region(Roi::from_corners(5, 5, 6, 6), 100, 50, CROP_MARGIN);
        assert_eq!((tiny.width, tiny.height), (16, 16));
    }

    #[test]
    fn crops_are_cut_at_the_edge() {
        let (w, h) = (4u32, 3u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|v| v as u8).collect();
        let (cw, ch, px) = crop_rgb(w, h, &rgb, Roi::from_corners(2, 1, 9, 9));
        assert_eq!((cw, ch), (2, 2));
        assert_eq!(&px[..3], &rgb[(4 + 2) * 3..(4 + 2) * 3 + 3]);
        assert_eq!(crop_rgb(w, h, &rgb, Roi::whole(0, 0)).2, rgb);
    }
}
