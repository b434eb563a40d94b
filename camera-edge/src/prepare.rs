//! Session preparation: the views of the objects (a folder, an overhead capture, or the
//! arm-mounted camera's viewpoints), their pick poses and object regions, as the manifest and
//! frames ready to publish. Loading, decoding and localisation block: [`prepare_live`] runs them
//! on the blocking pool, off the async runtime.

use std::collections::{BTreeMap, BTreeSet};

use image::RgbImage;
use tracing::{debug, info, warn};
use urs_bus::zenoh::Session;
use urs_bus::Counters;
use urs_core::{Clock, SharedClock};
use urs_protocol::{ClusteringSpec, Frame, ObjectSpec, Pose, SessionManifest, ViewRef};
use urs_vision::{
    fit_within, load_folder, locate, median_background, object_regions, Background, Calibration,
    LocateParams, Located, SourceObject,
};

use crate::config::{BackgroundModel, CameraConfig, Plan, PoseSource};
use crate::viewpoints;
use crate::EdgeError;

/// JPEG quality of the views a camera captures.
const CAPTURE_JPEG_QUALITY: u8 = 92;

/// A session ready to publish: its manifest and the encoded frames of every view.
#[derive(Debug, Clone)]
pub struct PreparedSession {
    /// The manifest.
    pub manifest: SessionManifest,
    /// The frames, by (object, view).
    pub frames: BTreeMap<ViewRef, Frame>,
    /// With located poses: what localisation found in each object's first view, by object (an
    /// object it failed on keeps its grid pose and has no entry). Empty otherwise.
    pub located: BTreeMap<u32, Located>,
    /// Views sent with an object region (`object_crop`).
    pub cropped_views: usize,
}

/// The picture of the empty table of `background_image`, if given.
fn background(config: &CameraConfig) -> Result<Option<RgbImage>, EdgeError> {
    match &config.poses.background_image {
        Some(p) => Ok(Some(
            image::open(p)
                .map_err(|source| EdgeError::Background {
                    path: p.clone(),
                    source,
                })?
                .into_rgb8(),
        )),
        None => Ok(None),
    }
}

fn load_calibration(config: &CameraConfig) -> Result<Option<Calibration>, EdgeError> {
    match &config.poses.calibration {
        Some(p) => {
            let cal = Calibration::load(p)?;
            info!(calibration = %p.display(), rms_mm = cal.rms_error_m() * 1e3, "calibration loaded");
            Ok(Some(cal))
        }
        None => Ok(None),
    }
}

/// The session id: the configured one, else `s<unix-ms>` of `created_ns`.
pub fn session_id(config: &CameraConfig, created_ns: u64) -> String {
    config
        .session
        .clone()
        .unwrap_or_else(|| format!("s{}", created_ns / 1_000_000))
}

/// Median backgrounds, one per view size with at least 3 of `images`.
fn medians_by_size(images: &[&RgbImage]) -> BTreeMap<(u32, u32), RgbImage> {
    let mut by_size: BTreeMap<(u32, u32), Vec<&RgbImage>> = BTreeMap::new();
    for img in images {
        by_size.entry(img.dimensions()).or_default().push(img);
    }
    let mut medians = BTreeMap::new();
    for (size, imgs) in by_size {
        if imgs.len() >= 3 {
            if let Ok(m) = median_background(&imgs) {
                medians.insert(size, m);
            }
        } else {
            warn!(
                "only {} first views of {}x{}: the border model locates them",
                imgs.len(),
                size.0,
                size.1
            );
        }
    }
    medians
}

