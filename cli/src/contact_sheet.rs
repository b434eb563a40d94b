//! The demo's contact sheet: one PNG with one row per bin, a thumbnail of each object's first
//! view, labelled with its true class and the decision's confidence, so the sort can be seen at
//! a glance. An object whose true class is not its bin's most common one has a red frame.
//!
//! [`layout`] places the cells (pure arithmetic, tested); [`render`] draws them with DejaVu Sans
//! (embedded: no system font needed).

use std::collections::BTreeMap;
use std::path::Path;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use anyhow::Context;
use image::{Rgb, RgbImage};

/// Side of a thumbnail's square, pixels (the view is fitted inside, aspect kept).
pub const THUMB: u32 = 112;
/// Space around every cell and the sheet's margin, pixels.
pub const PAD: u32 = 6;
/// Height of a cell's two label lines below its thumbnail, pixels.
pub const LABEL_H: u32 = 34;
/// Width of the column that names each row's bin, pixels.
pub const BIN_COLUMN: u32 = 88;
/// Height of the title band, pixels.
pub const HEADER_H: u32 = 40;
/// Width of one cell.
pub const CELL_W: u32 = THUMB + 2 * PAD;
/// Height of one row: `height = HEADER_H + rows * ROW_H + PAD`.
pub const ROW_H: u32 = THUMB + LABEL_H + 2 * PAD;

/// One object on the sheet.
#[derive(Debug, Clone)]
pub struct Entry {
    /// Bin the decision chose.
    pub bin: u32,
    /// Object id.
    pub object: u32,
    /// True class, when the source gives one.
    pub class: Option<String>,
    /// Confidence of the assignment.
    pub confidence: f64,
}

/// Where everything goes: one row per bin (ascending), objects in id order within a row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    /// The bins, one per row, top to bottom.
    pub bins: Vec<u32>,
    /// Per row, the indices into the entries, left to right.
    pub rows: Vec<Vec<usize>>,
    /// Sheet width, pixels.
    pub width: u32,
    /// Sheet height, pixels.
    pub height: u32,
}

impl Layout {
    /// The top-left corner of the thumbnail of `col` in `row`.
    pub fn cell_origin(row: usize, col: usize) -> (u32, u32) {
        (
            BIN_COLUMN + col as u32 * CELL_W + PAD,
            HEADER_H + row as u32 * ROW_H + PAD,
        )
    }
}

/// Places `entries`: a row for every bin that has an object.
pub fn layout(entries: &[Entry]) -> Layout {
    let mut by_bin: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for (i, e) in entries.iter().enumerate() {
        by_bin.entry(e.bin).or_default().push(i);
    }
    for row in by_bin.values_mut() {
        row.sort_by_key(|&i| entries[i].object);
    }
    let columns = by_bin.values().map(Vec::len).max().unwrap_or(0).max(1) as u32;
    let (bins, rows): (Vec<u32>, Vec<Vec<usize>>) = by_bin.into_iter().unzip();
    Layout {
        width: (BIN_COLUMN + columns * CELL_W + PAD).max(480),
        height: HEADER_H + rows.len() as u32 * ROW_H + PAD,
        bins,
        rows,
    }
}

/// Each bin's most common true class (ties: the first in name order), for the red frames.
fn majority(entries: &[Entry], layout: &Layout) -> Vec<Option<String>> {
    layout
        .rows
        .iter()
        .map(|row| {
            let mut count: BTreeMap<&str, usize> = BTreeMap::new();
            for &i in row {
                if let Some(c) = entries[i].class.as_deref() {
                    *count.entry(c).or_default() += 1;
                }
            }
            let best = count.values().copied().max()?;
            count
                .into_iter()
                .find(|(_, n)| *n == best)
                .map(|(c, _)| c.to_string())
        })
        .collect()
}

const BACKGROUND: Rgb<u8> = Rgb([250, 250, 250]);
const THUMB_BACKGROUND: Rgb<u8> = Rgb([225, 225, 225]);
const INK: Rgb<u8> = Rgb([30, 30, 30]);
const GREY_INK: Rgb<u8> = Rgb([100, 100, 100]);
const MISMATCH: Rgb<u8> = Rgb([210, 40, 40]);

