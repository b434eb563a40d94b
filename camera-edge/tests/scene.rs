//! The overhead capture plan on scenes built from real images: objects of the tool dataset pasted
//! onto their own (learned, empty) table, and COIL-20 objects pasted onto a uniform black table.
//! The plan must find every object, crop it, and give its pose; the accuracy is printed (the
//! README's figures come from `cargo test -p urs-camera-edge --test scene -- --nocapture`).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use urs_camera::plan::{overhead_objects, OverheadCapture, OverheadOptions};
use urs_camera_edge::{CameraConfig, Plan};
use urs_vision::locate::{self, fold_half_turn, Background, LocateParams};
use urs_vision::{Calibration, PointPair, RoiExt};

fn shared_data() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipped: ../shared/data is absent");
        None
    }
}

fn load(path: &Path) -> RgbImage {
    image::open(path).unwrap().into_rgb8()
}

/// Where an object really is in the scene.
#[derive(Debug, Clone, Copy)]
struct Truth {
    centroid: (f64, f64),
    angle: f64,
    elongation: f64,
    name: &'static str,
}

/// Rotates an image by `quarter` quarter turns clockwise, and maps a point and an axis angle of
/// the original along with it.
fn rotate(img: &RgbImage, quarter: u32, p: (f64, f64), angle: f64) -> (RgbImage, (f64, f64), f64) {
    let (w, h) = (f64::from(img.width()), f64::from(img.height()));
    let half = std::f64::consts::FRAC_PI_2;
    match quarter % 4 {
        1 => (
            image::imageops::rotate90(img),
            (h - p.1, p.0),
            fold_half_turn(angle + half),
        ),
        2 => (
            image::imageops::rotate180(img),
            (w - p.0, h - p.1),
            fold_half_turn(angle),
        ),
        3 => (
            image::imageops::rotate270(img),
            (p.1, w - p.0),
            fold_half_turn(angle - half),
        ),
        _ => (img.clone(), p, angle),
    }
}

/// A small deterministic generator for the placements.
fn lcg(state: &mut u64) -> f64 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (*state >> 11) as f64 / (1u64 << 53) as f64
}

fn paste(canvas: &mut RgbImage, patch: &RgbImage, at: (u32, u32)) {
    image::imageops::replace(canvas, patch, i64::from(at.0), i64::from(at.1));
}

/// Pastes with the patch's outer `feather` pixels blended into the canvas, as a photographed
/// object's surroundings blend into the table (no seam).
fn paste_feathered(canvas: &mut RgbImage, patch: &RgbImage, at: (u32, u32), feather: f64) {
    let (w, h) = patch.dimensions();
    for y in 0..h {
        for x in 0..w {
            let (cx, cy) = (at.0 + x, at.1 + y);
            if cx >= canvas.width() || cy >= canvas.height() {
                continue;
            }
            let edge = f64::from(x.min(y).min(w - 1 - x).min(h - 1 - y));
            let a = (edge / feather).min(1.0);
            let (p, q) = (patch.get_pixel(x, y).0, canvas.get_pixel(cx, cy).0);
            let mix = |i: usize| (a * f64::from(p[i]) + (1.0 - a) * f64::from(q[i])).round() as u8;
            canvas.put_pixel(cx, cy, Rgb([mix(0), mix(1), mix(2)]));
        }
    }
}

/// Shifts each channel of `patch` by the median difference to `table` over its outer tenth
/// (table only): photos of the dataset were taken with their own exposures, a cell's camera
/// takes the whole scene with one.
fn match_exposure(patch: &RgbImage, table: &RgbImage) -> RgbImage {
    let (w, h) = patch.dimensions();
    let m = (w.min(h) / 10).max(1);
    let mut diffs: [Vec<i32>; 3] = Default::default();
    for y in 0..h {
        for x in 0..w {
            if x < m || y < m || x + m >= w || y + m >= h {
                let (p, t) = (patch.get_pixel(x, y).0, table.get_pixel(x, y).0);
                for c in 0..3 {
                    diffs[c].push(i32::from(p[c]) - i32::from(t[c]));
                }
            }
        }
    }
    let shift: Vec<i32> = diffs
        .iter_mut()
        .map(|d| {
            d.sort_unstable();
            d[d.len() / 2]
        })
        .collect();
    let mut out = patch.clone();
    for p in out.pixels_mut() {
        for (v, s) in p.0.iter_mut().zip(&shift) {
            *v = (i32::from(*v) - s).clamp(0, 255) as u8;
        }
    }
    out
}

