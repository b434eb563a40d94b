//! How often localisation gives a plausible object, per condition of the tool dataset.
//!
//! `cargo run --release -p urs-vision --example locate_report [-- DATASET_DIR]`
//! (default `../shared/data/tool-clustering` from the workspace root). For each
//! `conditions<i>` folder it locates every view twice, with the border model and with the
//! per-pixel median of the condition's views as background, and prints how many results are
//! plausible ([`urs_vision::Located::plausible`]), how many touch the frame, how often the
//! two agree (box IoU >= 0.5) and their median confidence. A second argument names a CSV file
//! that gets one line per view and model (`image,model,x0,y0,x1,y1,confidence,edge,plausible`).

use std::path::{Path, PathBuf};

use std::io::Write;

use anyhow::Context;
use image::RgbImage;
use urs_vision::{iou, locate, median_background, Background, LocateParams, RoiExt};

fn jpgs(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for class in std::fs::read_dir(dir).with_context(|| dir.display().to_string())? {
        let class = class?.path();
        if !class.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&class)? {
            let f = f?.path();
            if f.extension().is_some_and(|x| x == "jpg") {
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let dir = std::env::args_os()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/tool-clustering")
        });
    let mut csv = match std::env::args_os().nth(2) {
        Some(p) => {
            let mut f = std::fs::File::create(&p)?;
            writeln!(f, "image,model,x0,y0,x1,y1,confidence,edge,plausible")?;
            Some(f)
        }
        None => None,
    };
    let params = LocateParams::default();
    println!(
        "condition    views  plausible(border)  plausible(median bg)  edge(b/m)  agree  conf(border)  conf(median)"
    );
    let (mut all, mut all_b, mut all_m) = (0, 0, 0);
    for c in 1..=5 {
        let cdir = dir.join(format!("conditions{c}"));
        if !cdir.is_dir() {
            continue;
        }
        let paths = jpgs(&cdir)?;
        let imgs: Vec<RgbImage> = paths
            .iter()
            .map(|p| {
                Ok(image::open(p)
                    .with_context(|| p.display().to_string())?
                    .into_rgb8())
            })
            .collect::<anyhow::Result<_>>()?;
        let refs: Vec<&RgbImage> = imgs.iter().collect();
        let bg = median_background(&refs)?;
        let (mut ok_b, mut ok_m, mut agree) = (0, 0, 0);
        let mut edges: std::collections::BTreeMap<&str, usize> = Default::default();
        let (mut conf_b, mut conf_m) = (Vec::new(), Vec::new());
        for (p, img) in paths.iter().zip(&imgs) {
            let (w, h) = img.dimensions();
            let b = locate(img, Background::Border, &params);
            let m = locate(img, Background::Reference(&bg), &params);
            if let (Ok(lb), Ok(lm)) = (&b, &m) {
                agree += usize::from(iou(lb.bbox_px, lm.bbox_px) >= 0.5);
            }
            for (model, r) in [("border", &b), ("median", &m)] {
                if let Ok(l) = r {
                    if l.touches_edge {
                        *edges.entry(model).or_insert(0) += 1;
                    }
                }
                if let Some(f) = csv.as_mut() {
                    let rel = p.strip_prefix(&dir).unwrap_or(p).display().to_string();
                    match r {
                        Ok(l) => writeln!(
                            f,
                            "{rel},{model},{},{},{},{},{:.3},{},{}",
                            l.bbox_px.x,
                            l.bbox_px.y,
                            l.bbox_px.right(),
                            l.bbox_px.bottom(),
                            l.confidence,
                            l.touches_edge,
                            l.plausible(w, h)
                        )?,
                        Err(_) => writeln!(f, "{rel},{model},,,,,,,false")?,
                    }
                }
            }
            if let Ok(l) = &b {
                conf_b.push(l.confidence);
                ok_b += usize::from(l.plausible(w, h));
            }
            match &m {
                Ok(l) => {
                    conf_m.push(l.confidence);
                    ok_m += usize::from(l.plausible(w, h));
                    if !l.plausible(w, h) {
                        eprintln!("implausible (median bg): {} {:?}", p.display(), l.bbox_px);
                    }
                }
                Err(e) => eprintln!("not found (median bg): {}: {e}", p.display()),
            }
        }
        let n = paths.len();
        println!(
            "conditions{c}  {n:>5}  {ok_b:>4} ({:>5.1} %)      {ok_m:>4} ({:>5.1} %)         {:>3}/{:<3}   {agree:>4}         {:>5.2}         {:>5.2}",
            100.0 * ok_b as f64 / n.max(1) as f64,
            100.0 * ok_m as f64 / n.max(1) as f64,
            edges.get("border").copied().unwrap_or(0),
            edges.get("median").copied().unwrap_or(0),
            median(&mut conf_b),
            median(&mut conf_m),
        );
        all += n;
        all_b += ok_b;
        all_m += ok_m;
    }
    if all == 0 {
        anyhow::bail!("no conditions<i> folder under {}", dir.display());
    }
    println!(
        "all          {all:>5}  {all_b:>4} ({:>5.1} %)      {all_m:>4} ({:>5.1} %)",
        100.0 * all_b as f64 / all as f64,
        100.0 * all_m as f64 / all as f64
    );
    Ok(())
}
