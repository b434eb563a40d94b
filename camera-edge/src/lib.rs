//! camera-edge: turns the views of the objects in front of a camera into a sorting session.
//!
//! Out: `urs/<cell>/config/camera-edge/<session>` ([`urs_protocol::NodeConfig`], its
//! [`CameraConfig`]), `urs/<cell>/session/<s>/manifest` ([`urs_protocol::SessionManifest`]), then
//! every view as a [`urs_protocol::Frame`] on `urs/<cell>/session/<s>/frame/<worker>/<object>/<view>`.
//! In: the liveliness tokens of the workers (`urs/<cell>/worker/<id>/<capacity>`) and, as
//! acknowledgements, the session's features and rejections.
//!
//! Zenoh has no work queue, so camera-edge is the dispatcher: each frame goes to one live worker
//! with free capacity; it stays in camera-edge's buffer until its features (or a rejection) come
//! back, and goes to another worker when its worker's token disappears or the ack times out.
//! Several camera-edges can share the same workers: each bounds its own in-flight frames.
//!
//! The node is a shell over pure crates: the images, localisation and calibration are
//! `urs-vision`'s, the cameras and capture plans `urs-camera`'s.
//!
//! - [`config`]: the node's configuration;
//! - [`prepare`]: the session's manifest and frames, from a folder or a camera (off the runtime);
//! - [`dispatch`]: which worker gets which frame, acks and re-dispatch (pure, clock injected);
//! - [`session`]: the session on the bus; [`state`]: its state served to a late consensus;
//! - [`viewpoints`]: the arm-mounted plan (asks the arm-bridge for each viewpoint).

pub mod config;
pub mod dispatch;
mod error;
pub mod prepare;
pub mod session;
pub mod state;
pub mod viewpoints;

use tracing::warn;
use urs_bus::Counters;
use urs_core::{SharedClock, SystemClock};

pub use config::{BackgroundModel, CameraConfig, GridLayout, Plan, PoseConfig, PoseSource};
pub use dispatch::{DispatchError, DispatchLimits, Dispatcher};
pub use error::EdgeError;
pub use prepare::{
    located_poses, open_camera, prepare_from_config, prepare_live, prepare_session,
    prepare_session_with, PreparedSession,
};
pub use session::{run_session, run_session_with_clock, DispatchReport};

/// The role camera-edge announces its configuration under.
pub const ROLE: &str = "camera-edge";

/// Counter names of camera-edge.
pub mod counters {
    /// Frames published (a re-dispatch counts again).
    pub const FRAMES_SENT: &str = "frames_sent";
    /// Frames sent again after their worker vanished or timed out.
    pub const REDISPATCHED: &str = "frames_redispatched";
    /// Frames a worker rejected.
    pub const REJECTED: &str = "frames_rejected_by_worker";
    /// Acks for frames already acknowledged (duplicates from a retry).
    pub const DUPLICATE_ACKS: &str = "duplicate_acks";
    /// Result samples that could not be decoded.
    pub const BAD_ACKS: &str = "bad_acks";
    /// Frames sent again because a worker asked for one it had received damaged.
    pub const RESENT: &str = "frames_resent_on_request";
}

/// Opens a Zenoh session, announces the effective configuration, builds the session `plan` says
/// and runs it to the last acknowledgement (`urs node camera-edge`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    config: &CameraConfig,
) -> Result<DispatchReport, EdgeError> {
    let clock: SharedClock = SystemClock::shared();
    let session = urs_bus::open(bus).await?;
    let counters = Counters::default();
    // The session id is fixed now, so that the announced configuration is the one that runs.
    let mut config = config.clone();
    let sid = prepare::session_id(&config, clock.now_ns());
    config.session = Some(sid.clone());
    let _announced =
        urs_bus::announce_config(&session, &config.cell, ROLE, &sid, &config, &counters).await?;
    let prepared = prepare_live(&session, &config, &clock, &counters).await?;
    let report = run_session_with_clock(&session, &prepared, &config, &counters, clock).await;
    // Close cleanly so the last frames leave before the process exits.
    if let Err(e) = session.close().await {
        warn!("closing the zenoh session: {e}");
    }
    report
}
