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

mod background;
mod distance;
mod measure;
mod segment;

use std::collections::BTreeMap;

use image::RgbImage;
use urs_protocol::Roi;

#[cfg(test)]
use crate::region::RoiExt;
pub use crate::region::{iou, square_region, CROP_MARGIN};
pub use background::median_background;
use distance::distance_map;
use measure::measure;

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
    /// Bounding box.
    pub bbox_px: Roi,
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
        let (bw, bh) = (
            f64::from(self.bbox_px.width),
            f64::from(self.bbox_px.height),
        );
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

/// The square crop around the object of one view (see [`square_region`], margin
/// [`CROP_MARGIN`]), or `None` when nothing plausible is found.
pub fn object_region(
    img: &RgbImage,
    background: Background<'_>,
    params: &LocateParams,
) -> Option<Roi> {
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
) -> Vec<Option<Roi>> {
    let mut medians: BTreeMap<(u32, u32), RgbImage> = BTreeMap::new();
    if reference.is_none() && median {
        let mut by_size: BTreeMap<(u32, u32), Vec<&RgbImage>> = BTreeMap::new();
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

/// The smallest side [`locate`] accepts, pixels.
pub const MIN_SIDE: u32 = 8;

/// Finds the object in a view. See the module documentation for the method.
pub fn locate(
    image: &RgbImage,
    background: Background<'_>,
    params: &LocateParams,
) -> Result<Located, LocateError> {
    let (width, height) = image.dimensions();
    let dist = distance_map(image, background, params)?;
    let mask = segment::segment(&dist, params)?;
    measure(&mask, &dist, (width, height))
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
    let mut found = Vec::new();
    for seg in segment::scene(&dist, params)? {
        found.push(measure(&seg, &dist, (width, height))?);
        if found.len() >= max_objects {
            break;
        }
    }
    Ok(found)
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
            let truth = Roi::from_corners(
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
    fn angle_folding() {
        assert!((fold_half_turn(PI) - 0.0).abs() < 1e-12);
        assert!((fold_half_turn(0.75 * PI) + 0.25 * PI).abs() < 1e-12);
        assert!((fold_half_turn(PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert_eq!(fold_half_turn(f64::NAN), 0.0);
    }
}
