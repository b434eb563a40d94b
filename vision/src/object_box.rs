//! The quick object box of the inference worker's `object` crop: one border colour, one fixed
//! threshold, percentiles of the foreground. Kept as it is (the worker's features with
//! `--crop object` depend on it to the pixel); camera-edge's careful localisation is
//! [`crate::locate`].

use urs_protocol::Roi;

use crate::region::RoiExt;

/// Square region around the object in a `w` x `h` RGB8 image (`w * h * 3` bytes, row by row).
///
/// The background is taken to be the per-channel median of a border strip (4 % of each side,
/// where a camera looking down on a table sees only table); a pixel is foreground when its summed
/// absolute difference to that colour exceeds 60 (out of 765). The box spans the 2nd to 98th
/// percentile of the foreground coordinates (so that specks and shadows at the edge do not
/// stretch it), is grown by 15 % on every side and made square around its centre, clamped to the
/// image. With fewer than 0.2 % foreground pixels nothing was found and the whole image is used.
pub fn object_box(w: u32, h: u32, rgb: &[u8]) -> Roi {
    let whole = Roi::whole(w, h);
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
    Roi {
        x: left as u32,
        y: top as u32,
        width: side as u32,
        height: side as u32,
    }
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
        let r = object_box(w, h, &rgb);
        assert_eq!(r.width, r.height);
        assert!(r.x <= 150 && r.right() >= 170, "{r:?}");
        assert!(r.y <= 40 && r.bottom() >= 50, "{r:?}");
        assert!(r.width < 40, "{r:?}");
        // Nothing on the table: the whole image.
        let empty = vec![200u8; (w * h * 3) as usize];
        assert_eq!(object_box(w, h, &empty), Roi::whole(w, h));
    }
}
