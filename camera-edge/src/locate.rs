//! Object localisation: where the one object in a view lies, in image pixels.
//!
//! A view shows one object on a table (the tool dataset: one object per image, five table
//! backgrounds). [`locate`] separates it from the table and measures it:
//!
//! 1. the image is shrunk so that its longer side is [`LocateParams::work_side`] pixels;
//! 2. every pixel gets a *distance from the table*, in robust standard deviations per channel:
//!    - [`Background::Border`]: the table is modelled from the image border (a strip of
//!      [`LocateParams::border_frac`] of the shorter side): a plane `a + b·x + c·y` per RGB
//!      channel, fitted by least squares to the border pixels (it absorbs a lighting gradient),
//!      with the median and MAD of the border residuals as centre and spread;
//!    - [`Background::Reference`]: a picture of the same table from the same camera (an empty
//!      table, or [`median_background`] of several views with the object elsewhere each time);
//!      the distance is the per-channel difference, centred and scaled by its median and MAD
//!      over the image. This also handles tables whose look changes across the frame (the
//!      perforated plates of condition 4), which no border model can;
//!
//!    the per-channel scores are combined as `sqrt(mean(z²))`;
//! 3. a high threshold `t = max(otsu(distance), min_threshold)` marks sure object pixels and a
//!    low one `max(low_frac·t, low_min)` the candidates; the candidates are cleaned by an
//!    opening (speckle, and the one-pixel seams between the plates of condition 4) and a
//!    closing (small gaps), both with a 3×3 cross, and split into 4-connected components. The
//!    default working size is 640 pixels: at 320 the opening also erases the thin shafts of
//!    screwdrivers, which then split from their handles;
//! 4. a component counts only if it holds a sure pixel; its score is the sum of its distances,
//!    cut by [`LocateParams::edge_penalty`] when it comes within [`LocateParams::edge_margin_frac`]
//!    of the frame (shadows, vignetting and lighting changes live there; objects rarely do).
//!    The best component is the object; other components scoring at least
//!    [`LocateParams::merge_frac`] of it and lying within [`LocateParams::merge_gap_frac`] of
//!    the image diagonal of its box are parts of it (a shiny shaft that matches the table splits
//!    a screwdriver in two);
//! 5. the mask gives the area, the centroid, the bounding box and the principal axis (from the
//!    second central moments), all in the pixels of the original image.
//!
//! Everything here is a pure function of its inputs: no I/O, no bus, and no panic on any input
//! (empty, 1×1 or uniform images give a [`LocateError`]).

use image::imageops::FilterType;
use image::RgbImage;

/// Why no object could be located.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LocateError {
    /// The image is smaller than localisation can work with.
    #[error("image is {width}x{height} pixels; localisation needs at least {min}x{min}")]
    TooSmall {
        /// Width of the image.
        width: u32,
        /// Height of the image.
        height: u32,
        /// The smallest side accepted.
        min: u32,
    },
    /// The reference background does not have the view's size.
    #[error("background is {bg_width}x{bg_height} pixels, the view {width}x{height}")]
    BackgroundSize {
        /// Width of the view.
        width: u32,
        /// Height of the view.
        height: u32,
        /// Width of the background.
        bg_width: u32,
        /// Height of the background.
        bg_height: u32,
    },
    /// A median background was asked for from no image, or from images of different sizes.
    #[error("median background: {0}")]
    Median(String),
    /// Nothing stands out from the table enough to be an object.
    #[error("no object found: {0}")]
    NotFound(String),
}

/// Tuning of [`locate`]; the defaults are the ones measured on the tool dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct LocateParams {
    /// The longer side of the working image, pixels (larger images are shrunk first).
    pub work_side: u32,
    /// Width of the border strip of [`Background::Border`], as a fraction of the shorter side.
    pub border_frac: f64,
    /// Lowest high threshold, in robust standard deviations.
    pub min_threshold: f32,
    /// Low threshold as a fraction of the high one.
    pub low_frac: f32,
    /// Lowest low threshold, in robust standard deviations.
    pub low_min: f32,
    /// Opening iterations (3×3 cross) on the candidate mask.
    pub open_iters: u32,
    /// Closing iterations (3×3 cross) on the candidate mask.
    pub close_iters: u32,
    /// Components scoring at least this fraction of the best one join it...
    pub merge_frac: f64,
    /// ... when the gap between their boxes is at most this fraction of the image diagonal.
    pub merge_gap_frac: f64,
    /// A component this close to the frame (fraction of the shorter side) is an edge component.
    pub edge_margin_frac: f64,
    /// Score factor of edge components.
    pub edge_penalty: f64,
    /// Smallest object, as a fraction of the image area.
    pub min_area_frac: f64,
    /// [`locate_all`]: parts join an object when the gap between their boxes is at most this
    /// fraction of the image diagonal (a scene holds objects close to one another).
    pub scene_merge_gap_frac: f64,
    /// [`locate_all`]: an object scoring less than this fraction of the best one is noise.
    pub scene_min_score_frac: f64,
}

