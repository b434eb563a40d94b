//! Steps 3 and 4 of localisation: thresholds, morphology, 4-connected components, and which
//! components make the object (or, in a scene, each object).

use super::distance::DistanceMap;
use super::{LocateError, LocateParams};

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
pub(super) struct Segmented {
    pub(super) pixels: Vec<usize>,
    pub(super) high: f32,
    pub(super) parts: u32,
    pub(super) edge: bool,
}

/// The high threshold and the components of the cleaned candidate mask (step 3).
fn candidate_components(dist: &DistanceMap, p: &LocateParams) -> (f32, Vec<Component>) {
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
    (high, components(&candidates, dist, high, margin))
}

fn not_found(high: f32) -> LocateError {
    LocateError::NotFound(format!(
        "no region differs from the table by more than {high:.1} robust deviations"
    ))
}

/// The one object of a view: the best component and the parts that join it (step 4).
pub(super) fn segment(dist: &DistanceMap, p: &LocateParams) -> Result<Segmented, LocateError> {
    let (w, h) = (dist.width, dist.height);
    let (high, mut comps) = candidate_components(dist, p);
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
        .ok_or_else(|| not_found(high))?;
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

/// Every object of a scene (see [`super::locate_all`]), best first, as segmented pixels; an
/// error when none is left.
pub(super) fn scene(
    dist: &DistanceMap,
    params: &LocateParams,
) -> Result<Vec<Segmented>, LocateError> {
    let (w, h) = (dist.width, dist.height);
    let (high, comps) = candidate_components(dist, params);
    let mut comps: Vec<Component> = comps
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
    let found: Vec<Segmented> = objects
        .into_iter()
        .filter(|o| {
            (o.seg.pixels.len() as f64) >= min_area && o.score >= params.scene_min_score_frac * best
        })
        .map(|o| o.seg)
        .collect();
    if found.is_empty() {
        return Err(not_found(high));
    }
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn otsu_splits_two_groups() {
        let mut v = vec![1.0f32; 100];
        v.extend(std::iter::repeat_n(9.0f32, 50));
        let t = otsu(&v);
        assert!(t > 1.0 && t < 9.0, "{t}");
        assert_eq!(otsu(&[3.0; 10]), 3.0);
        assert!(otsu(&[]).is_infinite());
    }
}
