//! Steps 1 and 2 of localisation: every pixel's distance from the table, in robust standard
//! deviations per channel, at the working size.

use image::imageops::FilterType;
use image::RgbImage;

use super::{Background, LocateError, LocateParams, MIN_SIDE};

/// Every pixel's distance from the table, at the working size (steps 1 and 2 of the module
/// documentation).
pub(super) fn distance_map(
    image: &RgbImage,
    background: Background<'_>,
    params: &LocateParams,
) -> Result<DistanceMap, LocateError> {
    let (width, height) = image.dimensions();
    if width < MIN_SIDE || height < MIN_SIDE {
        return Err(LocateError::TooSmall {
            width,
            height,
            min: MIN_SIDE,
        });
    }
    if let Background::Reference(bg) = background {
        if bg.dimensions() != (width, height) {
            return Err(LocateError::BackgroundSize {
                width,
                height,
                bg_width: bg.width(),
                bg_height: bg.height(),
            });
        }
    }
    let work = work_size(width, height, params.work_side);
    let small = shrink(image, work);
    Ok(match background {
        Background::Border => border_distance(&small, params.border_frac),
        Background::Reference(bg) => reference_distance(&small, &shrink(bg, work)),
    })
}

fn work_size(width: u32, height: u32, side: u32) -> (u32, u32) {
    let side = side.max(MIN_SIDE);
    let longer = width.max(height);
    if longer <= side {
        return (width, height);
    }
    let scale = f64::from(side) / f64::from(longer);
    let fit = |v: u32| ((f64::from(v) * scale).round() as u32).max(MIN_SIDE.min(v));
    (fit(width), fit(height))
}

fn shrink(image: &RgbImage, (w, h): (u32, u32)) -> RgbImage {
    if image.dimensions() == (w, h) {
        image.clone()
    } else {
        image::imageops::resize(image, w, h, FilterType::Triangle)
    }
}

/// Distances from the table, in robust standard deviations, row by row.
pub(super) struct DistanceMap {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) values: Vec<f32>,
}

/// Median and scaled MAD (+1 grey level, so that a flat table does not make every speck an
/// object).
fn robust_centre_spread(values: &mut [f32]) -> (f32, f32) {
    if values.is_empty() {
        return (0.0, 1.0);
    }
    let mid = values.len() / 2;
    let med = *values.select_nth_unstable_by(mid, f32::total_cmp).1;
    for v in values.iter_mut() {
        *v = (*v - med).abs();
    }
    let mad = *values.select_nth_unstable_by(mid, f32::total_cmp).1;
    (med, 1.4826 * mad + 1.0)
}

fn combine(
    residuals: [Vec<f32>; 3],
    centre_spread: [(f32, f32); 3],
    w: usize,
    h: usize,
) -> DistanceMap {
    let mut values = vec![0.0f32; w * h];
    for (c, r) in residuals.iter().enumerate() {
        let (med, spread) = centre_spread[c];
        for (d, v) in values.iter_mut().zip(r) {
            let z = (v - med) / spread;
            *d += z * z;
        }
    }
    for d in values.iter_mut() {
        *d = (*d / 3.0).sqrt();
    }
    DistanceMap {
        width: w,
        height: h,
        values,
    }
}

fn reference_distance(image: &RgbImage, bg: &RgbImage) -> DistanceMap {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let mut residuals: [Vec<f32>; 3] = Default::default();
    for r in residuals.iter_mut() {
        r.reserve(w * h);
    }
    for (p, q) in image.pixels().zip(bg.pixels()) {
        for (r, (a, b)) in residuals.iter_mut().zip(p.0.iter().zip(&q.0)) {
            r.push(f32::from(*a) - f32::from(*b));
        }
    }
    let mut stats = [(0.0, 1.0); 3];
    for c in 0..3 {
        let mut copy = residuals[c].clone();
        stats[c] = robust_centre_spread(&mut copy);
    }
    combine(residuals, stats, w, h)
}

fn border_distance(image: &RgbImage, border_frac: f64) -> DistanceMap {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let strip = ((border_frac * w.min(h) as f64).round() as usize)
        .min(w.min(h) / 2)
        .max(1);
    let in_border = |x: usize, y: usize| x < strip || y < strip || x >= w - strip || y >= h - strip;
    // Normalised coordinates keep the normal equations well conditioned.
    let (fw, fh) = (w as f64, h as f64);
    let mut residuals: [Vec<f32>; 3] = Default::default();
    let mut stats = [(0.0, 1.0); 3];
    for c in 0..3 {
        let mut ata = [[0.0f64; 3]; 3];
        let mut atb = [0.0f64; 3];
        for (x, y, p) in image.enumerate_pixels() {
            let (x, y) = (x as usize, y as usize);
            if !in_border(x, y) {
                continue;
            }
            let row = [1.0, x as f64 / fw, y as f64 / fh];
            let v = f64::from(p.0[c]);
            for i in 0..3 {
                for j in 0..3 {
                    ata[i][j] += row[i] * row[j];
                }
                atb[i] += row[i] * v;
            }
        }
        // A singular system (it cannot be, with a border strip) falls back to the mean.
        let coef = solve3(ata, atb).unwrap_or([atb[0] / ata[0][0].max(1.0), 0.0, 0.0]);
        let mut r = Vec::with_capacity(w * h);
        let mut border = Vec::new();
        for (x, y, p) in image.enumerate_pixels() {
            let (xu, yu) = (x as usize, y as usize);
            let fit = coef[0] + coef[1] * xu as f64 / fw + coef[2] * yu as f64 / fh;
            let v = (f64::from(p.0[c]) - fit) as f32;
            if in_border(xu, yu) {
                border.push(v);
            }
            r.push(v);
        }
        stats[c] = robust_centre_spread(&mut border);
        residuals[c] = r;
    }
    combine(residuals, stats, w, h)
}

/// Solves a 3×3 system by Gaussian elimination with partial pivoting.
fn solve3(mut a: [[f64; 3]; 3], mut b: [f64; 3]) -> Option<[f64; 3]> {
    for col in 0..3 {
        let pivot = (col..3).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..3 {
            let f = a[row][col] / a[col][col];
            let pivot_row = a[col];
            for (v, pv) in a[row].iter_mut().zip(pivot_row).skip(col) {
                *v -= f * pv;
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 3];
    for row in (0..3).rev() {
        let s: f64 = (row + 1..3).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}