impl Default for LocateParams {
    fn default() -> Self {
        LocateParams {
            work_side: 640,
            border_frac: 0.06,
            min_threshold: 4.0,
            low_frac: 0.5,
            low_min: 2.5,
            open_iters: 1,
            close_iters: 3,
            merge_frac: 0.15,
            merge_gap_frac: 0.10,
            edge_margin_frac: 0.03,
            edge_penalty: 0.3,
            min_area_frac: 0.0002,
            scene_merge_gap_frac: 0.015,
            scene_min_score_frac: 0.02,
        }
    }
}

/// What the table looks like.
#[derive(Debug, Clone, Copy)]
pub enum Background<'a> {
    /// Estimated from the image's own border (one image is enough; weak on patterned tables).
    Border,
    /// A picture of the table without the object, the size of the view.
    Reference(&'a RgbImage),
}

/// The object found in a view, in the pixels of that view (x right, y down).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Located {
    /// Centre of mass of the object's pixels, `(x, y)`.
    pub centroid_px: (f64, f64),
    /// Direction of the principal (long) axis, from +x towards +y, in (-π/2, π/2]. A parallel
    /// gripper closes across it.
    pub angle_rad: f64,
    /// Square root of the ratio of the second moments along and across the axis (1 for a
    /// round blob: the angle then means little).
    pub elongation: f64,
    /// Bounding box `(x0, y0, x1, y1)`, x1 and y1 exclusive.
    pub bbox_px: (u32, u32, u32, u32),
    /// Area of the object, pixels.
    pub area_px: f64,
    /// How clearly the object stands out, 0..1: `1 - threshold / mean distance` of its pixels,
    /// halved when it touches the frame.
    pub confidence: f64,
    /// The object comes within the edge margin of the frame (it may be cut off).
    pub touches_edge: bool,
    /// Connected components joined into the object.
    pub parts: u32,
}

impl Located {
    /// Whether the result looks like one object on the table of a `width`×`height` view: an
    /// area between 0.05 % and 40 % of the frame, a box not spanning 95 % of the frame in both
    /// directions, not spanning the whole frame in either, and a finite centroid inside it.
    pub fn plausible(&self, width: u32, height: u32) -> bool {
        let (w, h) = (f64::from(width), f64::from(height));
        let frame = w * h;
        let (x0, y0, x1, y1) = self.bbox_px;
        let (bw, bh) = (f64::from(x1 - x0.min(x1)), f64::from(y1 - y0.min(y1)));
        let (cx, cy) = self.centroid_px;
        frame > 0.0
            && self.area_px >= 0.0005 * frame
            && self.area_px <= 0.40 * frame
            && !(bw >= 0.95 * w && bh >= 0.95 * h)
            && bw < w
            && bh < h
            && cx.is_finite()
            && cy.is_finite()
            && (0.0..=w).contains(&cx)
            && (0.0..=h).contains(&cy)
    }
}

/// Margin of the object crop: the box grows by this fraction of its longer side on every side.
pub const CROP_MARGIN: f64 = 0.15;

/// A box `(x0, y0, x1, y1)` (x1, y1 exclusive) grown by `margin` of its longer side on every side
/// and made square around its centre (at least 16 pixels, at most the shorter side of the image),
/// moved inside the `w` x `h` image: `(left, top, width, height)`.
pub fn square_region(b: (u32, u32, u32, u32), w: u32, h: u32, margin: f64) -> (u32, u32, u32, u32) {
    let (x0, y0, x1, y1) = (
        f64::from(b.0),
        f64::from(b.1),
        f64::from(b.2),
        f64::from(b.3),
    );
    let side = ((x1 - x0).max(y1 - y0) * (1.0 + 2.0 * margin))
        .max(16.0)
        .min(f64::from(w.min(h)));
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let left = (cx - side / 2.0).clamp(0.0, f64::from(w) - side);
    let top = (cy - side / 2.0).clamp(0.0, f64::from(h) - side);
    (left as u32, top as u32, side as u32, side as u32)
}

