//! The human side of a report: a Markdown table laid out like the paper's, with the paper's
//! figures beside ours, and PNG plots drawn with plotters.

use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;

use crate::{ClassReport, EvalError, Heatmap, Report, ToolReport};

/// The paper's Xception figures on the tool dataset (BLC1..5): single view AC NMI, purity;
/// KMeans NMI; MVEC NMI, purity (Guérin et al., as collected in `../shared/REFERENCE.md` §2).
pub const PAPER_SINGLE_NMI: [f64; 5] = [0.86, 0.90, 0.84, 0.69, 0.83];
/// Single view AC purity.
pub const PAPER_SINGLE_PURITY: [f64; 5] = [0.85, 0.90, 0.85, 0.69, 0.81];
/// Single view KMeans NMI.
pub const PAPER_KMEANS_NMI: [f64; 5] = [0.84, 0.87, 0.82, 0.66, 0.80];
/// MVEC NMI, N = 1000.
pub const PAPER_MVEC_NMI: [f64; 5] = [0.95, 1.00, 0.95, 0.84, 0.95];
/// MVEC purity.
pub const PAPER_MVEC_PURITY: [f64; 5] = [0.96, 1.00, 0.96, 0.82, 0.96];
/// Brightness on BLC2, very dark .. very bright: single view NMI, then MVEC NMI.
pub const PAPER_BRIGHTNESS: [[f64; 5]; 2] = [
    [0.77, 0.88, 0.90, 0.84, 0.73],
    [0.91, 1.00, 1.00, 0.96, 0.84],
];
/// The paper's literature table, COIL-100 (not COIL-20): NMI, purity.
pub const PAPER_COIL100: (f64, f64) = (0.951, 0.882);

/// Index 0..4 of a `conditionsB` folder, B = 1..5.
fn paper_index(condition: &str) -> Option<usize> {
    let b: usize = condition.strip_prefix("conditions")?.parse().ok()?;
    (1..=5).contains(&b).then(|| b - 1)
}

fn paper(values: &[f64; 5], condition: &str) -> String {
    paper_index(condition).map_or("–".into(), |i| format!("{:.2}", values[i]))
}

/// The Markdown of a report.
pub fn markdown(report: &Report) -> String {
    match report {
        Report::Tool(r) => markdown_tool(r),
        Report::Classes(r) => markdown_classes(r),
    }
}

fn header(out: &mut String, dataset: &str, model: &crate::ModelInfo, cfg: &crate::EvalConfig) {
    let _ = writeln!(out, "# urs eval: {dataset}\n");
    let _ = writeln!(
        out,
        "Model `{}` ({}x{}, {}-d, sha256 `{}`); crop {}, flip {}, sqrt {}, L2 {}, linkage {}, consensus linkage {}; \
         {} single-view problems, MVEC N = {} x {} seeds, seed {}.\n",
        model.name,
        model.input_size,
        model.input_size,
        model.feature_dim,
        &model.sha256[..model.sha256.len().min(12)],
        cfg.crop.as_str(),
        cfg.flip,
        cfg.sqrt,
        cfg.l2,
        cfg.linkage,
        cfg.consensus_linkage,
        cfg.problems,
        cfg.partitions,
        cfg.seeds,
        cfg.seed
    );
}