/// Draws the sheet: `title` on top, each entry's `thumbs[i]` (its first view; `None`: a grey
/// square) in its cell.
pub fn render(
    title: &str,
    entries: &[Entry],
    thumbs: &[Option<RgbImage>],
) -> anyhow::Result<RgbImage> {
    let font = FontRef::try_from_slice(dejavu::sans::regular())
        .context("the embedded DejaVu Sans font does not parse")?;
    let bold = FontRef::try_from_slice(dejavu::sans::bold())
        .context("the embedded DejaVu Sans Bold font does not parse")?;
    let lay = layout(entries);
    let mut img = RgbImage::from_pixel(lay.width, lay.height, BACKGROUND);
    draw_text(&mut img, &bold, 16.0, PAD as i32, 26, INK, title);
    let majority = majority(entries, &lay);
    for (r, row) in lay.rows.iter().enumerate() {
        let (_, y0) = Layout::cell_origin(r, 0);
        let y_label = y0 as i32 + 20;
        draw_text(
            &mut img,
            &bold,
            15.0,
            PAD as i32,
            y_label,
            INK,
            &format!("bin {}", lay.bins[r]),
        );
        let n = row.len();
        draw_text(
            &mut img,
            &font,
            12.0,
            PAD as i32,
            y_label + 18,
            GREY_INK,
            &format!("{n} object{}", if n == 1 { "" } else { "s" }),
        );
        for (c, &i) in row.iter().enumerate() {
            let e = &entries[i];
            let (x, y) = Layout::cell_origin(r, c);
            fill(&mut img, x, y, THUMB, THUMB, THUMB_BACKGROUND);
            if let Some(Some(t)) = thumbs.get(i) {
                let fitted = fit(t, THUMB);
                let (dx, dy) = ((THUMB - fitted.width()) / 2, (THUMB - fitted.height()) / 2);
                image::imageops::replace(&mut img, &fitted, i64::from(x + dx), i64::from(y + dy));
            }
            let odd = match (&e.class, &majority[r]) {
                (Some(c), Some(m)) => c != m,
                _ => false,
            };
            if odd {
                frame(&mut img, x, y, THUMB, THUMB, 3, MISMATCH);
            }
            let class = e.class.as_deref().unwrap_or("?");
            let ty = (y + THUMB) as i32 + 14;
            draw_text(
                &mut img,
                &bold,
                12.0,
                x as i32,
                ty,
                if odd { MISMATCH } else { INK },
                class,
            );
            draw_text(
                &mut img,
                &font,
                11.0,
                x as i32,
                ty + 15,
                GREY_INK,
                &format!("#{} conf {:.2}", e.object, e.confidence),
            );
        }
    }
    Ok(img)
}

/// Renders the sheet and writes it as PNG to `path`.
pub fn write(
    path: &Path,
    title: &str,
    entries: &[Entry],
    thumbs: &[Option<RgbImage>],
) -> anyhow::Result<()> {
    let img = render(title, entries, thumbs)?;
    img.save(path)
        .with_context(|| format!("writing the contact sheet {}", path.display()))
}

/// `img` scaled to fit a `side` x `side` square, aspect kept.
fn fit(img: &RgbImage, side: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 {
        return RgbImage::new(1, 1);
    }
    let s = f64::from(side) / f64::from(w.max(h));
    let nw = ((f64::from(w) * s).round() as u32).clamp(1, side);
    let nh = ((f64::from(h) * s).round() as u32).clamp(1, side);
    image::imageops::resize(img, nw, nh, image::imageops::FilterType::Triangle)
}

fn fill(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, colour: Rgb<u8>) {
    for yy in y..(y + h).min(img.height()) {
        for xx in x..(x + w).min(img.width()) {
            img.put_pixel(xx, yy, colour);
        }
    }
}

fn frame(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, t: u32, colour: Rgb<u8>) {
    fill(img, x, y, w, t, colour);
    fill(img, x, y + h - t, w, t, colour);
    fill(img, x, y, t, h, colour);
    fill(img, x + w - t, y, t, h, colour);
}