/// The square crop around the object of one view (see [`square_region`], margin
/// [`CROP_MARGIN`]), or `None` when nothing plausible is found.
pub fn object_region(
    img: &RgbImage,
    background: Background<'_>,
    params: &LocateParams,
) -> Option<(u32, u32, u32, u32)> {
    let (w, h) = img.dimensions();
    match locate(img, background, params) {
        Ok(l) if l.plausible(w, h) => Some(square_region(l.bbox_px, w, h, CROP_MARGIN)),
        _ => None,
    }
}

/// Object crops of the views of a session: against `reference` (a picture of the empty table)
/// when given, else, when `median` is set, against the per-pixel median of the views of the same
/// size (a fixed camera over a table, objects in different places: the median is the table; needs
/// at least 3 views of a size), else against each view's border. `None` where no object is found.
pub fn object_regions(
    images: &[&RgbImage],
    reference: Option<&RgbImage>,
    median: bool,
) -> Vec<Option<(u32, u32, u32, u32)>> {
    let mut medians: std::collections::BTreeMap<(u32, u32), RgbImage> = Default::default();
    if reference.is_none() && median {
        let mut by_size: std::collections::BTreeMap<(u32, u32), Vec<&RgbImage>> =
            Default::default();
        for img in images {
            by_size.entry(img.dimensions()).or_default().push(img);
        }
        for (size, imgs) in by_size {
            if imgs.len() >= 3 {
                if let Ok(m) = median_background(&imgs) {
                    medians.insert(size, m);
                }
            }
        }
    }
    let params = LocateParams::default();
    images
        .iter()
        .map(|img| {
            let bg = match (reference, medians.get(&img.dimensions())) {
                (Some(r), _) if r.dimensions() == img.dimensions() => Background::Reference(r),
                (_, Some(m)) => Background::Reference(m),
                _ => Background::Border,
            };
            object_region(img, bg, &params)
        })
        .collect()
}

