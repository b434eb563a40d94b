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

/// Registers DejaVu Sans (Debian's fonts-dejavu-core) for plot text; false when it is absent.
fn register_font() -> bool {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DONE.get_or_init(|| {
        let candidates = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        ];
        for c in candidates {
            if let Ok(bytes) = std::fs::read(c) {
                // plotters keeps fonts for the life of the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

fn plot_err<E: std::fmt::Display>(e: E) -> EvalError {
    EvalError::Plot(e.to_string())
}

/// Grouped bars: NMI per condition for each method, ours beside the paper's.
pub fn plot_nmi(r: &ToolReport, path: &Path) -> Result<(), EvalError> {
    let text = register_font();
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
    let root = BitMapBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let groups = names.len() as f64;
    let width = series.len() as f64 + 1.0;
    if text {
        let mut chart = ChartBuilder::on(&root)
            .caption("NMI per condition", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..groups * width, 0.0..1.05)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_label_formatter(&|_| String::new())
            .y_desc("NMI")
            .draw()
            .map_err(plot_err)?;
        // Condition names above their group of bars: the axis labels of a continuous x range
        // would not line up with the groups.
        chart
            .draw_series(names.iter().enumerate().map(|(g, n)| {
                Text::new(
                    n.to_string(),
                    (g as f64 * width + 0.5, 1.03),
                    ("sans-serif", 14),
                )
            }))
            .map_err(plot_err)?;
        for (s, (name, colour, values)) in series.iter().enumerate() {
            let colour = *colour;
            chart
                .draw_series(values.iter().enumerate().map(|(g, v)| {
                    let x0 = g as f64 * width + 0.5 + s as f64;
                    Rectangle::new([(x0, 0.0), (x0 + 0.9, *v)], colour.filled())
                }))
                .map_err(plot_err)?
                .label(*name)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 10, y + 5)], colour.filled())
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
    } else {
        // No font on this machine: the same bars without any text.
        let mut chart = ChartBuilder::on(&root)
            .margin(12)
            .build_cartesian_2d(0.0..groups * width, 0.0..1.05)
            .map_err(plot_err)?;
        for (s, (_, colour, values)) in series.iter().enumerate() {
            chart
                .draw_series(values.iter().enumerate().map(|(g, v)| {
                    let x0 = g as f64 * width + 0.5 + s as f64;
                    Rectangle::new([(x0, 0.0), (x0 + 0.9, *v)], colour.filled())
                }))
                .map_err(plot_err)?;
        }
    }
    root.present().map_err(plot_err)?;
    Ok(())
}

/// The co-association matrix of one MVEC run, objects ordered by consensus bin (then true class).
pub fn plot_heatmap(h: &Heatmap, path: &Path) -> Result<(), EvalError> {
    let text = register_font();
    let n = h.run.labels.len();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&i| (h.run.labels[i], h.truth[i], i));
    let cell = 20u32;
    let pad = if text { 40 } else { 4 };
    let side = cell * n as u32;
    let root = BitMapBackend::new(path, (side + 2 * pad, side + 2 * pad)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    for (row, &p) in order.iter().enumerate() {
        for (col, &q) in order.iter().enumerate() {
            let ca = h.run.coassociation[p * n + q];
            // White (never together) to dark red (always together).
            let shade = |full: f64| (255.0 - ca * (255.0 - full)).round() as u8;
            let colour = RGBColor(shade(150.0), shade(0.0), shade(20.0));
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
    if text {
        root.draw(&Text::new(
            format!(
                "{}: MVEC co-association, objects ordered by bin (lines)",
                h.condition
            ),
            (pad as i32, 12),
            ("sans-serif", 16),
        ))
        .map_err(plot_err)?;
    }
    root.present().map_err(plot_err)?;
    Ok(())
}

/// Writes `report.md`, `report.json`, `nmi.png` and (tool layout) `coassociation.png` into `dir`.
pub fn write(dir: &Path, report: &Report, heat: Option<&Heatmap>) -> Result<(), EvalError> {
    let io = |e: std::io::Error| EvalError::Io(format!("{}: {e}", dir.display()));
    std::fs::create_dir_all(dir).map_err(io)?;
    let json = serde_json::to_string_pretty(report).map_err(|e| EvalError::Io(e.to_string()))?;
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