/// The pick pose of every object from localisation of its first view. An object that cannot be
/// located keeps its grid pose, with a warning.
pub fn located_poses(
    config: &CameraConfig,
    objects: &[SourceObject],
) -> Result<(Vec<Pose>, BTreeMap<u32, Located>), EdgeError> {
    let cal = load_calibration(config)?
        .ok_or_else(|| EdgeError::Session("--poses located needs --calibration FILE".into()))?;
    let firsts: Vec<Option<RgbImage>> = objects
        .iter()
        .map(|o| {
            o.views
                .first()?
                .decode()
                .map_err(|e| warn!(object = %o.name, "cannot decode its first view: {e}"))
                .ok()
        })
        .collect();
    let reference = background(config)?;
    let medians =
        if reference.is_none() && config.poses.locate_background == BackgroundModel::Median {
            let imgs: Vec<&RgbImage> = firsts.iter().flatten().collect();
            medians_by_size(&imgs)
        } else {
            BTreeMap::new()
        };
    let params = LocateParams::default();
    let mut poses = Vec::with_capacity(objects.len());
    let mut found = BTreeMap::new();
    for (i, (object, img)) in objects.iter().zip(&firsts).enumerate() {
        let id = i as u32;
        let grid = config.grid.pose(id);
        let Some(img) = img else {
            poses.push(grid);
            continue;
        };
        let bg = match (&reference, medians.get(&img.dimensions())) {
            (Some(r), _) => Background::Reference(r),
            (None, Some(m)) => Background::Reference(m),
            (None, None) => Background::Border,
        };
        let view = img.dimensions();
        let pose = locate(img, bg, &params)
            .map_err(|e| e.to_string())
            .and_then(|l| {
                if !l.plausible(view.0, view.1) {
                    return Err(format!("implausible object {:?}", l.bbox_px));
                }
                let p = cal
                    .pick_pose(&l, view, config.poses.table_z_m)
                    .map_err(|e| e.to_string())?;
                Ok((p, l))
            });
        match pose {
            Ok((p, l)) => {
                debug!(object = %object.name, x = p.x_m, y = p.y_m, yaw = p.yaw_rad, "located");
                poses.push(p);
                found.insert(id, l);
            }
            Err(e) => {
                warn!(object = %object.name, "not located, keeping its grid pose: {e}");
                poses.push(grid);
            }
        }
    }
    info!(
        located = found.len(),
        objects = objects.len(),
        "pick poses from localisation"
    );
    Ok((poses, found))
}

/// Sets the region of every frame to its located object (see [`CameraConfig::object_crop`]);
/// returns how many frames got one.
fn crop_to_objects(
    config: &CameraConfig,
    frames: &mut BTreeMap<ViewRef, Frame>,
    median_allowed: bool,
) -> Result<usize, EdgeError> {
    let reference = background(config)?;
    let mut decoded: Vec<(ViewRef, RgbImage)> = Vec::with_capacity(frames.len());
    for (view, f) in frames.iter() {
        match urs_vision::decode_rgb(&f.data, f.encoding) {
            Ok(img) => decoded.push((*view, img)),
            Err(e) => warn!(
                object = view.object,
                view = view.view,
                "cannot decode the view to locate its object: {e}"
            ),
        }
    }
    let images: Vec<&RgbImage> = decoded.iter().map(|(_, i)| i).collect();
    let regions = object_regions(
        &images,
        reference.as_ref(),
        median_allowed && config.poses.locate_background == BackgroundModel::Median,
    );
    let mut cropped = 0;
    for ((view, _), region) in decoded.iter().zip(regions) {
        let Some(frame) = frames.get_mut(view) else {
            continue;
        };
        match region {
            Some(roi) if roi.fits(frame.width, frame.height) => {
                frame.roi = Some(roi);
                cropped += 1;
            }
            Some(_) => {}
            None => debug!(
                object = view.object,
                view = view.view,
                "no object found: the view goes whole"
            ),
        }
    }
    info!(
        cropped,
        views = frames.len(),
        "views cropped to their objects"
    );
    Ok(cropped)
}

/// Builds the manifest and frames of a session from loaded objects.
pub fn prepare_session(
    config: &CameraConfig,
    objects: &[SourceObject],
    source_name: &str,
    clock: &dyn Clock,
) -> Result<PreparedSession, EdgeError> {
    prepare_session_with(config, objects, source_name, clock, None)
}

