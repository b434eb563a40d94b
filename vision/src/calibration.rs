//! Camera-to-table calibration: a homography from image pixels to table metres.
//!
//! The table is a plane, so image pixels map onto it by a homography `H` (3×3, up to scale):
//! `(u, v, w)ᵀ = H · (x, y, 1)ᵀ`, table point `(u/w, v/w)`. [`Calibration::from_points`]
//! estimates it from four or more pairs (pixel, table point) by the normalised direct linear
//! transform: both point sets are moved to their centroid and scaled to a mean distance of √2,
//! each pair gives two linear equations in the nine entries of `H`, and the least-squares
//! solution with `|h| = 1` is the eigenvector of the smallest eigenvalue of `AᵀA` (Jacobi
//! rotations on the 9×9 matrix). Degenerate sets are refused: fewer than four pairs,
//! non-finite coordinates, all points on a line, no four points in general position (three of
//! four collinear, repeated points: the smallest two eigenvalues both vanish), a singular `H`,
//! or an `H` that sends some of the given pixels across the horizon.
//!
//! # File format
//!
//! A JSON object (unknown fields are refused):
//!
//! ```json
//! {
//!   "image_size": [320, 240],
//!   "points": [
//!     { "px": [0, 0], "table_m": [0.62, 0.30] },
//!     { "px": [320, 0], "table_m": [0.62, -0.30] },
//!     { "px": [320, 240], "table_m": [0.30, -0.26] },
//!     { "px": [0, 240], "table_m": [0.30, 0.26] }
//!   ],
//!   "note": "free text"
//! }
//! ```
//!
//! - `points`: at least four pairs; `px` is `[x, y]` in pixels of an image of `image_size`
//!   (x right, y down, `[0, 0]` the top-left corner of the top-left pixel); `table_m` is
//!   `[x, y]` in metres in the arm's base frame, on the table plane;
//! - `image_size` (optional): `[width, height]` of the image the pixels were measured on.
//!   Views of another size are mapped by scaling their pixels to it first (same camera, resized
//!   frames); without it, pixels are used as they are;
//! - `note` (optional): ignored.

use std::path::Path;

use urs_protocol::Pose;

use crate::locate::{fold_half_turn, Located};
#[cfg(test)]
use crate::region::RoiExt;

/// Why a calibration cannot be built or used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// The file cannot be read.
    #[error("calibration file {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// What went wrong.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a calibration (see the file format).
    #[error("calibration file {path}: {source}")]
    Parse {
        /// The file (`<json>` for text given directly).
        path: String,
        /// What went wrong.
        #[source]
        source: serde_json::Error,
    },
    /// The point pairs do not determine a homography.
    #[error("degenerate calibration: {0}")]
    Degenerate(String),
    /// A pixel maps to infinity (it lies on the image of the table's horizon).
    #[error("pixel ({0:.1}, {1:.1}) maps to no table point")]
    AtInfinity(f64, f64),
}

/// One reference point: where it is in the image and on the table.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointPair {
    /// `[x, y]`, pixels.
    pub px: [f64; 2],
    /// `[x, y]`, metres in the base frame.
    pub table_m: [f64; 2],
}

/// The calibration file (see the module documentation).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    /// Size of the image the pixels were measured on.
    #[serde(default)]
    pub image_size: Option<[u32; 2]>,
    /// The reference points.
    pub points: Vec<PointPair>,
    /// Free text.
    #[serde(default)]
    pub note: Option<String>,
}

/// A pixel-to-table homography.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    h: [[f64; 3]; 3],
    image_size: Option<(u32, u32)>,
    rms_m: f64,
    max_m: f64,
}

type Mat3 = [[f64; 3]; 3];

fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

