//! Localisation against hand-marked boxes: on the tool dataset in `../shared` (skipped when it
//! is absent) and on the bundled 320x240 copy of its condition 2 (always there).
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::RgbImage;
use urs_protocol::Roi;
use urs_vision::{iou, locate, median_background, Background, LocateParams, RoiExt};

#[derive(Debug, serde::Deserialize)]
struct Fixtures {
    boxes: Vec<Marked>,
}

#[derive(Debug, serde::Deserialize)]
struct Marked {
    image: String,
    #[serde(rename = "box")]
    bbox: [u32; 4],
    /// `spread` (picked for variety before any run) or `missed` (hard cases).
    set: String,
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fixtures() -> Vec<Marked> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/boxes.json");
    let f: Fixtures = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f.boxes
}

fn dataset() -> Option<PathBuf> {
    let dir = std::env::var_os("URS_TOOL_DATASET")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/data/tool-clustering"));
    dir.join("conditions1").is_dir().then_some(dir)
}

fn load(path: &Path) -> RgbImage {
    image::open(path).unwrap().into_rgb8()
}

/// Every `.jpg` under `dir/<class>/`, sorted.
fn views_of(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut classes: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    classes.sort();
    for c in classes {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&c)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "jpg"))
            .collect();
        files.sort();
        out.extend(files);
    }
    out
}

fn median_of(paths: &[PathBuf]) -> RgbImage {
    let imgs: Vec<RgbImage> = paths.iter().map(|p| load(p)).collect();
    let refs: Vec<&RgbImage> = imgs.iter().collect();
    median_background(&refs).unwrap()
}

/// IoU of the located box with the hand box, 0 when nothing is found.
fn score(img: &RgbImage, bg: Background<'_>, truth: [u32; 4]) -> f64 {
    match locate(img, bg, &LocateParams::default()) {
        Ok(l) => iou(
            l.bbox_px,
            Roi::from_corners(truth[0], truth[1], truth[2], truth[3]),
        ),
        Err(_) => 0.0,
    }
}

#[test]
fn hand_marked_boxes_of_the_tool_dataset() {
    let Some(dir) = dataset() else {
        eprintln!(
            "SKIPPED: the tool dataset is not at ../shared/data/tool-clustering (or \
             $URS_TOOL_DATASET); the sample-based test still runs"
        );
        return;
    };
    let marked = fixtures();
    assert!(marked.len() >= 20);
    let mut medians: BTreeMap<String, RgbImage> = BTreeMap::new();
    // (set, model) -> (IoU >= 0.5, views)
    let mut tally: BTreeMap<(String, &str), (usize, usize)> = BTreeMap::new();
    for m in &marked {
        let condition = m.image.split('/').next().unwrap().to_string();
        let bg = medians
            .entry(condition.clone())
            .or_insert_with(|| median_of(&views_of(&dir.join(&condition))));
        let img = load(&dir.join(&m.image));
        let r = score(&img, Background::Reference(bg), m.bbox);
        let b = score(&img, Background::Border, m.bbox);
        eprintln!(
            "{:<28} {:<6} IoU median-background {r:.2}  border {b:.2}",
            m.image, m.set
        );
        // Conditions 1-3 are plain tables, where the border model is enough.
        let plain = ["conditions1", "conditions2", "conditions3"].contains(&condition.as_str());
        for (key, v) in [
            ((m.set.clone(), "median"), r),
            ((m.set.clone(), "border"), b),
            (
                ("plain tables".to_string(), "border"),
                if plain { b } else { -1.0 },
            ),
        ] {
            if v >= 0.0 {
                let t = tally.entry(key).or_default();
                t.0 += usize::from(v >= 0.5);
                t.1 += 1;
            }
        }
    }
    for ((set, model), (ok, n)) in &tally {
        eprintln!("IoU >= 0.5, {set}, {model}: {ok}/{n}");
    }
    let rate = |set: &str, model: &str| {
        let (ok, n) = tally[&(set.to_string(), model)];
        ok as f64 / n as f64
    };
    // Measured (defaults of LocateParams): spread 28/30 with the median background, missed
    // 11/18 (they chose the defaults), border on plain tables 20/20.
    assert!(rate("spread", "median") >= 28.0 / 30.0 - 1e-9);
    assert!(rate("missed", "median") >= 11.0 / 18.0 - 1e-9);
    assert!(rate("plain tables", "border") >= 0.95);
}

#[test]
fn bundled_sample_against_the_halved_hand_boxes() {
    let sample = root().join("samples/tools-blc2");
    let views = views_of(&sample);
    assert_eq!(views.len(), 112);
    let bg = median_of(&views);
    let marked: Vec<Marked> = fixtures()
        .into_iter()
        .filter(|m| m.image.starts_with("conditions2/"))
        .collect();
    assert!(marked.len() >= 4);
    let mut ok = 0;
    for m in &marked {
        let rel = m.image.trim_start_matches("conditions2/");
        let img = load(&sample.join(rel));
        let half = m.bbox.map(|v| v / 2);
        let r = score(&img, Background::Reference(&bg), half);
        let b = score(&img, Background::Border, half);
        eprintln!("samples/tools-blc2/{rel:<12} IoU median-background {r:.2}  border {b:.2}");
        ok += usize::from(r >= 0.5 && b >= 0.5);
    }
    assert_eq!(ok, marked.len());
    // Every view of the sample gives a plausible object.
    let params = LocateParams::default();
    let plausible = views
        .iter()
        .filter(|p| {
            locate(&load(p), Background::Reference(&bg), &params)
                .is_ok_and(|l| l.plausible(320, 240))
        })
        .count();
    eprintln!("plausible: {plausible}/{}", views.len());
    assert!(plausible * 100 >= views.len() * 95, "{plausible}");
}