/// [`prepare_session`] with the objects' poses given (a capture plan found them): the pose
/// options are then not consulted.
pub fn prepare_session_with(
    config: &CameraConfig,
    objects: &[SourceObject],
    source_name: &str,
    clock: &dyn Clock,
    given_poses: Option<Vec<Pose>>,
) -> Result<PreparedSession, EdgeError> {
    let created_ns = clock.now_ns();
    let session = session_id(config, created_ns);
    let labels: BTreeSet<&str> = objects.iter().filter_map(|o| o.label.as_deref()).collect();
    let bins = match config.bins {
        Some(k) => k,
        None if !labels.is_empty() => labels.len() as u32,
        None => {
            return Err(EdgeError::Session(
                "--bins is needed: the source gives no classes to count".into(),
            ))
        }
    };
    let (poses, located) = match (given_poses, config.poses.pose_source) {
        (Some(p), _) => (p, BTreeMap::new()),
        (None, PoseSource::Grid) => (Vec::new(), BTreeMap::new()),
        (None, PoseSource::Located) => located_poses(config, objects)?,
    };
    let mut specs = Vec::new();
    let mut frames = BTreeMap::new();
    for (i, object) in objects.iter().enumerate() {
        let id = i as u32;
        specs.push(ObjectSpec {
            id,
            views: object.views.len() as u32,
            pose: poses
                .get(i)
                .copied()
                .unwrap_or_else(|| config.grid.pose(id)),
            label: object.label.clone(),
        });
        for (j, v) in object.views.iter().enumerate() {
            let view = j as u32;
            let v = &match config.max_side {
                Some(side) => fit_within(v, side)?,
                None => v.clone(),
            };
            frames.insert(
                ViewRef { object: id, view },
                Frame {
                    session: session.clone(),
                    object: id,
                    view,
                    capture_ns: clock.now_ns(),
                    encoding: v.encoding,
                    width: v.width,
                    height: v.height,
                    data: v.data.clone(),
                    roi: None,
                },
            );
        }
    }
    // Overhead views are object crops already; an arm-mounted camera sees each object from
    // above it, so the median of its views is no table: their own borders model the table.
    let cropped_views = match (config.object_crop, config.plan) {
        (false, _) | (true, Plan::Overhead) => 0,
        (true, Plan::Folder) => crop_to_objects(config, &mut frames, true)?,
        (true, Plan::ArmMounted) => crop_to_objects(config, &mut frames, false)?,
    };
    let manifest = SessionManifest {
        session,
        cell: config.cell.clone(),
        created_ns,
        source: urs_protocol::limits::clip_text(source_name.to_string()),
        bins,
        seed: config.seed,
        clustering: ClusteringSpec {
            method: config.method,
            linkage: config.linkage,
            consensus_linkage: config.consensus_linkage,
            partitions: config.partitions,
        },
        objects: specs,
        feature_space: config.feature_space.clone(),
    };
    let held: u64 = frames.values().map(|f| f.data.len() as u64).sum();
    if held > config.max_buffer_mb.saturating_mul(1 << 20) {
        return Err(EdgeError::Session(format!(
            "the session's {} frames hold {:.1} MiB, more than --max-buffer-mb {}",
            frames.len(),
            held as f64 / f64::from(1u32 << 20),
            config.max_buffer_mb
        )));
    }
    // Check now, with a clear message, rather than at the first publish.
    urs_protocol::encode(&manifest)?;
    Ok(PreparedSession {
        manifest,
        frames,
        located,
        cropped_views,
    })
}

/// Loads the folder the configuration names (default: the bundled sample) and builds its
/// session. Blocks (reading, decoding, localisation).
pub fn prepare_from_config(
    config: &CameraConfig,
    clock: &SharedClock,
) -> Result<PreparedSession, EdgeError> {
    let dir = config
        .source
        .clone()
        .unwrap_or_else(urs_vision::bundled_sample_dir);
    let objects = load_folder(&dir, config.layout, config.views)?;
    prepare_session(config, &objects, &dir.display().to_string(), clock.as_ref())
}

/// Checks, without opening anything, that this build has the driver of the camera a capture
/// plan names (`urs_camera::check_driver`): `serve` calls it first, so that a driver left out
/// of the build fails at start with the cargo feature to enable. The folder plan needs none.
pub fn check_camera_driver(config: &CameraConfig) -> Result<(), EdgeError> {
    if config.plan == Plan::Folder {
        return Ok(());
    }
    urs_camera::check_driver(&camera_settings(config)?)?;
    Ok(())
}

