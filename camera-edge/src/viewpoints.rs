//! The arm-mounted capture plan: the camera rides on the arm. For every object of the
//! configuration and every viewpoint, camera-edge asks the arm-bridge to take the camera there
//! (a [`ViewRequest`] query on `urs/<cell>/arm/<arm>/view`), waits for its [`ViewReply`], and
//! captures one view. Every object so gets several views: the multi-view case of MVEC.
//!
//! A view that cannot be taken (the arm refuses the viewpoint, is emergency-stopped, does not
//! answer within the timeout, or the camera fails) is left out with a warning and counted; an
//! object left with no view fails the plan with every reason.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::Counters;
use urs_camera::{Camera, CameraError, CameraInfo, CameraKind, CapturedFrame};
use urs_protocol::keys::select;
use urs_protocol::{decode_keyed, encode, ImageEncoding, Inbound, Pose, ViewReply, ViewRequest};
use urs_vision::{SourceObject, ViewImage};

use crate::EdgeError;

/// Why the arm-mounted plan, or one of its views, failed.
#[derive(Debug, thiserror::Error)]
pub enum ViewpointError {
    /// The viewpoints file cannot be read.
    #[error("viewpoints {}: {source}", .path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What reading said.
        #[source]
        source: std::io::Error,
    },
    /// The viewpoints file is not a plan.
    #[error("viewpoints {}: {source}", .path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// What parsing said.
        #[source]
        source: serde_json::Error,
    },
    /// The plan's arm id is not a valid key segment.
    #[error("viewpoints: arm id: {0}")]
    ArmId(#[source] urs_protocol::KeyError),
    /// The plan lists no object.
    #[error("no objects: list where each object lies")]
    NoObjects,
    /// The plan lists no viewpoint, or more than the protocol allows.
    #[error("{count} viewpoints (1 to {max} allowed)")]
    ViewpointCount {
        /// Viewpoints listed.
        count: usize,
        /// [`urs_protocol::limits::MAX_VIEWS`].
        max: u32,
    },
    /// An object's pose has a coordinate that is not a finite number.
    #[error("object {index} has a non-finite coordinate: {pose:?}")]
    ObjectPose {
        /// The object's place in the plan's list.
        index: usize,
        /// Its pose.
        pose: urs_protocol::Pose,
    },
    /// A viewpoint has a value that is not a finite number.
    #[error("viewpoint {0} has a value that is not a finite number")]
    NotFinite(usize),
    /// The view request could not be encoded.
    #[error("view request: {0}")]
    Encode(#[source] urs_protocol::ProtocolError),
    /// Zenoh refused the query.
    #[error("query {key}: {source}")]
    Query {
        /// The arm's view key.
        key: String,
        /// Zenoh's error.
        #[source]
        source: urs_bus::zenoh::Error,
    },
    /// The arm did not answer in time.
    #[error(
        "arm {arm} did not answer on {key} within {timeout_ms} ms (is its arm-bridge running?)"
    )]
    NoAnswer {
        /// The arm.
        arm: String,
        /// The arm's view key.
        key: String,
        /// The timeout.
        timeout_ms: u64,
    },
    /// The reply is not a view reply.
    #[error("a {0:?} in reply to a view request")]
    WrongReply(urs_protocol::MessageKind),
    /// The reply does not decode (or disagrees with its key).
    #[error("malformed view reply: {0}")]
    Malformed(#[source] urs_protocol::InboundError),
    /// The arm answered with an error.
    #[error("arm {arm} answered with an error: {reason}")]
    ErrorReply {
        /// The arm.
        arm: String,
        /// Its error's payload, as text.
        reason: String,
    },
    /// The arm refused the viewpoint.
    #[error("the arm refused the viewpoint: {0}")]
    Refused(String),
    /// No view of an object could be taken.
    #[error("object {object}: no view could be taken ({reasons})")]
    NoView {
        /// The object.
        object: usize,
        /// Each view's reason.
        reasons: String,
    },
}

/// One viewpoint, relative to the object: the camera above it, looking down.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Viewpoint {
    /// Offset from the object along the base frame's x, metres (default 0).
    pub dx_m: f64,
    /// Offset along y, metres (default 0).
    pub dy_m: f64,
    /// Height of the camera above the object, metres (default 0.30).
    pub height_m: f64,
    /// Turn of the camera about the vertical, radians (default 0).
    pub yaw_rad: f64,
}

impl Default for Viewpoint {
    fn default() -> Self {
        Viewpoint {
            dx_m: 0.0,
            dy_m: 0.0,
            height_m: 0.30,
            yaw_rad: 0.0,
        }
    }
}

/// The viewpoints file (JSON). Every field has the default its comment gives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViewpointPlan {
    /// The arm that carries the camera (default `arm0`).
    pub arm: String,
    /// Where the objects lie (their pick poses): one entry per object, in object order
    /// (default: none; the file must list them).
    pub objects: Vec<Pose>,
    /// The viewpoints taken of every object, in view order (default: four, 0.30 m above it,
    /// turned by 0, 90, 180 and 270 degrees).
    pub viewpoints: Vec<Viewpoint>,
    /// How long the arm may take to reach a viewpoint and answer, milliseconds (default 20000).
    pub timeout_ms: u64,
    /// Frames captured and dropped at each viewpoint before the view is kept, so that a
    /// free-running camera delivers a frame taken after the arm came to rest (default 1).
    pub settle_frames: u32,
}

