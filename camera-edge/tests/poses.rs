//! Pick poses of the manifest: the grid by default, localisation with `--poses located`.
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::sync::Arc;

use urs_bus::{Clock, ManualClock};
use urs_camera_edge::{
    prepare_from_config, BackgroundModel, CameraConfig, EdgeError, PoseSource, PreparedSession,
};

fn root() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The bundled sample's first views as session `s1`, with `change` applied to the configuration.
fn prepare(change: impl FnOnce(&mut CameraConfig)) -> Result<PreparedSession, EdgeError> {
    let mut config = CameraConfig {
        source: Some(root().join("samples/tools-blc2")),
        session: Some("s1".into()),
        views: Some(1),
        ..CameraConfig::default()
    };
    change(&mut config);
    let clock: Arc<dyn Clock> = Arc::new(ManualClock::new(1_000));
    prepare_from_config(&config, &clock)
}

fn located(calibration: Option<&Path>) -> impl FnOnce(&mut CameraConfig) + '_ {
    move |c| {
        c.poses.pose_source = PoseSource::Located;
        c.poses.calibration = calibration.map(Path::to_path_buf);
    }
}

#[test]
fn grid_is_the_default_and_unchanged() {
    let default = prepare(|_| {}).unwrap();
    let grid = prepare(|c| {
        c.poses.pose_source = PoseSource::Grid;
        c.poses.table_z_m = 0.5;
    })
    .unwrap();
    assert_eq!(
        urs_protocol::encode(&default.manifest).unwrap(),
        urs_protocol::encode(&grid.manifest).unwrap()
    );
    assert!(default.located.is_empty());
    let first = &default.manifest.objects[0].pose;
    assert_eq!(
        (first.x_m, first.y_m, first.z_m, first.yaw_rad),
        (0.35, -0.30, 0.0, 0.0)
    );
}

#[test]
fn located_poses_lie_on_the_calibrated_table() {
    let cal = root().join("deploy/calibration.example.json");
    let p = prepare(|c| {
        located(Some(&cal))(c);
        c.poses.table_z_m = 0.02;
    })
    .unwrap();
    let n = p.manifest.objects.len();
    assert_eq!(n, 28);
    eprintln!("located {}/{n}", p.located.len());
    assert!(p.located.len() >= 27, "{}", p.located.len());
    for (id, l) in &p.located {
        let pose = p.manifest.objects[*id as usize].pose;
        assert!((0.29..=0.63).contains(&pose.x_m), "{pose:?}");
        assert!((-0.31..=0.31).contains(&pose.y_m), "{pose:?}");
        assert_eq!(pose.z_m, 0.02);
        assert!(pose.yaw_rad.abs() <= std::f64::consts::FRAC_PI_2 + 1e-9);
        assert!(l.plausible(320, 240));
    }
    // The frames are the same as with grid poses: only the manifest changes.
    let grid = prepare(|_| {}).unwrap();
    assert_eq!(p.frames.len(), grid.frames.len());
    for (k, f) in &p.frames {
        assert_eq!(f.data, grid.frames[k].data);
    }
    // The border model works too on this plain table.
    let b = prepare(|c| {
        located(Some(&cal))(c);
        c.poses.locate_background = BackgroundModel::Border;
    })
    .unwrap();
    assert!(b.located.len() >= 26, "{}", b.located.len());
}

#[test]
fn located_poses_need_a_valid_calibration() {
    let e = prepare(located(None)).unwrap_err();
    assert!(e.to_string().contains("--calibration"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("cal.json");
    std::fs::write(
        &bad,
        r#"{"points": [{"px": [0, 0], "table_m": [0, 0]}, {"px": [1, 1], "table_m": [1, 1]},
            {"px": [2, 2], "table_m": [2, 2]}, {"px": [3, 3], "table_m": [3, 3]}]}"#,
    )
    .unwrap();
    let e = prepare(located(Some(&bad))).unwrap_err();
    assert!(e.to_string().contains("degenerate"), "{e}");
}

#[test]
fn a_session_larger_than_the_frame_buffer_is_refused_before_publishing() {
    // The bundled sample's 28 first views hold about 0.4 MiB.
    prepare(|c| c.max_buffer_mb = 1).unwrap();
    let err = prepare(|c| c.max_buffer_mb = 0).unwrap_err().to_string();
    assert!(err.contains("more than --max-buffer-mb 0"), "{err}");
}