fn markdown_tool(r: &ToolReport) -> String {
    let mut out = String::new();
    header(&mut out, &r.dataset, &r.model, &r.config);
    let names: Vec<&String> = r.conditions.keys().collect();
    let _ = writeln!(out, "NMI / purity (paper: Xception, Guérin et al.)\n");
    let _ = write!(out, "| |");
    for n in &names {
        let _ = write!(out, " {n} |");
    }
    let _ = writeln!(out);
    let _ = writeln!(out, "|---|{}", "---|".repeat(names.len()));
    let row = |out: &mut String, title: &str, cell: &dyn Fn(&str) -> String| {
        let _ = write!(out, "| {title} |");
        for n in &names {
            let _ = write!(out, " {} |", cell(n));
        }
        let _ = writeln!(out);
    };
    row(&mut out, "paper, AC single view", &|n| {
        format!(
            "{} / {}",
            paper(&PAPER_SINGLE_NMI, n),
            paper(&PAPER_SINGLE_PURITY, n)
        )
    });
    row(&mut out, "**ours, AC single view**", &|n| {
        let s = &r.conditions[n].single_view;
        format!(
            "{:.3} ± {:.3} / {:.3}",
            s.nmi_mean, s.nmi_std, s.purity_mean
        )
    });
    if r.conditions
        .values()
        .any(|c| c.single_view_kmeans.is_some())
    {
        row(&mut out, "paper, KMeans single view (NMI)", &|n| {
            paper(&PAPER_KMEANS_NMI, n)
        });
        row(&mut out, "**ours, KMeans single view**", &|n| {
            r.conditions[n]
                .single_view_kmeans
                .as_ref()
                .map_or("–".into(), |s| {
                    format!("{:.3} / {:.3}", s.nmi_mean, s.purity_mean)
                })
        });
    }
    row(&mut out, "paper, MVEC N = 1000", &|n| {
        format!(
            "{} / {}",
            paper(&PAPER_MVEC_NMI, n),
            paper(&PAPER_MVEC_PURITY, n)
        )
    });
    row(&mut out, "**ours, MVEC**", &|n| {
        let m = &r.conditions[n].mvec;
        format!(
            "{:.3} ± {:.3} / {:.3}",
            m.nmi_mean, m.nmi_std, m.purity_mean
        )
    });
    if r.conditions.values().any(|c| c.fused.is_some()) {
        row(&mut out, "**ours, fused views**", &|n| {
            r.conditions[n]
                .fused
                .as_ref()
                .map_or("–".into(), |s| format!("{:.3} / {:.3}", s.nmi, s.purity))
        });
    }
    if let Some(b) = &r.brightness {
        let _ = writeln!(
            out,
            "\nBrightness study on {} (factor on RGB, clamped), NMI (paper: Xception on BLC2)\n",
            b.condition
        );
        let _ = write!(out, "| |");
        for l in &b.levels {
            let _ = write!(out, " {} (x{}) |", l.name, l.factor);
        }
        let _ = writeln!(out);
        let _ = writeln!(out, "|---|{}", "---|".repeat(b.levels.len()));
        let line = |out: &mut String, title: &str, v: &dyn Fn(usize) -> String| {
            let _ = write!(out, "| {title} |");
            for i in 0..b.levels.len() {
                let _ = write!(out, " {} |", v(i));
            }
            let _ = writeln!(out);
        };
        let paper_at = |row: usize, i: usize| {
            PAPER_BRIGHTNESS[row]
                .get(i)
                .map_or("–".into(), |v| format!("{v:.2}"))
        };
        line(&mut out, "paper, single view", &|i| paper_at(0, i));
        line(&mut out, "**ours, single view**", &|i| {
            format!("{:.3}", b.levels[i].single_view.nmi_mean)
        });
        line(&mut out, "paper, MVEC", &|i| paper_at(1, i));
        line(&mut out, "**ours, MVEC**", &|i| {
            format!("{:.3}", b.levels[i].mvec.nmi_mean)
        });
    }
    out
}

fn markdown_classes(r: &ClassReport) -> String {
    let mut out = String::new();
    header(&mut out, &r.dataset, &r.model, &r.config);
    let _ = writeln!(
        out,
        "All {} images clustered at once into k = {}.\n\n| | NMI | purity | ARI |\n|---|---|---|---|",
        r.images, r.k
    );
    let _ = writeln!(
        out,
        "| paper, Xception + AC on COIL-100 (100 objects, not this set) | {:.3} | {:.3} | – |",
        PAPER_COIL100.0, PAPER_COIL100.1
    );
    let _ = writeln!(
        out,
        "| **ours, AC ({})** | {:.3} | {:.3} | {:.3} |",
        r.config.linkage, r.nmi, r.purity, r.ari
    );
    if let Some(k) = &r.kmeans {
        let _ = writeln!(
            out,
            "| **ours, KMeans** | {:.3} | {:.3} | {:.3} |",
            k.nmi, k.purity, k.ari
        );
    }
    out
}