fn angle_error(a: f64, b: f64) -> f64 {
    fold_half_turn(a - b).abs()
}

/// Per found object: centroid error (px) and axis error (rad; None for round objects).
type Errors = Vec<(f64, Option<f64>)>;

/// Matches detections to the truth (nearest unused centroid within `max_error_px`): per found
/// object (centroid error px, axis error rad or None for round objects), the names of the
/// objects not found, and the number of detections matching no object.
fn score(
    truth: &[Truth],
    found: &[(f64, f64, f64)],
    max_error_px: f64,
) -> (Errors, Vec<&'static str>, usize) {
    let mut used = vec![false; found.len()];
    let mut out = Vec::new();
    let mut missed = Vec::new();
    for t in truth {
        let best = found
            .iter()
            .enumerate()
            .filter(|(i, _)| !used[*i])
            .map(|(i, f)| (i, (f.0 - t.centroid.0).hypot(f.1 - t.centroid.1)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match best {
            Some((i, err)) if err <= max_error_px => {
                used[i] = true;
                let angle = (t.elongation > 2.5).then(|| angle_error(found[i].2, t.angle));
                out.push((err, angle));
            }
            _ => missed.push(t.name),
        }
    }
    (out, missed, used.iter().filter(|u| !**u).count())
}

/// Centroid and axis angle of every object the plan found.
fn centroids(capture: &OverheadCapture) -> Vec<(f64, f64, f64)> {
    capture
        .objects
        .iter()
        .map(|o| {
            (
                o.located.centroid_px.0,
                o.located.centroid_px.1,
                o.located.angle_rad,
            )
        })
        .collect()
}

fn report(what: &str, per: &[(f64, Option<f64>)], missed: &[&str], extra: usize) {
    let n = per.len().max(1) as f64;
    let mean = per.iter().map(|p| p.0).sum::<f64>() / n;
    let max = per.iter().map(|p| p.0).fold(0.0, f64::max);
    let angles: Vec<f64> = per.iter().filter_map(|p| p.1).collect();
    let amax = angles.iter().copied().fold(0.0, f64::max).to_degrees();
    let amean = angles.iter().sum::<f64>().to_degrees() / angles.len().max(1) as f64;
    eprintln!(
        "{what}: {} of {} objects found (missed {missed:?}), {extra} extra; centroid error mean {mean:.1} px, \
         max {max:.1} px; axis error (elongated objects, {}) mean {amean:.1} deg, max {amax:.1} deg",
        per.len(),
        per.len() + missed.len(),
        angles.len()
    );
}

/// 1 mm per pixel, origin at the top-left corner, x right, y down the image.
fn calibration(w: u32, h: u32) -> Calibration {
    let (w, h) = (f64::from(w), f64::from(h));
    let pts = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
        .map(|(x, y)| PointPair {
            px: [x, y],
            table_m: [0.2 + x / 1000.0, -0.4 + y / 1000.0],
        })
        .to_vec();
    Calibration::from_points(&pts, Some((w as u32, h as u32))).unwrap()
}

#[test]
fn overhead_plan_finds_every_tool_on_a_learned_table() {
    let Some(data) = shared_data() else { return };
    for c in 1..=5 {
        tool_scene(&data.join(format!("tool-clustering/conditions{c}")), c);
    }
}

fn tool_scene(cond: &Path, c: u32) {
    let mut views = Vec::new();
    let mut classes: Vec<String> = std::fs::read_dir(cond)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    classes.sort();
    for c in &classes {
        let mut files: Vec<PathBuf> = std::fs::read_dir(cond.join(c))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        for f in files {
            views.push((c.clone(), load(&f)));
        }
    }
    let refs: Vec<&RgbImage> = views.iter().map(|v| &v.1).collect();
    let table = locate::median_background(&refs).unwrap();
    let (tw, th) = table.dimensions();
    // The cell's camera hangs twice as high as the dataset's: everything at half scale.
    let half = |img: &RgbImage| {
        image::imageops::resize(
            img,
            img.width() / 2,
            img.height() / 2,
            image::imageops::FilterType::Triangle,
        )
    };
    let small_table = half(&table);

    // The empty table of the cell: 6 x 4 tiles of the learned table at half scale, 1920 x 960.
    let mut empty = RgbImage::new(tw * 3, th * 2);
    for ty in 0..4 {
        for tx in 0..6 {
            paste(&mut empty, &small_table, (tx * tw / 2, ty * th / 2));
        }
    }
    let mut scene = empty.clone();
    let names: [&'static str; 8] = [
        "allen", "clamp", "driver", "flat", "pen", "screw", "usb", "driver",
    ];
    // One object of each class (two drivers), from views 1 of objects 1 and 2.
    let picks = [
        "allen/11.jpg",
        "clamp/21.jpg",
        "driver/11.jpg",
        "flat/11.jpg",
        "pen/21.jpg",
        "screw/11.jpg",
        "usb/21.jpg",
        "driver/31.jpg",
    ];
    let params = LocateParams::default();
    let mut truth = Vec::new();
    let mut seed = 7u64;
    let cell = (empty.width() / 4, empty.height() / 2);
    for (i, (pick, name)) in picks.iter().zip(names).enumerate() {
        let img = load(&cond.join(pick));
        let l = locate::locate(&img, Background::Reference(&table), &params).unwrap();
        let region = locate::square_region(l.bbox_px, tw, th, 0.2);
        let cut = |img: &RgbImage| half(&region.crop(img));
        // The same part of the empty table, which the learned picture shows there.
        let table_part = cut(&table);
        // One exposure for the whole scene: the photo's table, matched to the learned one.
        let patch = match_exposure(&cut(&img), &table_part);
        let (under, _, _) = rotate(&table_part, i as u32, (0.0, 0.0), 0.0);
        let c = (
            (l.centroid_px.0 - f64::from(region.x)) / 2.0,
            (l.centroid_px.1 - f64::from(region.y)) / 2.0,
        );
        let (patch, c, angle) = rotate(&patch, i as u32, c, l.angle_rad);
        let (col, row) = (i as u32 % 4, i as u32 / 4);
        let free = (
            cell.0.saturating_sub(patch.width()),
            cell.1.saturating_sub(patch.height()),
        );
        let at = (
            col * cell.0 + (lcg(&mut seed) * f64::from(free.0)) as u32,
            row * cell.1 + (lcg(&mut seed) * f64::from(free.1)) as u32,
        );
        paste_feathered(&mut empty, &under, at, 12.0);
        paste_feathered(&mut scene, &under, at, 12.0);
        paste_feathered(&mut scene, &patch, at, 12.0);
        truth.push(Truth {
            centroid: (c.0 + f64::from(at.0), c.1 + f64::from(at.1)),
            angle,
            elongation: l.elongation,
            name,
        });
    }
    // The scene is lit a little brighter than the learned table.
    for p in scene.pixels_mut() {
        *p = Rgb(p.0.map(|v| v.saturating_add(4)));
    }

    let cal = calibration(scene.width(), scene.height());
    let capture = overhead_objects(
        &scene,
        Some(&empty),
        Some(&cal),
        &OverheadOptions::default(),
    )
    .unwrap();
    let found = centroids(&capture);
    if let Some(dir) = std::env::var_os("URS_SCENE_DEBUG") {
        let mut marked = scene.clone();
        for o in &capture.objects {
            let b = o.located.bbox_px;
            let (x0, y0, x1, y1) = (b.x, b.y, b.right(), b.bottom());
            for x in x0..x1 {
                for y in [y0, y1.saturating_sub(1)] {
                    marked.put_pixel(x, y, Rgb([255, 0, 0]));
                }
            }
            for y in y0..y1 {
                for x in [x0, x1.saturating_sub(1)] {
                    marked.put_pixel(x, y, Rgb([255, 0, 0]));
                }
            }
        }
        marked
            .save(Path::new(&dir).join(format!("tool-scene-{c}.png")))
            .unwrap();
        eprintln!("{found:?}");
    }
    let (per, missed, extra) = score(&truth, &found, 25.0);
    report(
        &format!("tool scene, condition {c} (learned table, 1920x960)"),
        &per,
        &missed,
        extra,
    );
    if c >= 4 {
        // BLC4's perforated plates were moved between the dataset's photos: the learned
        // table (their median) is not the table under each pasted photo, so pieces of plate
        // stand out too. BLC5's dark table hides the dark screw and screwdriver below the
        // scene's threshold, which its brightest objects set. Measured and reported, held to
        // a lower bar.
        assert!(per.len() >= 6, "condition {c}: {} found", per.len());
        return;
    }
    assert!(missed.is_empty() && extra == 0, "{missed:?} {found:?}");
    let angles: Vec<f64> = per.iter().filter_map(|p| p.1).collect();
    assert!(angles.len() >= 4);
    assert!(angles.iter().all(|a| a.to_degrees() < 10.0), "{angles:?}");
    // The poses: 1 mm per pixel, so the centroid error in mm is the pixel error.
    for o in &capture.objects {
        let pose = o.pose.unwrap();
        let (x, y) = o.located.centroid_px;
        assert!((pose.x_m - (0.2 + x / 1000.0)).abs() < 1e-6);
        assert!((pose.y_m - (-0.4 + y / 1000.0)).abs() < 1e-6);
        // Each crop holds its object: its view decodes at the crop's size.
        let img = image::load_from_memory(&o.view.data).unwrap();
        assert_eq!(
            (img.width(), img.height()),
            (o.region.width, o.region.height)
        );
    }
    let (objects, poses) = capture.into_session_parts();
    assert_eq!(objects.len(), 8);
    assert!(poses.iter().all(Option::is_some));
}

#[test]
fn overhead_plan_finds_every_object_on_a_uniform_table() {
    let Some(data) = shared_data() else { return };
    let coil = data.join("coil20");
    let names: [&'static str; 8] = [
        "obj01", "obj03", "obj05", "obj07", "obj09", "obj11", "obj13", "obj15",
    ];
    let params = LocateParams::default();
    let mut scene = RgbImage::from_pixel(1024, 512, Rgb([0, 0, 0]));
    let mut truth = Vec::new();
    let mut seed = 11u64;
    for (i, name) in names.iter().enumerate() {
        let n: u32 = name[3..].parse().unwrap();
        let img = load(&coil.join(name).join(format!("obj{n}__0.png")));
        // The COIL-20 background is black: the object alone, against its border.
        let l = locate::locate(&img, Background::Border, &params).unwrap();
        let (img, c, angle) = rotate(&img, i as u32, l.centroid_px, l.angle_rad);
        let (col, row) = (i as u32 % 4, i as u32 / 4);
        let at = (
            col * 256 + 32 + (lcg(&mut seed) * 90.0) as u32,
            row * 256 + 32 + (lcg(&mut seed) * 90.0) as u32,
        );
        paste(&mut scene, &img, at);
        truth.push(Truth {
            centroid: (c.0 + f64::from(at.0), c.1 + f64::from(at.1)),
            angle,
            elongation: l.elongation,
            name,
        });
    }
    let capture = overhead_objects(&scene, None, None, &OverheadOptions::default()).unwrap();
    let found = centroids(&capture);
    let (per, missed, extra) = score(&truth, &found, 12.0);
    report(
        "COIL-20 scene (uniform black table, 1024x512)",
        &per,
        &missed,
        extra,
    );
    assert!(missed.is_empty() && extra == 0, "{missed:?} {found:?}");
    assert!(capture.objects.iter().all(|o| o.pose.is_none()));

    // The same scene through camera-edge's overhead plan: a still-image camera, one capture,
    // one single-view object per object found, in reading order, with grid poses (no
    // calibration given).
    let dir = tempfile::tempdir().unwrap();
    let still = dir.path().join("scene.png");
    scene.save(&still).unwrap();
    let still = still.display().to_string();
    let config = CameraConfig {
        plan: Plan::Overhead,
        camera: Some(still),
        bins: Some(4),
        session: Some("s1".into()),
        ..CameraConfig::default()
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let prepared = rt.block_on(async {
        let session = urs_bus::open(&urs_bus::BusConfig::default()).await.unwrap();
        let clock: std::sync::Arc<dyn urs_bus::Clock> =
            std::sync::Arc::new(urs_bus::ManualClock::new(5));
        urs_camera_edge::prepare_live(&session, &config, &clock, &Default::default())
            .await
            .unwrap()
    });
    assert_eq!(prepared.manifest.objects.len(), 8);
    assert_eq!(prepared.frames.len(), 8);
    assert_eq!(
        prepared.cropped_views, 0,
        "overhead views are crops already"
    );
    assert!(prepared.manifest.source.starts_with("overhead capture"));
}