/// Opens the camera `camera` names (a settings file, or a device with default settings).
pub fn open_camera(config: &CameraConfig) -> Result<Box<dyn urs_camera::Camera>, EdgeError> {
    let cam = urs_camera::open(&camera_settings(config)?)?;
    let info = cam.info();
    info!(kind = %info.kind, id = info.id, model = info.model, "camera open");
    Ok(cam)
}

/// The settings of the camera `camera` names: a settings file, or a device with default settings.
fn camera_settings(config: &CameraConfig) -> Result<urs_camera::CameraSettings, EdgeError> {
    let spec = config
        .camera
        .as_deref()
        .ok_or_else(|| EdgeError::Session("this capture plan needs --camera".into()))?;
    let settings = if spec.ends_with(".json") {
        urs_camera::CameraSettings::load(std::path::Path::new(spec))?
    } else {
        let s = urs_camera::CameraSettings {
            device: Some(spec.to_string()),
            ..urs_camera::CameraSettings::default()
        };
        s.validate()?;
        s
    };
    Ok(settings)
}

/// The overhead plan, start to end: one capture, segmented into its objects, posed through the
/// calibration. Blocks.
fn prepare_overhead(
    config: &CameraConfig,
    clock: &dyn Clock,
) -> Result<PreparedSession, EdgeError> {
    let mut cam = open_camera(config)?;
    let capture = cam.capture()?.to_rgb()?;
    let calibration = load_calibration(config)?;
    let opts = urs_camera::plan::OverheadOptions {
        table_z_m: config.poses.table_z_m,
        jpeg_quality: CAPTURE_JPEG_QUALITY,
        ..urs_camera::plan::OverheadOptions::default()
    };
    let background = background(config)?;
    let found = urs_camera::plan::overhead_objects(
        &capture,
        background.as_ref(),
        calibration.as_ref(),
        &opts,
    )?;
    info!(
        objects = found.objects.len(),
        skipped_at_edge = found.skipped_at_edge,
        "overhead capture segmented"
    );
    let (objects, poses) = found.into_session_parts();
    let poses: Vec<Pose> = poses
        .iter()
        .enumerate()
        .map(|(i, p)| p.unwrap_or_else(|| config.grid.pose(i as u32)))
        .collect();
    let name = format!(
        "overhead capture ({})",
        config.camera.as_deref().unwrap_or("")
    );
    prepare_session_with(config, &objects, &name, clock, Some(poses))
}

/// Builds the session `plan` says: from the folder, or by capturing with the camera (the
/// arm-mounted plan talks to the arm-bridge over `session`). The blocking steps run on the
/// blocking pool.
pub async fn prepare_live(
    session: &Session,
    config: &CameraConfig,
    clock: &SharedClock,
    counters: &Counters,
) -> Result<PreparedSession, EdgeError> {
    match config.plan {
        Plan::Folder => {
            let (config, clock) = (config.clone(), clock.clone());
            tokio::task::spawn_blocking(move || prepare_from_config(&config, &clock)).await?
        }
        Plan::Overhead => {
            let (config, clock) = (config.clone(), clock.clone());
            tokio::task::spawn_blocking(move || prepare_overhead(&config, clock.as_ref())).await?
        }
        Plan::ArmMounted => {
            let path = config.viewpoints.as_ref().ok_or_else(|| {
                EdgeError::Session("--plan arm-mounted needs --viewpoints FILE".into())
            })?;
            let vp = viewpoints::ViewpointPlan::load(path)?;
            let cam = {
                let config = config.clone();
                tokio::task::spawn_blocking(move || open_camera(&config)).await??
            };
            let mut config = config.clone();
            let sid = session_id(&config, clock.now_ns());
            config.session = Some(sid.clone());
            let captured = viewpoints::capture_views(
                session,
                &config.cell,
                &sid,
                &vp,
                cam,
                CAPTURE_JPEG_QUALITY,
                counters,
            )
            .await?;
            let name = format!(
                "arm-mounted camera ({}) on {}",
                config.camera.as_deref().unwrap_or(""),
                vp.arm
            );
            let clock = clock.clone();
            tokio::task::spawn_blocking(move || {
                prepare_session_with(
                    &config,
                    &captured.objects,
                    &name,
                    clock.as_ref(),
                    Some(captured.poses),
                )
            })
            .await?
        }
    }
}