impl Default for ViewpointPlan {
    fn default() -> Self {
        let turn = |q: f64| Viewpoint {
            yaw_rad: q * std::f64::consts::FRAC_PI_2,
            ..Viewpoint::default()
        };
        ViewpointPlan {
            arm: "arm0".into(),
            objects: Vec::new(),
            viewpoints: vec![turn(0.0), turn(1.0), turn(2.0), turn(-1.0)],
            timeout_ms: 20_000,
            settle_frames: 1,
        }
    }
}

impl ViewpointPlan {
    /// Reads and checks a viewpoints file.
    pub fn load(path: &Path) -> Result<Self, ViewpointError> {
        let text = std::fs::read_to_string(path).map_err(|source| ViewpointError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let plan: ViewpointPlan =
            serde_json::from_str(&text).map_err(|source| ViewpointError::Parse {
                path: path.to_path_buf(),
                source,
            })?;
        plan.check()?;
        Ok(plan)
    }

    /// Checks the plan's values.
    pub fn check(&self) -> Result<(), ViewpointError> {
        urs_protocol::keys::validate_id("arm", &self.arm).map_err(ViewpointError::ArmId)?;
        if self.objects.is_empty() {
            return Err(ViewpointError::NoObjects);
        }
        if self.viewpoints.is_empty()
            || self.viewpoints.len() > urs_protocol::limits::MAX_VIEWS as usize
        {
            return Err(ViewpointError::ViewpointCount {
                count: self.viewpoints.len(),
                max: urs_protocol::limits::MAX_VIEWS,
            });
        }
        if let Some((index, pose)) = self
            .objects
            .iter()
            .enumerate()
            .find(|(_, o)| !o.is_finite())
        {
            return Err(ViewpointError::ObjectPose { index, pose: *pose });
        }
        for (i, v) in self.viewpoints.iter().enumerate() {
            if ![v.dx_m, v.dy_m, v.height_m, v.yaw_rad]
                .iter()
                .all(|x| x.is_finite())
            {
                return Err(ViewpointError::NotFinite(i));
            }
        }
        Ok(())
    }

    /// The camera pose of viewpoint `v` of object `o`.
    pub fn camera_pose(&self, object: &Pose, v: &Viewpoint) -> Pose {
        Pose {
            x_m: object.x_m + v.dx_m,
            y_m: object.y_m + v.dy_m,
            z_m: object.z_m + v.height_m,
            yaw_rad: v.yaw_rad,
        }
    }
}

/// Counter names of the arm-mounted plan.
pub mod counters {
    /// Views captured at a viewpoint the arm reached.
    pub const VIEWS: &str = "viewpoint_views";
    /// Views that could not be taken.
    pub const FAILED: &str = "viewpoint_views_failed";
}

/// What the plan captured: the objects (with their views) and their poses.
#[derive(Debug, Clone)]
pub struct ArmMountedCapture {
    /// One entry per object of the plan, named `object<i>`.
    pub objects: Vec<SourceObject>,
    /// The objects' poses, from the plan.
    pub poses: Vec<Pose>,
    /// Why each view left out was left out: `(object, view, reason)`.
    pub failed: Vec<(u32, u32, String)>,
}

/// Asks the arm to take the camera to `camera` and waits for its answer.
pub async fn request_view(
    session: &Session,
    cell: &str,
    request: &ViewRequest,
    timeout: Duration,
) -> Result<ViewReply, ViewpointError> {
    let key = select::arm_view(cell, &request.arm);
    let payload = encode(request).map_err(ViewpointError::Encode)?;
    let replies = session
        .get(&key)
        .payload(payload)
        .timeout(timeout)
        .await
        .map_err(|source| ViewpointError::Query {
            key: key.clone(),
            source,
        })?;
    match tokio::time::timeout(timeout, replies.recv_async()).await {
        Err(_) | Ok(Err(_)) => Err(ViewpointError::NoAnswer {
            arm: request.arm.clone(),
            key,
            timeout_ms: timeout.as_millis() as u64,
        }),
        Ok(Ok(reply)) => match reply.result() {
            Ok(sample) => {
                match decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes()) {
                    Ok((_, Inbound::ViewReply(r))) => Ok(r),
                    Ok((_, other)) => Err(ViewpointError::WrongReply(other.kind())),
                    Err(e) => Err(ViewpointError::Malformed(e)),
                }
            }
            Err(e) => Err(ViewpointError::ErrorReply {
                arm: request.arm.clone(),
                reason: String::from_utf8_lossy(&e.payload().to_bytes()).into_owned(),
            }),
        },
    }
}

