//! camera-edge's errors: each keeps the error it comes from.

use std::path::PathBuf;

use urs_bus::BusError;
use urs_camera::CameraError;
use urs_vision::{CalibrationError, SourceError};

use crate::dispatch::DispatchError;

/// Errors of camera-edge.
#[derive(Debug, thiserror::Error)]
pub enum EdgeError {
    /// The folder of views cannot be read.
    #[error("source: {0}")]
    Source(#[from] SourceError),
    /// The camera, or the capture plan on its pictures, failed.
    #[error("camera: {0}")]
    Camera(#[from] CameraError),
    /// The calibration file cannot be used.
    #[error("calibration: {0}")]
    Calibration(#[from] CalibrationError),
    /// The picture of the empty table cannot be read.
    #[error("background image {}: {source}", .path.display())]
    Background {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: image::ImageError,
    },
    /// The arm-mounted plan: its viewpoints file cannot be read or makes no sense, or no view
    /// of an object could be taken.
    #[error(transparent)]
    Viewpoints(#[from] crate::viewpoints::ViewpointError),
    /// The session cannot be built from the configuration given.
    #[error("session: {0}")]
    Session(String),
    /// A message of the session breaks the protocol's rules.
    #[error("session: {0}")]
    Protocol(#[from] urs_protocol::ProtocolError),
    /// The dispatcher gave up on the session.
    #[error("dispatch of session {session}: {source}")]
    Dispatch {
        /// The session.
        session: String,
        /// Why.
        #[source]
        source: DispatchError,
    },
    /// The state folder (the record of open sessions) cannot be used.
    #[error(transparent)]
    State(#[from] crate::record::RecordError),
    /// A blocking task (loading, decoding, localisation, capture) died.
    #[error("blocking task: {0}")]
    Task(#[from] tokio::task::JoinError),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}