/// Draws `text` with its baseline at `y`, starting at `x`, blending by glyph coverage.
pub(crate) fn draw_text(
    img: &mut RgbImage,
    font: &FontRef<'_>,
    size: f32,
    x: i32,
    y: i32,
    colour: Rgb<u8>,
    text: &str,
) {
    let scaled = font.as_scaled(PxScale::from(size));
    let mut caret = x as f32;
    let mut last = None;
    for ch in text.chars() {
        let id = scaled.glyph_id(ch);
        if let Some(prev) = last {
            caret += scaled.kern(prev, id);
        }
        let glyph = id.with_scale_and_position(size, ab_glyph::point(caret, y as f32));
        caret += scaled.h_advance(id);
        last = Some(id);
        let Some(outline) = font.outline_glyph(glyph) else {
            continue; // a space
        };
        let bounds = outline.px_bounds();
        outline.draw(|gx, gy, coverage| {
            let px = bounds.min.x as i32 + gx as i32;
            let py = bounds.min.y as i32 + gy as i32;
            if px < 0 || py < 0 || px >= img.width() as i32 || py >= img.height() as i32 {
                return;
            }
            let a = coverage.clamp(0.0, 1.0);
            let p = img.get_pixel_mut(px as u32, py as u32);
            for k in 0..3 {
                p.0[k] = (f32::from(p.0[k]) * (1.0 - a) + f32::from(colour.0[k]) * a).round() as u8;
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 28 objects in 7 bins of 4, as the sample sorts; one object in a bin of another class.
    fn sample_like() -> Vec<Entry> {
        let classes = ["allen", "clamp", "driver", "flat", "pen", "screw", "usb"];
        (0..28u32)
            .map(|i| Entry {
                bin: i % 7,
                object: i,
                class: Some(classes[((i + u32::from(i == 27)) % 7) as usize].to_string()),
                confidence: 0.9,
            })
            .collect()
    }

    #[test]
    fn one_row_per_bin_in_object_order() {
        let entries = sample_like();
        let lay = layout(&entries);
        assert_eq!(lay.rows.len(), 7);
        assert_eq!(lay.bins, (0..7).collect::<Vec<_>>());
        assert!(lay.rows.iter().all(|r| r.len() == 4));
        assert_eq!(lay.rows[0], vec![0, 7, 14, 21]);
        assert_eq!(lay.height, HEADER_H + 7 * ROW_H + PAD);
        assert_eq!(lay.width, BIN_COLUMN + 4 * CELL_W + PAD);
        // Bins are rows even when their ids skip.
        let gaps: Vec<Entry> = entries.iter().filter(|e| e.bin != 3).cloned().collect();
        assert_eq!(layout(&gaps).bins, vec![0, 1, 2, 4, 5, 6]);
        assert_eq!(layout(&[]).rows.len(), 0);
    }

    #[test]
    fn the_sheet_has_its_layout_size_thumbnails_and_text() {
        let entries = sample_like();
        let thumbs: Vec<Option<RgbImage>> = (0..entries.len())
            .map(|i| Some(RgbImage::from_pixel(200, 100 + i as u32, Rgb([0, 0, 200]))))
            .collect();
        let img = render("urs demo", &entries, &thumbs).unwrap();
        let lay = layout(&entries);
        assert_eq!(img.dimensions(), (lay.width, lay.height));
        // A thumbnail's centre is the view's blue.
        let (x, y) = Layout::cell_origin(0, 0);
        assert_eq!(
            *img.get_pixel(x + THUMB / 2, y + THUMB / 2),
            Rgb([0, 0, 200])
        );
        // The odd one out (object 27, bin 6) is framed red; its neighbours are not.
        let (x, y) = Layout::cell_origin(6, 3);
        assert_eq!(*img.get_pixel(x + 1, y + THUMB / 2), MISMATCH);
        let (x, y) = Layout::cell_origin(6, 2);
        assert_ne!(*img.get_pixel(x + 1, y + THUMB / 2), MISMATCH);
        // Text was drawn: the bin column has dark pixels in every row.
        for r in 0..7 {
            let (_, y) = Layout::cell_origin(r, 0);
            let dark = (0..BIN_COLUMN)
                .flat_map(|x| (y..y + 40).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0[0] < 120)
                .count();
            assert!(dark > 20, "row {r}: {dark} dark pixels");
        }
    }
}