/// Captures one frame on a blocking thread (the drivers block), returning the camera.
async fn capture_jpeg(
    camera: Box<dyn Camera>,
    drop_first: u32,
    quality: u8,
) -> (Box<dyn Camera>, Result<ViewImage, EdgeError>) {
    let joined = tokio::task::spawn_blocking(move || {
        let mut camera = camera;
        let result = (|| -> Result<ViewImage, EdgeError> {
            for _ in 0..drop_first {
                camera.capture()?;
            }
            let frame = camera.capture()?;
            let data = frame.to_jpeg(quality)?;
            Ok(ViewImage {
                path: PathBuf::from(format!("{}#{}", camera.info().id, frame.frame_id)),
                encoding: ImageEncoding::Jpeg,
                width: frame.width,
                height: frame.height,
                data,
            })
        })();
        (camera, result)
    })
    .await;
    match joined {
        Ok(pair) => pair,
        Err(e) => {
            // The camera went down with the thread: there is nothing left to capture with.
            let closed: Box<dyn Camera> = Box::new(Closed);
            (closed, Err(EdgeError::Task(e)))
        }
    }
}

/// Stands in for a camera lost with a failed capture thread.
struct Closed;

impl Camera for Closed {
    fn info(&self) -> CameraInfo {
        CameraInfo {
            id: "closed".into(),
            vendor: String::new(),
            model: String::new(),
            kind: CameraKind::File,
            address: String::new(),
        }
    }
    fn capture(&mut self) -> Result<CapturedFrame, CameraError> {
        Err(CameraError::Capture(
            "the camera was lost with a failed capture thread".into(),
        ))
    }
}

/// Runs the arm-mounted plan for session `session_id` (see the module documentation).
pub async fn capture_views(
    session: &Session,
    cell: &str,
    session_id: &str,
    plan: &ViewpointPlan,
    mut camera: Box<dyn Camera>,
    jpeg_quality: u8,
    counters: &Counters,
) -> Result<ArmMountedCapture, EdgeError> {
    plan.check()?;
    let timeout = Duration::from_millis(plan.timeout_ms.max(1));
    let mut objects = Vec::with_capacity(plan.objects.len());
    let mut failed = Vec::new();
    for (o, pose) in plan.objects.iter().enumerate() {
        let mut views = Vec::with_capacity(plan.viewpoints.len());
        for (v, vp) in plan.viewpoints.iter().enumerate() {
            let request = ViewRequest {
                session: session_id.to_string(),
                arm: plan.arm.clone(),
                object: o as u32,
                view: v as u32,
                camera: plan.camera_pose(pose, vp),
            };
            let reached = match request_view(session, cell, &request, timeout).await {
                Ok(r) if r.reached => Ok(r),
                Ok(r) => Err(ViewpointError::Refused(r.reason).to_string()),
                Err(e) => Err(e.to_string()),
            };
            let view = match reached {
                Ok(reply) => {
                    let (back, shot) = capture_jpeg(camera, plan.settle_frames, jpeg_quality).await;
                    camera = back;
                    shot.map(|view| (reply, view)).map_err(|e| e.to_string())
                }
                Err(e) => Err(e),
            };
            match view {
                Ok((reply, view)) => {
                    counters.incr(counters::VIEWS);
                    info!(
                        object = o,
                        view = v,
                        motion_ms = reply.motion_ms,
                        "view captured at its viewpoint"
                    );
                    views.push(view);
                }
                Err(reason) => {
                    counters.incr(counters::FAILED);
                    warn!(object = o, view = v, "view not taken: {reason}");
                    failed.push((o as u32, v as u32, reason));
                }
            }
        }
        if views.is_empty() {
            let reasons: Vec<String> = failed
                .iter()
                .filter(|f| f.0 == o as u32)
                .map(|f| format!("view {}: {}", f.1, f.2))
                .collect();
            return Err(ViewpointError::NoView {
                object: o,
                reasons: reasons.join("; "),
            }
            .into());
        }
        objects.push(SourceObject {
            name: format!("object{o}"),
            label: None,
            views,
        });
    }
    Ok(ArmMountedCapture {
        objects,
        poses: plan.objects.clone(),
        failed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_checks() {
        let mut plan = ViewpointPlan::default();
        assert_eq!(plan.viewpoints.len(), 4);
        assert!(matches!(plan.check(), Err(ViewpointError::NoObjects)));
        plan.objects.push(Pose {
            x_m: 0.4,
            y_m: 0.1,
            z_m: 0.0,
            yaw_rad: 0.0,
        });
        plan.check().unwrap();
        let p = plan.camera_pose(&plan.objects[0], &plan.viewpoints[1]);
        assert!(
            (p.z_m - 0.30).abs() < 1e-12 && (p.yaw_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-12
        );
        plan.viewpoints[0].height_m = f64::NAN;
        assert!(matches!(plan.check(), Err(ViewpointError::NotFinite(0))));
        let parsed: ViewpointPlan = serde_json::from_str(
            r#"{"objects": [{"x_m": 0.4, "y_m": 0.0, "z_m": 0.0, "yaw_rad": 0.0}]}"#,
        )
        .unwrap();
        assert_eq!(parsed.viewpoints.len(), 4);
        assert!(serde_json::from_str::<ViewpointPlan>(r#"{"bogus": 1}"#).is_err());
    }
}