fn det(m: &Mat3) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// Hartley normalisation: the similarity moving the points to their centroid at a mean
/// distance of √2, and its inverse.
fn normaliser(points: &[[f64; 2]]) -> Result<(Mat3, Mat3), CalibrationError> {
    let n = points.len() as f64;
    let cx = points.iter().map(|p| p[0]).sum::<f64>() / n;
    let cy = points.iter().map(|p| p[1]).sum::<f64>() / n;
    let mean = points
        .iter()
        .map(|p| (p[0] - cx).hypot(p[1] - cy))
        .sum::<f64>()
        / n;
    if !mean.is_finite() || mean <= 1e-12 * (1.0 + cx.abs() + cy.abs()) {
        return Err(CalibrationError::Degenerate("all points coincide".into()));
    }
    let s = std::f64::consts::SQRT_2 / mean;
    let t = [[s, 0.0, -s * cx], [0.0, s, -s * cy], [0.0, 0.0, 1.0]];
    let inv = [[1.0 / s, 0.0, cx], [0.0, 1.0 / s, cy], [0.0, 0.0, 1.0]];
    // All points on one line: the scatter matrix of the normalised points has rank one.
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in points {
        let (x, y) = (s * (p[0] - cx), s * (p[1] - cy));
        sxx += x * x;
        syy += y * y;
        sxy += x * y;
    }
    let spread = ((sxx - syy) * (sxx - syy) + 4.0 * sxy * sxy).sqrt();
    let small = 0.5 * (sxx + syy - spread);
    let large = 0.5 * (sxx + syy + spread);
    if small <= 1e-9 * large {
        return Err(CalibrationError::Degenerate(
            "all points lie on one line".into(),
        ));
    }
    Ok((t, inv))
}

fn apply(m: &Mat3, p: [f64; 2]) -> [f64; 3] {
    [
        m[0][0] * p[0] + m[0][1] * p[1] + m[0][2],
        m[1][0] * p[0] + m[1][1] * p[1] + m[1][2],
        m[2][0] * p[0] + m[2][1] * p[1] + m[2][2],
    ]
}

