//! Step 5 of localisation: area, centroid, box and principal axis of an object's pixels.

use urs_protocol::Roi;

use super::distance::DistanceMap;
use super::segment::Segmented;
use super::{fold_half_turn, LocateError, Located};
use crate::region::RoiExt;

/// Area, centroid, box and principal axis of the mask, in the pixels of the original image.
pub(super) fn measure(
    seg: &Segmented,
    dist: &DistanceMap,
    (width, height): (u32, u32),
) -> Result<Located, LocateError> {
    let (w, h) = (dist.width, dist.height);
    let sx = f64::from(width) / w as f64;
    let sy = f64::from(height) / h as f64;
    let n = seg.pixels.len() as f64;
    if n == 0.0 {
        return Err(LocateError::NotFound("empty mask".into()));
    }
    // Pixel centres, in original pixels.
    let at = |i: usize| (((i % w) as f64 + 0.5) * sx, ((i / w) as f64 + 0.5) * sy);
    let (mut mx, mut my, mut dsum) = (0.0, 0.0, 0.0);
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for &i in &seg.pixels {
        let (x, y) = at(i);
        mx += x;
        my += y;
        dsum += f64::from(dist.values[i]);
        let (px, py) = (i % w, i / w);
        x0 = x0.min(px);
        y0 = y0.min(py);
        x1 = x1.max(px + 1);
        y1 = y1.max(py + 1);
    }
    let (cx, cy) = (mx / n, my / n);
    let (mut mu20, mut mu02, mut mu11) = (0.0, 0.0, 0.0);
    for &i in &seg.pixels {
        let (x, y) = at(i);
        let (dx, dy) = (x - cx, y - cy);
        mu20 += dx * dx;
        mu02 += dy * dy;
        mu11 += dx * dy;
    }
    let (mu20, mu02, mu11) = (mu20 / n, mu02 / n, mu11 / n);
    let angle = fold_half_turn(0.5 * (2.0 * mu11).atan2(mu20 - mu02));
    let spread = ((mu20 - mu02) * (mu20 - mu02) + 4.0 * mu11 * mu11).sqrt();
    let along = 0.5 * (mu20 + mu02 + spread);
    let across = 0.5 * (mu20 + mu02 - spread);
    // A one-pixel-wide line has no spread across; a pixel's own extent is 1/12 px².
    let elongation = (along / across.max(1.0 / 12.0)).sqrt();
    let scale_box = |v: usize, s: f64, limit: u32, up: bool| {
        let f = v as f64 * s;
        let r = if up { f.ceil() } else { f.floor() };
        (r.max(0.0) as u32).min(limit)
    };
    let mean = dsum / n;
    let high = f64::from(seg.high);
    let mut confidence = if mean > 0.0 {
        (1.0 - high / mean).clamp(0.0, 1.0)
    } else {
        0.0
    };
    if seg.edge {
        confidence *= 0.5;
    }
    Ok(Located {
        centroid_px: (cx, cy),
        angle_rad: angle,
        elongation,
        bbox_px: Roi::from_corners(
            scale_box(x0, sx, width, false),
            scale_box(y0, sy, height, false),
            scale_box(x1, sx, width, true),
            scale_box(y1, sy, height, true),
        ),
        area_px: n * sx * sy,
        confidence,
        touches_edge: seg.edge,
        parts: seg.parts,
    })
}