/// Registers DejaVu Sans for plot text (embedded from the `dejavu` crate: no system font needed).
fn register_font() -> Result<(), EvalError> {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(EvalError::Plot(
            "the embedded DejaVu Sans font does not register".into(),
        ))
    }
}

fn plot_err<E: std::fmt::Display>(e: E) -> EvalError {
    EvalError::Plot(e.to_string())
}

/// Width of the NMI plot's legend panel, right of the bars (so that it covers none), pixels.
const LEGEND_W: u32 = 210;

/// Grouped bars: NMI per condition for each method, ours beside the paper's. Axis labels on
/// both axes, each condition's name under its group, the legend in a panel of its own.
pub fn plot_nmi(r: &ToolReport, path: &Path) -> Result<(), EvalError> {
    register_font()?;
    let names: Vec<&String> = r.conditions.keys().collect();
    let mut series: Vec<(&str, RGBColor, Vec<f64>)> = vec![
        (
            "paper AC single view",
            RGBColor(190, 190, 190),
            names
                .iter()
                .map(|n| paper_index(n).map_or(0.0, |i| PAPER_SINGLE_NMI[i]))
                .collect(),
        ),
        (
            "ours AC single view",
            RGBColor(70, 130, 180),
            names
                .iter()
                .map(|n| r.conditions[*n].single_view.nmi_mean)
                .collect(),
        ),
        (
            "paper MVEC",
            RGBColor(110, 110, 110),
            names
                .iter()
                .map(|n| paper_index(n).map_or(0.0, |i| PAPER_MVEC_NMI[i]))
                .collect(),
        ),
        (
            "ours MVEC",
            RGBColor(220, 90, 40),
            names
                .iter()
                .map(|n| r.conditions[*n].mvec.nmi_mean)
                .collect(),
        ),
    ];
    if r.conditions.values().all(|c| c.fused.is_some()) {
        series.push((
            "ours fused views",
            RGBColor(60, 160, 80),
            names
                .iter()
                .map(|n| r.conditions[*n].fused.as_ref().map_or(0.0, |f| f.nmi))
                .collect(),
        ));
    }
    let root = BitMapBackend::new(path, (900 + LEGEND_W, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let (plot, legend) = root.split_horizontally(900);
    let groups = names.len() as f64;
    let width = series.len() as f64 + 1.0;
    let mut chart = ChartBuilder::on(&plot)
        .caption("NMI per condition", ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(50)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..groups * width, 0.0..1.05)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .x_desc("lighting condition (dataset folder)")
        .y_desc("NMI against the true classes")
        .axis_desc_style(("sans-serif", 15))
        .draw()
        .map_err(plot_err)?;
    for (s, (_, colour, values)) in series.iter().enumerate() {
        chart
            .draw_series(values.iter().enumerate().map(|(g, v)| {
                let x0 = g as f64 * width + 0.5 + s as f64;
                Rectangle::new([(x0, 0.0), (x0 + 0.9, *v)], colour.filled())
            }))
            .map_err(plot_err)?;
    }
    // Each condition's name under its group of bars, in the x label area.
    let centre = |g: usize| g as f64 * width + 0.5 + (series.len() as f64 - 0.1) / 2.0;
    let label_style = TextStyle::from(("sans-serif", 14).into_font()).pos(
        plotters::style::text_anchor::Pos::new(
            plotters::style::text_anchor::HPos::Center,
            plotters::style::text_anchor::VPos::Top,
        ),
    );
    for (g, n) in names.iter().enumerate() {
        let (x, y) = chart.backend_coord(&(centre(g), 0.0));
        plot.draw(&Text::new(n.to_string(), (x, y + 6), label_style.clone()))
            .map_err(plot_err)?;
    }
    // The legend, beside the plot.
    for (s, (name, colour, _)) in series.iter().enumerate() {
        let y = 60 + 26 * s as i32;
        legend
            .draw(&Rectangle::new([(8, y), (24, y + 14)], colour.filled()))
            .map_err(plot_err)?;
        legend
            .draw(&Text::new(name.to_string(), (32, y), ("sans-serif", 14)))
            .map_err(plot_err)?;
    }
    root.present().map_err(plot_err)?;
    Ok(())
}

/// The colour of a co-association `ca` in `[0, 1]`: white (never together) to dark red
/// (always together).
pub fn coassociation_colour(ca: f64) -> RGBColor {
    let ca = ca.clamp(0.0, 1.0);
    let shade = |full: f64| (255.0 - ca * (255.0 - full)).round() as u8;
    RGBColor(shade(150.0), shade(0.0), shade(20.0))
}

/// Width of the heatmap's colour scale panel, right of the matrix, pixels.
const SCALE_W: u32 = 150;

/// The co-association matrix of one MVEC run, objects ordered by consensus bin (then true class),
/// with axis labels and a colour scale (the fraction of partitions that put two objects together).
pub fn plot_heatmap(h: &Heatmap, path: &Path) -> Result<(), EvalError> {
    register_font()?;
    let n = h.run.labels.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&i| (h.run.labels[i], h.truth[i], i));
    let cell = 20u32;
    let pad = 48u32;
    let side = cell * n as u32;
    let (w, ht) = (side + 2 * pad + SCALE_W, (side + 2 * pad).max(260));
    let root = BitMapBackend::new(path, (w, ht)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    for (row, &p) in order.iter().enumerate() {
        for (col, &q) in order.iter().enumerate() {
            let colour = coassociation_colour(h.run.coassociation[p * n + q]);
            let (x, y) = (
                (pad + col as u32 * cell) as i32,
                (pad + row as u32 * cell) as i32,
            );
            root.draw(&Rectangle::new(
                [(x, y), (x + cell as i32, y + cell as i32)],
                colour.filled(),
            ))
            .map_err(plot_err)?;
        }
    }
    // Bin boundaries.
    for i in 1..n {
        if h.run.labels[order[i]] != h.run.labels[order[i - 1]] {
            let at = (pad + i as u32 * cell) as i32;
            let (a, b) = (pad as i32, (pad + side) as i32);
            root.draw(&PathElement::new(
                vec![(at, a), (at, b)],
                BLACK.stroke_width(2),
            ))
            .map_err(plot_err)?;
            root.draw(&PathElement::new(
                vec![(a, at), (b, at)],
                BLACK.stroke_width(2),
            ))
            .map_err(plot_err)?;
        }
    }
    root.draw(&Text::new(
        format!(
            "{}: MVEC co-association, objects ordered by bin (lines)",
            h.condition
        ),
        (pad as i32, 14),
        ("sans-serif", 16),
    ))
    .map_err(plot_err)?;
    let axis = "objects, ordered by consensus bin";
    root.draw(&Text::new(
        axis,
        (pad as i32, (pad + side + 10) as i32),
        ("sans-serif", 13),
    ))
    .map_err(plot_err)?;
    root.draw(&Text::new(
        axis,
        (14, (pad + side) as i32),
        ("sans-serif", 13)
            .into_font()
            .transform(FontTransform::Rotate270),
    ))
    .map_err(plot_err)?;
    // The colour scale: 1 at the top, 0 at the bottom.
    let (x0, top) = ((pad + side + 30) as i32, pad as i32);
    let bar_h = 200i32;
    for k in 0..bar_h {
        let ca = 1.0 - f64::from(k) / f64::from(bar_h - 1);
        root.draw(&Rectangle::new(
            [(x0, top + k), (x0 + 18, top + k + 1)],
            coassociation_colour(ca).filled(),
        ))
        .map_err(plot_err)?;
    }
    root.draw(&Rectangle::new(
        [(x0, top), (x0 + 18, top + bar_h)],
        BLACK.stroke_width(1),
    ))
    .map_err(plot_err)?;
    for (v, label) in [(1.0, "1"), (0.5, "0.5"), (0.0, "0")] {
        let y = top + ((1.0 - v) * f64::from(bar_h - 1)).round() as i32;
        root.draw(&PathElement::new(
            vec![(x0 + 18, y), (x0 + 23, y)],
            BLACK.stroke_width(1),
        ))
        .map_err(plot_err)?;
        root.draw(&Text::new(label, (x0 + 26, y - 7), ("sans-serif", 13)))
            .map_err(plot_err)?;
    }
    root.draw(&Text::new(
        "fraction of partitions",
        (x0 - 6, top + bar_h + 10),
        ("sans-serif", 12),
    ))
    .map_err(plot_err)?;
    root.draw(&Text::new(
        "that put two together",
        (x0 - 6, top + bar_h + 26),
        ("sans-serif", 12),
    ))
    .map_err(plot_err)?;
    root.present().map_err(plot_err)?;
    Ok(())
}

/// Writes `report.md`, `report.json`, `nmi.png` and (tool layout) `coassociation.png` into `dir`.
pub fn write(dir: &Path, report: &Report, heat: Option<&Heatmap>) -> Result<(), EvalError> {
    let io = |source: std::io::Error| EvalError::Io {
        path: dir.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    let json = serde_json::to_string_pretty(report)?;
    std::fs::write(dir.join("report.json"), json + "\n").map_err(io)?;
    let mut md = markdown(report);
    if let Report::Tool(r) = report {
        plot_nmi(r, &dir.join("nmi.png"))?;
        md.push_str("\n![NMI per condition](nmi.png)\n");
        if let Some(h) = heat {
            plot_heatmap(h, &dir.join("coassociation.png"))?;
            md.push_str(&format!(
                "\n![MVEC co-association of {}](coassociation.png)\n",
                h.condition
            ));
        }
    }
    std::fs::write(dir.join("report.md"), md).map_err(io)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_heatmap_has_a_colour_scale_and_text() {
        // Two bins of three objects: together within a bin, apart across.
        let labels = vec![0, 0, 0, 1, 1, 1];
        let n = labels.len();
        let coassociation = (0..n * n)
            .map(|i| f64::from(u8::from(labels[i / n] == labels[i % n])))
            .collect();
        let h = Heatmap {
            condition: "conditions2".into(),
            run: urs_cluster::MvecResult {
                labels: labels.clone(),
                coassociation,
                confidence: vec![1.0; n],
            },
            truth: labels,
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("coassociation.png");
        plot_heatmap(&h, &path).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        let side = 20 * n as u32;
        assert_eq!(img.width(), side + 2 * 48 + SCALE_W);
        // The scale: dark red at its top (1), white at its bottom (0), left of its labels.
        let x = side + 2 * 48 - 48 + 30 + 9;
        let top = coassociation_colour(1.0 - 2.0 / 199.0);
        let bottom = coassociation_colour(2.0 / 199.0);
        assert!(top.1 < 10 && bottom.1 > 245);
        assert_eq!(img.get_pixel(x, 48 + 2).0, [top.0, top.1, top.2]);
        assert_eq!(img.get_pixel(x, 48 + 197).0, [bottom.0, bottom.1, bottom.2]);
        // Text was drawn beside the scale (its tick labels) and under the matrix (the axis).
        let dark_in = |x0: u32, x1: u32, y0: u32, y1: u32| {
            (x0..x1)
                .flat_map(|x| (y0..y1).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0[1] < 100 && img.get_pixel(x, y).0[0] < 100)
                .count()
        };
        assert!(dark_in(x + 17, x + 50, 40, 60) > 5, "no tick label at 1");
        assert!(
            dark_in(48, 48 + side, 48 + side + 8, 48 + side + 28) > 20,
            "no axis label"
        );
    }
}
