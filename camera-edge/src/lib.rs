//! camera-edge: turns the views of the objects in front of a camera into a sorting session.
//!
//! Out: `urs/<cell>/config/camera-edge/<session>` ([`urs_protocol::NodeConfig`], its
//! [`CameraConfig`]), `urs/<cell>/session/<s>/manifest` ([`urs_protocol::SessionManifest`]), then
//! every view as a [`urs_protocol::Frame`] on `urs/<cell>/session/<s>/frame/<worker>/<object>/<view>`,
//! and for each view the answer it took ([`urs_protocol::ViewAccepted`] on
//! `urs/<cell>/session/<s>/accepted/<object>/<view>`: consensus uses no other).
//! In: the liveliness tokens of the workers (`urs/<cell>/worker/<id>/<capacity>`) and, as
//! acknowledgements, the session's features and rejections (`.../features/<worker>/<o>/<v>`,
//! `.../rejected/<worker>/<o>/<v>`), each taken only from a worker its frame was sent to.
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
//! - [`inbox`]: the bounded (count and bytes) queues every subscription feeds;
//! - [`recovery`]: settling the sessions a dead camera-edge left open;
//! - [`lifecycle`]: a session's end (executed only on the arm-bridge's `session_complete`);
//! - [`record`]: the crash-safe record of open sessions, for a restart to settle;
//! - [`viewpoints`]: the arm-mounted plan (asks the arm-bridge for each viewpoint).

pub mod config;
pub mod dispatch;
mod error;
pub mod inbox;
pub mod lifecycle;
mod outcome;
pub mod prepare;
pub mod record;
pub mod recovery;
pub mod session;
pub mod state;
pub mod viewpoints;

use tracing::warn;
use urs_bus::Counters;
use urs_core::{SharedClock, SystemClock};

pub use config::{BackgroundModel, CameraConfig, GridLayout, Plan, PoseConfig, PoseSource};
pub use dispatch::{DispatchError, DispatchLimits, Dispatcher};
pub use error::EdgeError;
pub use lifecycle::{End, Failure, Lifecycle, Outcome, Phase};
pub use prepare::{
    check_camera_driver, located_poses, open_camera, prepare_from_config, prepare_live,
    prepare_session, prepare_session_with, PreparedSession,
};
pub use record::{RecordError, StateDir};
pub use recovery::{recover_open_sessions, Recovered};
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
    /// Requests for a frame again that were not answered: a view the session lacks, or one the
    /// asking worker has had again `max_attempts` times already.
    pub const RESENDS_REFUSED: &str = "frame_resends_refused";
    /// Samples on a session's decision, error or arm-status keys that could not be decoded (or
    /// broke the protocol's rules): ignored, they do not move the session on.
    pub const BAD_OUTCOMES: &str = "bad_outcome_samples";
    /// Times the cell was asked for a session's end (decision, arm status).
    pub const END_QUERIES: &str = "end_queries";
    /// Samples an inbox dropped: over its count or byte bound, or refused by its cheap check
    /// (a result for a view the session lacks, a payload over the limits).
    pub const SHED: &str = "samples_shed";
    /// Answers refused: for a view the session lacks, or from a worker the frame was not sent to.
    pub const REFUSED_ACKS: &str = "acks_refused";
    /// Workers taken out of dispatch for not answering.
    pub const WORKERS_BENCHED: &str = "workers_benched";
    /// Worker tokens refused (a benched worker, or over the dispatcher's bound).
    pub const WORKERS_REFUSED: &str = "worker_tokens_refused";
    /// Different manifests seen under the session's own id (the session is failed).
    pub const CONFLICTING_MANIFESTS: &str = "conflicting_manifests";
    /// Features in another feature space than the session's, from a worker the frame was sent
    /// to: not taken.
    pub const ANSWERS_WRONG_SPACE: &str = "answers_wrong_space";
    /// Workers taken out of a session for answering in another feature space.
    pub const WORKERS_EXCLUDED: &str = "workers_excluded_wrong_space";
}

/// The exit status of `urs node camera-edge` for a session that ran: 0 when it was executed,
/// [`EXIT_FAILED`] when it failed, [`EXIT_TIMED_OUT`] when camera-edge's own deadline passed
/// (no decision, or no `session_complete`, in time). Anything that stops camera-edge from
/// running the session (a bad configuration, the bus, a dispatch that gave up) exits 1.
pub fn exit_code(report: &DispatchReport) -> i32 {
    match (report.outcome, report.failure) {
        (Outcome::Executed, _) => 0,
        (Outcome::Failed, Some(Failure::Timeout)) => EXIT_TIMED_OUT,
        (Outcome::Failed, _) => EXIT_FAILED,
    }
}

/// Exit status of a session that failed (a session error, the arm refused or failed).
pub const EXIT_FAILED: i32 = 2;
/// Exit status of a session whose end did not come before camera-edge's deadline.
pub const EXIT_TIMED_OUT: i32 = 3;

/// Opens a Zenoh session, announces the effective configuration, settles the sessions a dead
/// camera-edge left open ([`recover_open_sessions`], with a state folder), builds the session
/// `plan` says and runs it to its end (`urs node camera-edge`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    config: &CameraConfig,
) -> Result<DispatchReport, EdgeError> {
    // A camera whose driver is not built in fails now, naming the feature, not mid-session.
    prepare::check_camera_driver(config)?;
    if config.feature_space.is_none() {
        // Said once per process, where a site reads its logs (docs/security.md).
        warn!(
            "no --feature-space declared: the first answer taken sets the session's feature \
             space, so a worker certificate that answers first decides the session alone"
        );
    }
    let clock: SharedClock = SystemClock::shared();
    let session = urs_bus::open(bus).await?;
    let counters = Counters::default();
    // The session id is fixed now, so that the announced configuration is the one that runs.
    let mut config = config.clone();
    let sid = prepare::session_id(&config, clock.now_ns());
    config.session = Some(sid.clone());
    let _announced =
        urs_bus::announce_config(&session, &config.cell, ROLE, &sid, &config, &counters).await?;
    let (recovered, settled_records) =
        recover_open_sessions(&session, &config, &counters, &clock).await?;
    let prepared = prepare_live(&session, &config, &clock, &counters).await?;
    let report = run_session_with_clock(&session, &prepared, &config, &counters, clock)
        .await
        .map(|mut r| {
            r.recovered = recovered;
            r.settled_records = settled_records;
            r
        });
    // Close cleanly so the last frames leave before the process exits.
    if let Err(e) = session.close().await {
        warn!("closing the zenoh session: {e}");
    }
    report
}
