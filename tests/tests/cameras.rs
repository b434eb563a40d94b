//! A real GigE Vision camera (Aravis's simulator, the real protocol on loopback) carried by the
//! arm: camera-edge asks the arm-bridge for each viewpoint over Zenoh, captures a view there,
//! and the views go through real inference workers and consensus to a decision the arm
//! executes. Every component is its own `urs` process, a client of `urs node router`.
//! A viewpoint out of the arm's reach is refused with a clear error and the others still count.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use urs::cell::Observer;
use urs_bus::BusConfig;
use urs_tests::{model_options, spawn_logged, urs_bin, worker_options, workspace_root, Proc};

fn spawn(program: &Path, args: &[String], log: &Path) -> Proc {
    spawn_logged(program, args, log, "info")
}

/// The fake camera, or None (skipped) when it is not installed and `URS_REQUIRE_GIGE` is unset.
/// The last lines of every log in `dir`, for a failure message.
fn log_tails(dir: &Path) -> String {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    names.retain(|p| p.extension().is_some_and(|e| e == "log"));
    names.sort();
    let mut out = String::new();
    for p in names {
        let text = std::fs::read_to_string(&p).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        out.push_str(&format!("--- {} ({} lines)\n", p.display(), lines.len()));
        // The errors and warnings (an anyhow error is followed by its backtrace), then the end.
        for l in lines
            .iter()
            .filter(|l| l.starts_with("Error") || l.contains(" ERROR ") || l.contains(" WARN "))
            .take(20)
        {
            out.push_str(l);
            out.push('\n');
        }
        out.push_str("  ...\n");
        for l in &lines[lines.len().saturating_sub(15)..] {
            out.push_str(l);
            out.push('\n');
        }
    }
    out
}