/// Eigen-decomposition of a symmetric matrix by cyclic Jacobi rotations: eigenvalues and the
/// matching eigenvectors (as columns of the second result).
fn jacobi_eigen<const N: usize>(mut a: [[f64; N]; N]) -> ([f64; N], [[f64; N]; N]) {
    let mut v = [[0.0; N]; N];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let norm: f64 = a.iter().flatten().map(|x| x * x).sum();
    for _sweep in 0..100 {
        let off: f64 = (0..N)
            .flat_map(|i| (0..N).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        if off <= 1e-30 * norm || off == 0.0 {
            break;
        }
        for p in 0..N {
            for q in p + 1..N {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in a.iter_mut() {
                    let (kp, kq) = (row[p], row[q]);
                    row[p] = c * kp - s * kq;
                    row[q] = s * kp + c * kq;
                }
                let (rp, rq) = (a[p], a[q]);
                a[p] = std::array::from_fn(|k| c * rp[k] - s * rq[k]);
                a[q] = std::array::from_fn(|k| s * rp[k] + c * rq[k]);
                for row in v.iter_mut() {
                    let (kp, kq) = (row[p], row[q]);
                    row[p] = c * kp - s * kq;
                    row[q] = s * kp + c * kq;
                }
            }
        }
    }
    let mut values = [0.0; N];
    for (i, val) in values.iter_mut().enumerate() {
        *val = a[i][i];
    }
    (values, v)
}

impl Calibration {
    /// Estimates the homography from `(pixel, table point)` pairs; `image_size` is the size of
    /// the image the pixels were measured on, if known.
    pub fn from_points(
        pairs: &[PointPair],
        image_size: Option<(u32, u32)>,
    ) -> Result<Calibration, CalibrationError> {
        if pairs.len() < 4 {
            return Err(CalibrationError::Degenerate(format!(
                "{} point pairs; a homography needs at least 4",
                pairs.len()
            )));
        }
        if pairs
            .iter()
            .any(|p| p.px.iter().chain(&p.table_m).any(|v| !v.is_finite()))
        {
            return Err(CalibrationError::Degenerate(
                "a coordinate is not a finite number".into(),
            ));
        }
        if let Some((w, h)) = image_size {
            if w == 0 || h == 0 {
                return Err(CalibrationError::Degenerate(format!("image size {w}x{h}")));
            }
        }
        let img: Vec<[f64; 2]> = pairs.iter().map(|p| p.px).collect();
        let tab: Vec<[f64; 2]> = pairs.iter().map(|p| p.table_m).collect();
        let (ti, _) = normaliser(&img)?;
        let (tt, tt_inv) = normaliser(&tab)?;
        let mut ata = [[0.0f64; 9]; 9];
        for (p, q) in img.iter().zip(&tab) {
            let a = apply(&ti, *p);
            let b = apply(&tt, *q);
            let (x, y) = (a[0], a[1]);
            let (u, v) = (b[0], b[1]);
            let rows = [
                [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u],
                [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v],
            ];
            for r in &rows {
                for i in 0..9 {
                    for j in 0..9 {
                        ata[i][j] += r[i] * r[j];
                    }
                }
            }
        }
        let (values, vectors) = jacobi_eigen(ata);
        let mut order: Vec<usize> = (0..9).collect();
        order.sort_by(|&i, &j| values[i].total_cmp(&values[j]));
        let (smallest, second, largest) = (values[order[0]], values[order[1]], values[order[8]]);
        if second.is_nan() || second <= 1e-10 * largest {
            return Err(CalibrationError::Degenerate(
                "no four points in general position (three of four on a line, or repeated \
                 points): the homography is not determined"
                    .into(),
            ));
        }
        let _ = smallest;
        let k = order[0];
        let hn = [
            [vectors[0][k], vectors[1][k], vectors[2][k]],
            [vectors[3][k], vectors[4][k], vectors[5][k]],
            [vectors[6][k], vectors[7][k], vectors[8][k]],
        ];
        if det(&hn).abs() < 1e-9 {
            return Err(CalibrationError::Degenerate(
                "the fitted homography is singular (the points cannot come from one plane seen \
                 by one camera)"
                    .into(),
            ));
        }
        let mut h = mul(&tt_inv, &mul(&hn, &ti));
        // Scale so that h33 (or the largest entry) is 1 and the given pixels have w > 0.
        let scale = if h[2][2].abs() > 1e-12 {
            h[2][2]
        } else {
            h.iter()
                .flatten()
                .copied()
                .max_by(|a, b| a.abs().total_cmp(&b.abs()))
                .unwrap_or(1.0)
        };
        for v in h.iter_mut().flatten() {
            *v /= scale;
        }
        let ws: Vec<f64> = img.iter().map(|p| apply(&h, *p)[2]).collect();
        if ws.iter().all(|w| *w < 0.0) {
            for v in h.iter_mut().flatten() {
                *v = -*v;
            }
        } else if ws.iter().any(|w| *w <= 0.0) {
            return Err(CalibrationError::Degenerate(
                "the fitted homography sends some reference pixels across the horizon".into(),
            ));
        }
        let mut cal = Calibration {
            h,
            image_size,
            rms_m: 0.0,
            max_m: 0.0,
        };
        let mut sq = 0.0;
        for (p, q) in img.iter().zip(&tab) {
            let (u, v) = cal.map_raw(p[0], p[1])?;
            let e = (u - q[0]).hypot(v - q[1]);
            sq += e * e;
            cal.max_m = cal.max_m.max(e);
        }
        cal.rms_m = (sq / img.len() as f64).sqrt();
        Ok(cal)
    }

    /// Parses a calibration from the JSON of the file format.
    pub fn from_json(text: &str) -> Result<Calibration, CalibrationError> {
        let file: CalibrationFile =
            serde_json::from_str(text).map_err(|source| CalibrationError::Parse {
                path: "<json>".into(),
                source,
            })?;
        Calibration::from_points(&file.points, file.image_size.map(|[w, h]| (w, h)))
    }

    /// Loads a calibration file.
    pub fn load(path: &Path) -> Result<Calibration, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Calibration::from_json(&text).map_err(|e| match e {
            CalibrationError::Parse { source, .. } => CalibrationError::Parse {
                path: path.display().to_string(),
                source,
            },
            other => other,
        })
    }

    /// The homography, normalised to `h33 = 1` where it can be.
    pub fn homography(&self) -> [[f64; 3]; 3] {
        self.h
    }

    /// Size of the image the calibration was measured on, if given.
    pub fn image_size(&self) -> Option<(u32, u32)> {
        self.image_size
    }

    /// Root-mean-square distance between the mapped reference pixels and their table points,
    /// metres (0 for four exact points; larger for noisy or inconsistent ones).
    pub fn rms_error_m(&self) -> f64 {
        self.rms_m
    }

    /// The largest such distance, metres.
    pub fn max_error_m(&self) -> f64 {
        self.max_m
    }

    fn map_raw(&self, x: f64, y: f64) -> Result<(f64, f64), CalibrationError> {
        let [u, v, w] = apply(&self.h, [x, y]);
        if !w.is_finite() || w.abs() <= 1e-12 || !u.is_finite() || !v.is_finite() {
            return Err(CalibrationError::AtInfinity(x, y));
        }
        Ok((u / w, v / w))
    }

    /// Maps a pixel of an image of the calibration's size to table metres `(x_m, y_m)`.
    pub fn map(&self, px: (f64, f64)) -> Result<(f64, f64), CalibrationError> {
        self.map_raw(px.0, px.1)
    }

    /// Maps a pixel of a `width`×`height` view: scaled to the calibration's image size first
    /// when it has one.
    pub fn map_in_view(
        &self,
        px: (f64, f64),
        (width, height): (u32, u32),
    ) -> Result<(f64, f64), CalibrationError> {
        let (sx, sy) = self.view_scale(width, height);
        self.map_raw(px.0 * sx, px.1 * sy)
    }

    fn view_scale(&self, width: u32, height: u32) -> (f64, f64) {
        match self.image_size {
            Some((iw, ih)) if width > 0 && height > 0 => (
                f64::from(iw) / f64::from(width),
                f64::from(ih) / f64::from(height),
            ),
            _ => (1.0, 1.0),
        }
    }

    /// Direction on the table, in (-π/2, π/2] from the base x axis towards y, of an image axis
    /// through `px` at `angle_rad` (from image +x towards +y) in a `width`×`height` view.
    pub fn axis_yaw(
        &self,
        px: (f64, f64),
        angle_rad: f64,
        view: (u32, u32),
    ) -> Result<f64, CalibrationError> {
        // A short step each way along the axis: the homography is locally affine.
        let step = 2.0;
        let (c, s) = (angle_rad.cos() * step, angle_rad.sin() * step);
        let a = self.map_in_view((px.0 - c, px.1 - s), view)?;
        let b = self.map_in_view((px.0 + c, px.1 + s), view)?;
        Ok(fold_half_turn((b.1 - a.1).atan2(b.0 - a.0)))
    }

    /// The pick pose of a located object in a `width`×`height` view: the mapped centroid at
    /// height `table_z_m`, and as yaw the table direction in which a parallel gripper's jaws
    /// close, i.e. across the object's principal axis (the axis turned by 90°, folded into
    /// (-π/2, π/2]).
    pub fn pick_pose(
        &self,
        located: &Located,
        view: (u32, u32),
        table_z_m: f64,
    ) -> Result<Pose, CalibrationError> {
        let (x_m, y_m) = self.map_in_view(located.centroid_px, view)?;
        let axis = self.axis_yaw(located.centroid_px, located.angle_rad, view)?;
        Ok(Pose {
            x_m,
            y_m,
            z_m: table_z_m,
            yaw_rad: fold_half_turn(axis + std::f64::consts::FRAC_PI_2),
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn known() -> Mat3 {
        // A tilted camera: perspective terms, rotation, scale to metres, offset.
        [
            [1.2e-4, -1.9e-3, 0.62],
            [-1.8e-3, -1.1e-4, 0.31],
            [2.0e-4, 1.5e-4, 1.0],
        ]
    }

    fn project(h: &Mat3, p: [f64; 2]) -> [f64; 2] {
        let [u, v, w] = apply(h, p);
        [u / w, v / w]
    }

    fn pairs_of(h: &Mat3, pixels: &[[f64; 2]]) -> Vec<PointPair> {
        pixels
            .iter()
            .map(|&px| PointPair {
                px,
                table_m: project(h, px),
            })
            .collect()
    }

    #[test]
    fn four_exact_points_recover_the_homography() {
        let h = known();
        let pairs = pairs_of(
            &h,
            &[[0.0, 0.0], [320.0, 0.0], [320.0, 240.0], [0.0, 240.0]],
        );
        let cal = Calibration::from_points(&pairs, Some((320, 240))).unwrap();
        let got = cal.homography();
        for i in 0..3 {
            for j in 0..3 {
                let tol = 1e-9 * (1.0 + h[i][j].abs());
                assert!((got[i][j] - h[i][j]).abs() < tol, "{got:?} vs {h:?}");
            }
        }
        assert!(cal.rms_error_m() < 1e-12);
        for p in [[17.0, 33.0], [160.0, 120.0], [301.5, 222.25]] {
            let (x, y) = cal.map((p[0], p[1])).unwrap();
            let want = project(&h, p);
            assert!((x - want[0]).abs() < 1e-12 && (y - want[1]).abs() < 1e-12);
        }
    }

    #[test]
    fn noisy_points_fit_in_the_least_squares_sense() {
        let h = known();
        let mut pixels = Vec::new();
        for i in 0..5 {
            for j in 0..4 {
                pixels.push([10.0 + 75.0 * f64::from(i), 15.0 + 70.0 * f64::from(j)]);
            }
        }
        let mut pairs = pairs_of(&h, &pixels);
        // ±1 mm of deterministic "measurement" noise.
        for (k, p) in pairs.iter_mut().enumerate() {
            let a = (k as f64 * 2.399).sin();
            let b = (k as f64 * 1.113).cos();
            p.table_m[0] += 1e-3 * a;
            p.table_m[1] += 1e-3 * b;
        }
        let cal = Calibration::from_points(&pairs, None).unwrap();
        assert!(cal.rms_error_m() < 1.2e-3, "{}", cal.rms_error_m());
        assert!(cal.rms_error_m() > 1e-5, "noise is not fitted away");
        // Away from the reference points the fit stays close to the truth.
        for p in [[40.0, 40.0], [160.0, 120.0], [280.0, 200.0]] {
            let (x, y) = cal.map((p[0], p[1])).unwrap();
            let want = project(&h, p);
            assert!((x - want[0]).hypot(y - want[1]) < 1.5e-3, "{p:?}");
        }
    }

    #[test]
    fn degenerate_sets_are_refused() {
        let h = known();
        let cases: Vec<(&str, Vec<[f64; 2]>)> = vec![
            ("three points", vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
            (
                "all on a line",
                vec![
                    [0.0, 0.0],
                    [10.0, 10.0],
                    [20.0, 20.0],
                    [30.0, 30.0],
                    [40.0, 40.0],
                ],
            ),
            (
                "three of four on a line",
                vec![[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [50.0, 80.0]],
            ),
            (
                "repeated point",
                vec![[0.0, 0.0], [0.0, 0.0], [100.0, 0.0], [0.0, 100.0]],
            ),
            ("one point four times", vec![[5.0, 5.0]; 4]),
        ];
        for (what, pixels) in cases {
            let pairs = pairs_of(&h, &pixels);
            let r = Calibration::from_points(&pairs, None);
            assert!(
                matches!(r, Err(CalibrationError::Degenerate(_))),
                "{what}: {r:?}"
            );
        }
        let mut pairs = pairs_of(&h, &[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]);
        pairs[2].table_m[0] = f64::NAN;
        assert!(Calibration::from_points(&pairs, None).is_err());
        // The table side collapsed to a line while the pixels are spread.
        let flat: Vec<PointPair> = [[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]]
            .iter()
            .enumerate()
            .map(|(k, &px)| PointPair {
                px,
                table_m: [0.1 * k as f64, 0.0],
            })
            .collect();
        assert!(Calibration::from_points(&flat, None).is_err());
    }

    #[test]
    fn json_format_and_views_of_another_size() {
        let text = r#"{
            "image_size": [320, 240],
            "points": [
                { "px": [0, 0], "table_m": [0.6, 0.3] },
                { "px": [320, 0], "table_m": [0.6, -0.3] },
                { "px": [320, 240], "table_m": [0.3, -0.3] },
                { "px": [0, 240], "table_m": [0.3, 0.3] }
            ],
            "note": "affine, for the test"
        }"#;
        let cal = Calibration::from_json(text).unwrap();
        let (x, y) = cal.map((160.0, 120.0)).unwrap();
        assert!((x - 0.45).abs() < 1e-12 && y.abs() < 1e-12);
        // A 640x480 view of the same camera.
        let (x, y) = cal.map_in_view((640.0, 0.0), (640, 480)).unwrap();
        assert!((x - 0.6).abs() < 1e-12 && (y + 0.3).abs() < 1e-12);
        // Image +x is table -y: an object lying along image x lies along table y, and the
        // jaws close along table x.
        let l = Located {
            centroid_px: (160.0, 120.0),
            angle_rad: 0.0,
            elongation: 5.0,
            bbox_px: urs_protocol::Roi::from_corners(140, 115, 180, 125),
            area_px: 300.0,
            confidence: 0.9,
            touches_edge: false,
            parts: 1,
        };
        let yaw = cal
            .axis_yaw(l.centroid_px, l.angle_rad, (320, 240))
            .unwrap();
        assert!(
            (yaw.abs() - std::f64::consts::FRAC_PI_2).abs() < 1e-9,
            "{yaw}"
        );
        let pose = cal.pick_pose(&l, (320, 240), 0.02).unwrap();
        assert!(pose.yaw_rad.abs() < 1e-9 && (pose.z_m - 0.02).abs() < 1e-12);
        assert!(Calibration::from_json("{\"points\": []}").is_err());
        assert!(Calibration::from_json("{\"points\": [], \"bogus\": 1}").is_err());
        assert!(Calibration::from_json("not json").is_err());
    }

    #[test]
    fn the_example_file_covers_the_table_region() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/calibration.example.json");
        let cal = Calibration::load(&path).unwrap();
        assert_eq!(cal.image_size(), Some((320, 240)));
        assert!(cal.rms_error_m() < 1e-3, "{}", cal.rms_error_m());
        for px in [
            (0.0, 0.0),
            (320.0, 0.0),
            (320.0, 240.0),
            (0.0, 240.0),
            (160.0, 120.0),
        ] {
            let (x, y) = cal.map(px).unwrap();
            assert!(
                (0.29..=0.63).contains(&x) && (-0.31..=0.31).contains(&y),
                "{px:?}: {x} {y}"
            );
        }
        assert!(Calibration::load(Path::new("/nonexistent/cal.json")).is_err());
    }

    #[test]
    fn jacobi_diagonalises() {
        let a = [[4.0, 1.0, 2.0], [1.0, 3.0, 0.5], [2.0, 0.5, 5.0]];
        let (vals, vecs) = jacobi_eigen(a);
        for k in 0..3 {
            for i in 0..3 {
                let av: f64 = (0..3).map(|j| a[i][j] * vecs[j][k]).sum();
                assert!((av - vals[k] * vecs[i][k]).abs() < 1e-10);
            }
        }
    }
}
