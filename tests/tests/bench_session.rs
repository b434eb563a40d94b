//! `urs bench session` for real: a multi-process cell (router, consensus, arm-bridge, a worker,
//! one camera-edge per session, each its own `urs` process), two sessions of the whole sample,
//! and the JSON the issue asks for.

use std::process::Command;
use std::time::Instant;

use serde_json::Value;
use urs_tests::{model_options, sample_dir, urs_bin, workspace_root};

#[test]
fn bench_session_reports_latency_and_stages_from_a_real_multi_process_cell() {
    let Some(model) = model_options() else {
        return;
    };
    let t = Instant::now();
    let mut cmd = Command::new(urs_bin());
    cmd.current_dir(workspace_root())
        .args(["bench", "session", "--sessions", "2", "--workers", "1"])
        .args(["--warmup", "0", "--json", "--timeout-s", "90"])
        // Lite0 (224 x 224) keeps the test short; the recipe is still the default one (flip).
        .args(["--model", &model.model])
        .arg("--sample")
        .arg(sample_dir());
    if let Some(d) = &model.model_dir {
        cmd.arg("--model-dir").arg(d);
    }
    if let Some(l) = &model.ort_lib {
        cmd.arg("--ort-lib").arg(l);
    }
    let out = cmd.output().expect("running urs bench session");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "urs bench session failed: {stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().unwrap_or_default();
    let report: Value = serde_json::from_str(line)
        .unwrap_or_else(|e| panic!("not one JSON object ({e}): {stdout}\n{stderr}"));
    eprintln!(
        "bench session in {:.1} s: {report}",
        t.elapsed().as_secs_f64()
    );

    let recipe = &report["recipe"];
    assert_eq!(recipe["model"], model.model.as_str());
    assert_eq!(
        recipe["feature_space"],
        format!("{}+flip+sqrt+l2", model.model).as_str(),
        "the feature space the worker published"
    );
    assert_eq!(recipe["objects"], 28);
    assert_eq!(recipe["views"], 112);
    assert!(recipe["method"].is_string(), "{recipe}");

    let runs = report["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 1);
    let run = &runs[0];
    assert_eq!(run["workers"], 1);
    assert_eq!(run["sessions"], 2);
    let p50 = run["p50_ms"].as_f64().expect("p50_ms");
    let p99 = run["p99_ms"].as_f64().expect("p99_ms");
    assert!(p50 > 0.0 && p99 >= p50, "p50 {p50} p99 {p99}");
    // Every frame was computed by the one worker, twice (two sessions).
    assert_eq!(run["frames_per_worker"]["worker-0"], 224, "{run}");

    let stages = &run["stages_ms"];
    let part = |k: &str| {
        stages[k]
            .as_f64()
            .unwrap_or_else(|| panic!("stage {k}: {stages}"))
    };
    for k in ["prepare", "dispatch", "inference", "decision"] {
        assert!(part(k) >= 0.0, "{k}: {stages}");
    }
    // 112 frames through a CNN take time; the stages in the latency add up to its mean.
    assert!(part("inference") > 100.0, "{stages}");
    let sum = part("prepare") + part("dispatch") + part("inference") + part("decision");
    let mean = run["mean_ms"].as_f64().expect("mean_ms");
    assert!(
        (sum - mean).abs() < 1.0,
        "stages {sum} ms against the mean {mean} ms"
    );
    assert!(part("arm_planning") >= 0.0, "{stages}");
    assert!(
        part("consensus_clustering") <= part("decision") + 1.0,
        "{stages}"
    );
    let share: f64 = run["share"]
        .as_object()
        .expect("share")
        .values()
        .filter_map(Value::as_f64)
        .sum();
    assert!((share - 1.0).abs() < 0.01, "shares sum to {share}");
}