fn fake_camera() -> Option<PathBuf> {
    let path = std::env::var_os("URS_ARV_FAKE_CAMERA")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join(".tools/aravis/usr/bin/arv-fake-gv-camera-0.8"));
    if path.exists() {
        return Some(path);
    }
    let msg = format!(
        "fake GigE camera not found at {} (run tools/aravis.sh)",
        path.display()
    );
    assert!(
        std::env::var("URS_REQUIRE_GIGE").as_deref() != Ok("1"),
        "{msg}; URS_REQUIRE_GIGE=1"
    );
    eprintln!("skipped: {msg}");
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gige_camera_on_the_arm_to_a_decision() {
    let Some(model) = model_options() else { return };
    let Some(fake) = fake_camera() else { return };
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path();
    let _camera = spawn(
        &fake,
        &["-i".into(), "lo".into()],
        &logs.join("fake-camera.log"),
    );
    // camera-edge opens the camera once, at start: wait until the fake camera answers on GVCP
    // (UDP 127.0.0.1:3956) so a slow start of the simulator is not a failed open.
    let up = Instant::now();
    while !std::fs::read_to_string("/proc/net/udp")
        .unwrap_or_default()
        .contains("0100007F:0F74")
    {
        assert!(
            up.elapsed() < Duration::from_secs(30),
            "the fake camera did not bind 127.0.0.1:3956 in 30 s; logs:\n{}",
            log_tails(logs)
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    let port = urs_bus::free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let cell = "gige";
    let node = |kind: &str, extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = ["node", kind, "--mode", "client", "--connect", &endpoint]
            .map(String::from)
            .to_vec();
        v.extend(["--cell".to_string(), cell.to_string()]);
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let urs = urs_bin();
    let _router = spawn(
        &urs,
        &[
            "node".into(),
            "router".into(),
            "--listen".into(),
            endpoint.clone(),
        ],
        &logs.join("router.log"),
    );
    let _consensus = spawn(&urs, &node("consensus", &[]), &logs.join("consensus.log"));
    let _arm = spawn(&urs, &node("arm-bridge", &[]), &logs.join("arm.log"));
    let opts = worker_options(&model, "worker-1");
    let opts: Vec<&str> = opts.iter().map(String::as_str).collect();
    let _worker = spawn(
        &urs,
        &node("inference-worker", &opts),
        &logs.join("worker.log"),
    );

    // Every setting explicit: the fake camera keeps the previous client's.
    let settings = logs.join("camera.json");
    std::fs::write(
        &settings,
        r#"{"device": "127.0.0.1", "pixel_format": "BayerRG8", "frame_rate_hz": 20.0,
            "region": {"x": 0, "y": 0, "width": 640, "height": 480}, "exposure_us": 5000.0,
            "timeout_ms": 3000}"#,
    )
    .unwrap();
    // Three objects, two viewpoints each in reach and one 1.5 m above the table, out of it.
    let viewpoints = logs.join("viewpoints.json");
    std::fs::write(
        &viewpoints,
        r#"{"arm": "arm0", "timeout_ms": 20000,
            "objects": [{"x_m": 0.40, "y_m": -0.20, "z_m": 0.0, "yaw_rad": 0.0},
                        {"x_m": 0.45, "y_m": 0.00, "z_m": 0.0, "yaw_rad": 0.0},
                        {"x_m": 0.40, "y_m": 0.20, "z_m": 0.0, "yaw_rad": 0.0}],
            "viewpoints": [{"height_m": 0.30}, {"dx_m": 0.03, "height_m": 0.25, "yaw_rad": 1.57},
                           {"height_m": 1.50}]}"#,
    )
    .unwrap();

    let peer = BusConfig {
        mode: Some(urs_bus::Mode::Client),
        ..BusConfig::loopback_peer(port)
    };
    let sid = "gige-1";
    let observer = Observer::start(urs_bus::open(&peer).await.unwrap(), cell, sid, false, 0)
        .await
        .unwrap();
    let started = Instant::now();
    let camera_log = logs.join("camera-edge.log");
    let settings_arg = settings.display().to_string();
    let viewpoints_arg = viewpoints.display().to_string();
    let edge = spawn(
        &urs,
        &node(
            "camera-edge",
            &[
                "--session",
                sid,
                "--plan",
                "arm-mounted",
                "--camera",
                &settings_arg,
                "--viewpoints",
                &viewpoints_arg,
                "--bins",
                "2",
                "--require",
                "consensus,arm-bridge,observer",
                "--worker-wait-ms",
                "60000",
            ],
        ),
        &camera_log,
    );
    // It takes about 1.5 s here. A camera-edge that fails, or a session that does not complete in
    // 120 s, fails the test with every node's last log lines.
    let mut edge = edge;
    let finish = observer.finish();
    tokio::pin!(finish);
    let deadline = tokio::time::sleep(Duration::from_secs(120));
    tokio::pin!(deadline);
    let seen = loop {
        tokio::select! {
            r = &mut finish => break r.unwrap(),
            () = &mut deadline => panic!(
                "the session did not complete in 120 s; logs:\n{}",
                log_tails(logs)
            ),
            () = tokio::time::sleep(Duration::from_millis(200)) => {
                if let Ok(Some(status)) = edge.child.try_wait() {
                    assert!(
                        status.success(),
                        "camera-edge exited ({status}) before the session completed; logs:\n{}",
                        log_tails(logs)
                    );
                }
            }
        }
    };
    let (status, out) = tokio::task::spawn_blocking(move || {
        let mut text = String::new();
        if let Some(mut s) = edge.child.stdout.take() {
            std::io::Read::read_to_string(&mut s, &mut text).unwrap();
        }
        (edge.child.wait().unwrap(), text)
    })
    .await
    .unwrap();
    let log = std::fs::read_to_string(&camera_log).unwrap_or_default();
    assert!(status.success(), "camera-edge failed:\n{log}");
    let report: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!(seen.error.is_none(), "{:?}", seen.error);
    let decision = seen.decision.expect("a decision").1;
    assert_eq!(decision.assignments.len(), 3);
    assert_eq!(decision.features_used, 6, "two views of each object");
    assert_eq!(report["frames"], 6);
    assert_eq!(seen.done.len(), 3, "every object placed");
    // The unreachable viewpoint: refused by the arm, named in camera-edge's log, once per object.
    let refused = log
        .lines()
        .filter(|l| l.contains("view not taken") && l.contains("refused the viewpoint"))
        .count();
    assert_eq!(refused, 3, "{log}");
    let arm_log = std::fs::read_to_string(logs.join("arm.log")).unwrap_or_default();
    assert!(arm_log.contains("viewpoint refused"), "{arm_log}");
    eprintln!(
        "gige: 3 objects x 2 views captured at the arm's viewpoints and decided in {:.1} s",
        started.elapsed().as_secs_f64()
    );
}
