#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

//! Dataset layouts on generated images, the real datasets under ../shared when present, and one
//! end-to-end run through the real model when it is installed.

use std::path::{Path, PathBuf};

use clap::Parser;
use urs_eval::dataset::{load, Dataset};
use urs_eval::{EvalArgs, Report};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: EvalArgs,
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn shared_data() -> Option<PathBuf> {
    let dir = root().join("../shared/data");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipped: ../shared/data is absent (the datasets are only beside the project's checkout)");
        None
    }
}

fn ort_lib() -> Option<PathBuf> {
    urs_embed::onnxruntime_in_venv(&root().join(".venv"))
}

fn write_png(path: &Path, shade: u8) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let img = image::RgbImage::from_pixel(16, 12, image::Rgb([shade, 255 - shade, 40]));
    img.save(path).unwrap();
}

#[test]
fn tool_and_class_layouts_are_recognised() {
    let dir = tempfile::tempdir().unwrap();
    let tool = dir.path().join("tool");
    for cond in ["conditions1", "conditions2"] {
        for (class, objects) in [("a", 2), ("b", 1)] {
            for i in 1..=objects {
                for j in 1..=3 {
                    write_png(
                        &tool.join(format!("{cond}/{class}/{i}{j}.png")),
                        (i * 40 + j) as u8,
                    );
                }
            }
        }
    }
    match load(&tool).unwrap() {
        Dataset::Tool(t) => {
            assert_eq!(t.classes, ["a", "b"]);
            assert_eq!(t.conditions.len(), 2);
            let c = &t.conditions[1];
            assert_eq!(c.name, "conditions2");
            assert_eq!(c.names, ["a/1", "a/2", "b/1"]);
            assert_eq!(c.labels, [0, 0, 1]);
            assert!(c.views.iter().all(|v| v.len() == 3));
        }
        Dataset::Classes(_) => panic!("tool layout read as class folders"),
    }
    // A single condition folder is a tool dataset with one condition.
    match load(&tool.join("conditions1")).unwrap() {
        Dataset::Tool(t) => assert_eq!(t.conditions.len(), 1),
        Dataset::Classes(_) => panic!("one condition read as class folders"),
    }
    let classes = dir.path().join("classes");
    for (class, n) in [("cat", 3), ("dog", 2)] {
        for i in 0..n {
            write_png(
                &classes.join(format!("{class}/img_{i}.png")),
                (i * 30) as u8,
            );
        }
    }
    match load(&classes).unwrap() {
        Dataset::Classes(c) => {
            assert_eq!(c.classes, ["cat", "dog"]);
            assert_eq!(c.labels, [0, 0, 0, 1, 1]);
        }
        Dataset::Tool(_) => panic!("class folders read as tool layout"),
    }
    assert!(load(&dir.path().join("missing")).is_err());
}

#[test]
fn shared_datasets_have_the_documented_shape() {
    let Some(data) = shared_data() else { return };
    match load(&data.join("tool-clustering")).unwrap() {
        Dataset::Tool(t) => {
            assert_eq!(t.classes.len(), 7);
            assert_eq!(t.conditions.len(), 5);
            for c in &t.conditions {
                assert_eq!(c.views.len(), 28, "{}", c.name);
                assert_eq!(c.views.iter().map(Vec::len).sum::<usize>(), 112);
            }
        }
        Dataset::Classes(_) => panic!("tool-clustering read as class folders"),
    }
    match load(&data.join("coil20")).unwrap() {
        Dataset::Classes(c) => {
            assert_eq!(c.classes.len(), 20);
            assert_eq!(c.images.len(), 1440);
        }
        Dataset::Tool(_) => panic!("coil20 read as tool layout"),
    }
}

#[test]
fn end_to_end_on_one_condition_with_the_real_model() {
    let Some(data) = shared_data() else { return };
    let Some(lib) = ort_lib() else {
        eprintln!("skipped: ONNX Runtime is not installed (run tools/setup.sh)");
        return;
    };
    if !root().join("models/efficientnet_lite0.json").is_file() {
        eprintln!("skipped: the model is not installed (run tools/setup.sh)");
        return;
    }
    let cache = tempfile::tempdir().unwrap();
    let args = Cli::try_parse_from([
        "eval".into(),
        data.join("tool-clustering").display().to_string(),
        "--model-dir".into(),
        root().join("models").display().to_string(),
        "--ort-lib".into(),
        lib.display().to_string(),
        "--conditions".into(),
        "conditions2".into(),
        "--brightness-condition".into(),
        "none".into(),
        "--problems".into(),
        "200".into(),
        "--partitions".into(),
        "200".into(),
        "--seeds".into(),
        "2".into(),
        "--cache-dir".into(),
        cache.path().display().to_string(),
    ])
    .unwrap()
    .args;
    let (report, heat) = urs_eval::run(&args).unwrap();
    let Report::Tool(r) = &report else {
        panic!("not a tool report")
    };
    let c = &r.conditions["conditions2"];
    // REFERENCE.md §3 (scikit-learn, Lite0): single view 0.84, MVEC 0.91 on BLC2; 200 problems
    // and 2 seeds leave some spread around them.
    assert!((0.78..0.90).contains(&c.single_view.nmi_mean), "{c:?}");
    assert!(c.mvec.nmi_mean > 0.8, "{c:?}");
    assert_eq!(heat.unwrap().run.labels.len(), 28);
    // The second run reads the cache and reports the same figures.
    assert_eq!(std::fs::read_dir(cache.path()).unwrap().count(), 1);
    let (again, _) = urs_eval::run(&args).unwrap();
    let Report::Tool(r2) = &again else {
        panic!("not a tool report")
    };
    assert_eq!(r2.conditions, r.conditions);
    let json = serde_json::to_value(&report).unwrap();
    for key in ["dataset", "model", "config", "conditions"] {
        assert!(json.get(key).is_some(), "{key}");
    }
    let sv = &json["conditions"]["conditions2"]["single_view"];
    for key in ["nmi_mean", "nmi_std", "purity_mean", "problems"] {
        assert!(sv.get(key).is_some(), "{key}");
    }
    let mv = &json["conditions"]["conditions2"]["mvec"];
    for key in ["nmi_mean", "purity_mean", "partitions", "seeds"] {
        assert!(mv.get(key).is_some(), "{key}");
    }
    assert!(json["model"].get("name").is_some() && json["model"].get("sha256").is_some());
}