/// Intersection over union of two boxes `(x0, y0, x1, y1)` (x1, y1 exclusive); 0 when both are
/// empty.
pub fn iou(a: (u32, u32, u32, u32), b: (u32, u32, u32, u32)) -> f64 {
    let area = |(x0, y0, x1, y1): (u32, u32, u32, u32)| {
        f64::from(x1.saturating_sub(x0)) * f64::from(y1.saturating_sub(y0))
    };
    let ix = a.2.min(b.2).saturating_sub(a.0.max(b.0));
    let iy = a.3.min(b.3).saturating_sub(a.1.max(b.1));
    let inter = f64::from(ix) * f64::from(iy);
    let union = area(a) + area(b) - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

/// The smallest side [`locate`] accepts, pixels.
pub const MIN_SIDE: u32 = 8;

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

/// Finds the object in a view. See the module documentation for the method.
pub fn locate(
    image: &RgbImage,
    background: Background<'_>,
    params: &LocateParams,
) -> Result<Located, LocateError> {
    let (width, height) = image.dimensions();
    let dist = distance_map(image, background, params)?;
    let mask = segment(&dist, params)?;
    measure(&mask, &dist, (width, height))
}

/// Every pixel's distance from the table, at the working size (steps 1 and 2 of the module
/// documentation).
fn distance_map(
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
struct DistanceMap {
    width: usize,
    height: usize,
    values: Vec<f32>,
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

/// Otsu's threshold of the values on a 256-bin histogram between their minimum and maximum.
fn otsu(values: &[f32]) -> f32 {
    let (lo, hi) = values
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if !(hi - lo).is_finite() || hi - lo < 1e-6 {
        return hi;
    }
    const BINS: usize = 256;
    let width = (hi - lo) / BINS as f32;
    let mut hist = [0u64; BINS];
    for &v in values {
        let b = (((v - lo) / width) as usize).min(BINS - 1);
        hist[b] += 1;
    }
    let centre = |b: usize| lo + (b as f32 + 0.5) * width;
    let total = values.len() as f64;
    let sum_all: f64 = (0..BINS)
        .map(|b| hist[b] as f64 * f64::from(centre(b)))
        .sum();
    let (mut w0, mut sum0) = (0.0f64, 0.0f64);
    let (mut best, mut best_t) = (-1.0f64, hi);
    for (b, &count) in hist.iter().enumerate() {
        w0 += count as f64;
        sum0 += count as f64 * f64::from(centre(b));
        let w1 = total - w0;
        if w0 <= 0.0 || w1 <= 0.0 {
            continue;
        }
        let m0 = sum0 / w0;
        let m1 = (sum_all - sum0) / w1;
        let between = w0 * w1 * (m0 - m1) * (m0 - m1);
        if between > best {
            best = between;
            best_t = centre(b);
        }
    }
    best_t
}

/// A binary image, row by row.
#[derive(Clone)]
struct Mask {
    width: usize,
    height: usize,
    bits: Vec<bool>,
}

impl Mask {
    fn get(&self, x: isize, y: isize) -> Option<bool> {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height {
            return None;
        }
        Some(self.bits[y as usize * self.width + x as usize])
    }

    /// One step with a 3×3 cross: dilation when `grow`, erosion otherwise (outside counts as
    /// background for both, as in the usual binary morphology).
    fn step(&self, grow: bool) -> Mask {
        let mut bits = vec![false; self.bits.len()];
        for y in 0..self.height as isize {
            for x in 0..self.width as isize {
                let here = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
                    .iter()
                    .map(|(dx, dy)| self.get(x + dx, y + dy).unwrap_or(false));
                let v = if grow {
                    here.into_iter().any(|b| b)
                } else {
                    here.into_iter().all(|b| b)
                };
                bits[y as usize * self.width + x as usize] = v;
            }
        }
        Mask {
            width: self.width,
            height: self.height,
            bits,
        }
    }

    fn repeat(self, grow: bool, n: u32) -> Mask {
        (0..n).fold(self, |m, _| m.step(grow))
    }

    fn open(self, n: u32) -> Mask {
        self.repeat(false, n).repeat(true, n)
    }

    fn close(self, n: u32) -> Mask {
        self.repeat(true, n).repeat(false, n)
    }
}

/// One 4-connected component of the candidate mask.
#[derive(Debug, Clone)]
struct Component {
    pixels: Vec<usize>,
    /// Box in working pixels, x1/y1 exclusive.
    bbox: (usize, usize, usize, usize),
    score: f64,
    sure: bool,
    edge: bool,
}

fn components(mask: &Mask, dist: &DistanceMap, high: f32, margin: usize) -> Vec<Component> {
    let (w, h) = (mask.width, mask.height);
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !mask.bits[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut c = Component {
            pixels: Vec::new(),
            bbox: (usize::MAX, usize::MAX, 0, 0),
            score: 0.0,
            sure: false,
            edge: false,
        };
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            c.pixels.push(i);
            c.bbox = (
                c.bbox.0.min(x),
                c.bbox.1.min(y),
                c.bbox.2.max(x + 1),
                c.bbox.3.max(y + 1),
            );
            let d = dist.values[i];
            c.score += f64::from(d);
            c.sure |= d > high;
            c.edge |= x < margin || y < margin || x + margin >= w || y + margin >= h;
            let mut push = |j: usize| {
                if mask.bits[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            };
            if x > 0 {
                push(i - 1);
            }
            if x + 1 < w {
                push(i + 1);
            }
            if y > 0 {
                push(i - w);
            }
            if y + 1 < h {
                push(i + w);
            }
        }
        out.push(c);
    }
    out
}

fn box_gap(a: (usize, usize, usize, usize), b: (usize, usize, usize, usize)) -> f64 {
    let dx = a.0.max(b.0).saturating_sub(a.2.min(b.2));
    let dy = a.1.max(b.1).saturating_sub(a.3.min(b.3));
    (dx as f64).hypot(dy as f64)
}

/// The object's pixels (working resolution), the high threshold, parts joined and whether it
/// touches the edge.
struct Segmented {
    pixels: Vec<usize>,
    high: f32,
    parts: u32,
    edge: bool,
}

fn segment(dist: &DistanceMap, p: &LocateParams) -> Result<Segmented, LocateError> {
    let (w, h) = (dist.width, dist.height);
    let high = otsu(&dist.values).max(p.min_threshold);
    let low = (p.low_frac * high).max(p.low_min);
    let candidates = Mask {
        width: w,
        height: h,
        bits: dist.values.iter().map(|&d| d > low).collect(),
    }
    .open(p.open_iters)
    .close(p.close_iters);
    let margin = ((p.edge_margin_frac * w.min(h) as f64) as usize).max(1);
    let mut comps = components(&candidates, dist, high, margin);
    for c in comps.iter_mut() {
        if !c.sure {
            c.score = 0.0;
        } else if c.edge {
            c.score *= p.edge_penalty;
        }
    }
    let best = comps
        .iter()
        .enumerate()
        .filter(|(_, c)| c.score > 0.0)
        .max_by(|(_, a), (_, b)| a.score.total_cmp(&b.score))
        .map(|(i, _)| i)
        .ok_or_else(|| {
            LocateError::NotFound(format!(
                "no region differs from the table by more than {high:.1} robust deviations"
            ))
        })?;
    let (best_score, best_box, best_edge) = (comps[best].score, comps[best].bbox, comps[best].edge);
    let gap = p.merge_gap_frac * (w as f64).hypot(h as f64);
    let mut pixels = Vec::new();
    let mut parts = 0;
    let mut edge = false;
    for (i, c) in comps.into_iter().enumerate() {
        let joins = i == best
            || (c.score > 0.0
                && c.score >= p.merge_frac * best_score
                && box_gap(c.bbox, best_box) <= gap
                && (!c.edge || best_edge));
        if joins {
            parts += 1;
            edge |= c.edge;
            pixels.extend(c.pixels);
        }
    }
    let min_area = (p.min_area_frac * (w * h) as f64).max(1.0);
    if (pixels.len() as f64) < min_area {
        return Err(LocateError::NotFound(format!(
            "the best region has {} pixels, fewer than {min_area:.0}",
            pixels.len()
        )));
    }
    Ok(Segmented {
        pixels,
        high,
        parts,
        edge,
    })
}

/// Finds every object in a capture of the workspace (several objects on one table), best first
/// by score, at most `max_objects`. Same distance map and thresholds as [`locate`]; every
/// component holding a sure pixel seeds an object unless it lies within
/// [`LocateParams::scene_merge_gap_frac`] of the image diagonal of a better one and scores at
/// least [`LocateParams::merge_frac`] of it (then it is a part of that object). Objects smaller
/// than [`LocateParams::min_area_frac`] of the image or scoring under
/// [`LocateParams::scene_min_score_frac`] of the best are dropped. Components touching the frame
/// keep their score here (an overhead camera frames the whole table; the caller decides with
/// [`Located::touches_edge`]).
pub fn locate_all(
    image: &RgbImage,
    background: Background<'_>,
    params: &LocateParams,
    max_objects: usize,
) -> Result<Vec<Located>, LocateError> {
    let (width, height) = image.dimensions();
    let dist = distance_map(image, background, params)?;
    let (w, h) = (dist.width, dist.height);
    let high = otsu(&dist.values).max(params.min_threshold);
    let low = (params.low_frac * high).max(params.low_min);
    let candidates = Mask {
        width: w,
        height: h,
        bits: dist.values.iter().map(|&d| d > low).collect(),
    }
    .open(params.open_iters)
    .close(params.close_iters);
    let margin = ((params.edge_margin_frac * w.min(h) as f64) as usize).max(1);
    let mut comps: Vec<Component> = components(&candidates, &dist, high, margin)
        .into_iter()
        .filter(|c| c.sure && c.score > 0.0)
        .collect();
    comps.sort_by(|a, b| b.score.total_cmp(&a.score));
    let gap = params.scene_merge_gap_frac * (w as f64).hypot(h as f64);
    // Objects, each seeded by its best component (components come best first).
    struct Object {
        seg: Segmented,
        bbox: (usize, usize, usize, usize),
        score: f64,
    }
    let mut objects: Vec<Object> = Vec::new();
    for c in comps {
        let host = objects
            .iter()
            .position(|o| c.score >= params.merge_frac * o.score && box_gap(c.bbox, o.bbox) <= gap);
        match host {
            Some(i) => {
                let o = &mut objects[i];
                o.bbox = (
                    o.bbox.0.min(c.bbox.0),
                    o.bbox.1.min(c.bbox.1),
                    o.bbox.2.max(c.bbox.2),
                    o.bbox.3.max(c.bbox.3),
                );
                o.seg.pixels.extend(c.pixels);
                o.seg.parts += 1;
                o.seg.edge |= c.edge;
            }
            None => objects.push(Object {
                seg: Segmented {
                    pixels: c.pixels,
                    high,
                    parts: 1,
                    edge: c.edge,
                },
                bbox: c.bbox,
                score: c.score,
            }),
        }
    }
    let best = objects.first().map_or(0.0, |o| o.score);
    let min_area = (params.min_area_frac * (w * h) as f64).max(1.0);
    let mut found = Vec::new();
    for Object { seg, score, .. } in objects {
        if (seg.pixels.len() as f64) < min_area || score < params.scene_min_score_frac * best {
            continue;
        }
        found.push(measure(&seg, &dist, (width, height))?);
        if found.len() >= max_objects {
            break;
        }
    }
    if found.is_empty() {
        return Err(LocateError::NotFound(format!(
            "no region differs from the table by more than {high:.1} robust deviations"
        )));
    }
    Ok(found)
}

/// Area, centroid, box and principal axis of the mask, in the pixels of the original image.
fn measure(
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
        bbox_px: (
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

/// Folds an axis direction into (-π/2, π/2] (an axis has no head).
pub fn fold_half_turn(a: f64) -> f64 {
    use std::f64::consts::PI;
    if !a.is_finite() {
        return 0.0;
    }
    let mut a = a.rem_euclid(PI);
    if a > PI / 2.0 {
        a -= PI;
    }
    a
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use image::Rgb;
    use std::f64::consts::PI;

    /// A noisy-ish table (a deterministic ripple) with a dark bar drawn on it.
    fn table(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let ripple = ((x * 7 + y * 13) % 9) as u8;
            Rgb([180 + ripple, 150 + ripple, 120 + ripple])
        })
    }

    /// Draws a bar of half-length `len` and half-width `half` at `angle` around `(cx, cy)`.
    fn bar(img: &mut RgbImage, (cx, cy): (f64, f64), angle: f64, len: f64, half: f64) {
        let (c, s) = (angle.cos(), angle.sin());
        for (x, y, p) in img.enumerate_pixels_mut() {
            let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
            let along = dx * c + dy * s;
            let across = -dx * s + dy * c;
            if along.abs() <= len && across.abs() <= half {
                *p = Rgb([30, 30, 40]);
            }
        }
    }

    #[test]
    fn finds_a_bar_with_either_background() {
        let empty = table(320, 240);
        let mut img = empty.clone();
        bar(&mut img, (150.0, 110.0), 0.5, 60.0, 6.0);
        for bg in [Background::Border, Background::Reference(&empty)] {
            let l = locate(&img, bg, &LocateParams::default()).unwrap();
            assert!((l.centroid_px.0 - 150.0).abs() < 1.5, "{l:?}");
            assert!((l.centroid_px.1 - 110.0).abs() < 1.5, "{l:?}");
            assert!((l.angle_rad - 0.5).abs() < 0.03, "{l:?}");
            assert!(l.elongation > 4.0, "{l:?}");
            let (c, s) = (0.5f64.cos(), 0.5f64.sin());
            let (ex, ey) = (60.0 * c + 6.0 * s, 60.0 * s + 6.0 * c);
            let truth = (
                (150.0 - ex) as u32,
                (110.0 - ey) as u32,
                (150.0 + ex) as u32,
                (110.0 + ey) as u32,
            );
            assert!(iou(l.bbox_px, truth) > 0.85, "{l:?} vs {truth:?}");
            assert!(l.plausible(320, 240));
            assert!(l.confidence > 0.5 && !l.touches_edge);
        }
    }

    #[test]
    fn large_images_are_measured_in_their_own_pixels() {
        let empty = table(1280, 960);
        let mut img = empty.clone();
        bar(&mut img, (700.0, 300.0), -1.2, 200.0, 20.0);
        let l = locate(
            &img,
            Background::Reference(&empty),
            &LocateParams::default(),
        )
        .unwrap();
        assert!((l.centroid_px.0 - 700.0).abs() < 4.0, "{l:?}");
        assert!((l.centroid_px.1 - 300.0).abs() < 4.0, "{l:?}");
        assert!((l.angle_rad + 1.2).abs() < 0.03, "{l:?}");
        let area = 400.0 * 40.0;
        assert!((l.area_px - area).abs() < 0.1 * area, "{l:?}");
    }

    #[test]
    fn no_object_and_odd_inputs_are_errors_not_panics() {
        let p = LocateParams::default();
        for (w, h) in [(0, 0), (1, 1), (7, 100), (100, 3)] {
            let img = RgbImage::new(w, h);
            assert!(matches!(
                locate(&img, Background::Border, &p),
                Err(LocateError::TooSmall { .. })
            ));
        }
        let uniform = RgbImage::from_pixel(64, 48, Rgb([90, 90, 90]));
        assert!(matches!(
            locate(&uniform, Background::Border, &p),
            Err(LocateError::NotFound(_))
        ));
        assert!(matches!(
            locate(&uniform, Background::Reference(&uniform), &p),
            Err(LocateError::NotFound(_))
        ));
        let empty = table(64, 48);
        assert!(locate(&empty, Background::Reference(&empty), &p).is_err());
        let other = table(32, 48);
        assert!(matches!(
            locate(&empty, Background::Reference(&other), &p),
            Err(LocateError::BackgroundSize { .. })
        ));
        // Extreme parameters must not panic either.
        let wild = LocateParams {
            work_side: 0,
            border_frac: 10.0,
            open_iters: 50,
            close_iters: 50,
            min_area_frac: 2.0,
            ..LocateParams::default()
        };
        let mut img = table(40, 30);
        bar(&mut img, (20.0, 15.0), 0.0, 10.0, 3.0);
        let _ = locate(&img, Background::Border, &wild);
        // Tiny but valid.
        let mut small = table(8, 8);
        bar(&mut small, (4.0, 4.0), 0.0, 2.0, 1.0);
        let _ = locate(&small, Background::Border, &p);
        // Random noise.
        let noise = RgbImage::from_fn(50, 40, |x, y| {
            let v = (x.wrapping_mul(2_654_435_761) ^ y.wrapping_mul(40_503)) as u8;
            Rgb([v, v.wrapping_mul(3), v.wrapping_add(77)])
        });
        let _ = locate(&noise, Background::Border, &p);
    }

    #[test]
    fn median_background_removes_a_moving_object() {
        let empty = table(64, 48);
        let views: Vec<RgbImage> = (0..5)
            .map(|k| {
                let mut v = empty.clone();
                bar(&mut v, (10.0 + 10.0 * k as f64, 24.0), 0.0, 4.0, 4.0);
                v
            })
            .collect();
        let refs: Vec<&RgbImage> = views.iter().collect();
        assert_eq!(median_background(&refs).unwrap(), empty);
        assert!(median_background(&[]).is_err());
        let odd = table(10, 10);
        assert!(median_background(&[&empty, &odd]).is_err());
    }

    #[test]
    fn otsu_splits_two_groups() {
        let mut v = vec![1.0f32; 100];
        v.extend(std::iter::repeat_n(9.0f32, 50));
        let t = otsu(&v);
        assert!(t > 1.0 && t < 9.0, "{t}");
        assert_eq!(otsu(&[3.0; 10]), 3.0);
        assert!(otsu(&[]).is_infinite());
    }

    #[test]
    fn iou_and_angle_folding() {
        assert_eq!(iou((0, 0, 10, 10), (0, 0, 10, 10)), 1.0);
        assert!((iou((0, 0, 10, 10), (5, 0, 15, 10)) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(iou((0, 0, 10, 10), (20, 20, 30, 30)), 0.0);
        assert_eq!(iou((0, 0, 0, 0), (0, 0, 0, 0)), 0.0);
        assert!((fold_half_turn(PI) - 0.0).abs() < 1e-12);
        assert!((fold_half_turn(0.75 * PI) + 0.25 * PI).abs() < 1e-12);
        assert!((fold_half_turn(PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert_eq!(fold_half_turn(f64::NAN), 0.0);
    }
}
