//! urs-camera: the cameras of a cell and what a capture plan makes of their pictures; no bus, no
//! runtime (a capture blocks: callers run it on a thread of their own).
//!
//! Real cameras behind one [`Camera`] trait: GigE Vision / USB3 Vision through Aravis
//! ([`gige`], feature `gige`), V4L2 webcams ([`v4l2`], feature `v4l2`, Linux), and a
//! [`FileCamera`] that plays still images (tests, offline runs).
//!
//! A capture gives a [`CapturedFrame`]: RGB pixels, or the camera's own JPEG when it sends one
//! (MJPEG webcams), so a JPEG that is published anyway is not decoded and re-encoded.
//!
//! [`plan`]: how the captures of an overhead camera become the views of a session (segmentation
//! and poses through `urs-vision`).

pub mod file;
#[cfg(feature = "gige")]
pub mod gige;
pub mod mjpeg;
pub mod pixel;
pub mod plan;
pub mod settings;
#[cfg(all(feature = "v4l2", target_os = "linux"))]
pub mod v4l2;

use std::fmt;
use std::time::{SystemTime, UNIX_EPOCH};

use image::RgbImage;
use serde::{Deserialize, Serialize};
use urs_vision::{CalibrationError, DecodeError, LocateError};

pub use file::FileCamera;
pub use pixel::PixelFormat;
pub use settings::{CameraSettings, Region};

/// Errors of the camera drivers and the capture plans.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// No camera matches the id or address asked for.
    #[error("no camera {0:?} found (run with --list-cameras to see what is connected)")]
    NotFound(String),
    /// The camera exists but cannot be opened or its stream cannot be created.
    #[error("cannot open camera {id}: {reason}")]
    Open {
        /// The camera's id or address.
        id: String,
        /// What went wrong.
        reason: String,
    },
    /// A setting was refused by the camera or makes no sense.
    #[error("setting {name}: {reason}")]
    Setting {
        /// The setting (`exposure_us`, `region`, ...).
        name: &'static str,
        /// What went wrong.
        reason: String,
    },
    /// The settings file cannot be read or parsed, or its values make no sense.
    #[error("camera settings {path}: {source}")]
    Config {
        /// The file.
        path: String,
        /// What went wrong: the read, the parse or the check.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// No complete frame arrived in time.
    #[error("no complete frame within {timeout_ms} ms ({detail})")]
    Timeout {
        /// The timeout that passed.
        timeout_ms: u64,
        /// What was seen meanwhile (incomplete buffers, ...).
        detail: String,
    },
    /// The acquisition failed.
    #[error("capture: {0}")]
    Capture(String),
    /// The driver's stream failed (a V4L2 ioctl).
    #[error("capture: {0}")]
    Stream(#[source] std::io::Error),
    /// A pixel format this build cannot convert.
    #[error("unsupported pixel format {0}")]
    UnsupportedFormat(String),
    /// A buffer whose length does not match its format and size.
    #[error("{format} {width}x{height} needs {expected} bytes, the buffer has {actual}")]
    BufferLength {
        /// The pixel format.
        format: String,
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Bytes the format and size need.
        expected: usize,
        /// Bytes the buffer has.
        actual: usize,
    },
    /// A JPEG (MJPEG frame or a file) that is not valid, or an image JPEG cannot hold.
    #[error("jpeg: {0}")]
    Jpeg(String),
    /// The JPEG encoder failed.
    #[error("jpeg: {0}")]
    JpegEncode(#[source] jpeg_encoder::EncodingError),
    /// An image that does not decode.
    #[error(transparent)]
    Decode(#[from] DecodeError),
    /// An image file cannot be read or decoded.
    #[error("{path}: {reason}")]
    File {
        /// The file or folder.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// An image file or folder cannot be read.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: String,
        /// What went wrong.
        #[source]
        source: std::io::Error,
    },
    /// Encoding a view failed.
    #[error("encoding {what}: {source}")]
    Encode {
        /// What was encoded.
        what: &'static str,
        /// The encoder's error.
        #[source]
        source: image::ImageError,
    },
    /// Segmentation found no object in a capture.
    #[error("overhead capture: {0}")]
    Locate(#[from] LocateError),
    /// A located object has no pose on the table.
    #[error("pose of an object: {0}")]
    Calibration(#[from] CalibrationError),
    /// The driver `device` needs was left out of this build (its cargo feature is off, as it is
    /// by default): the message says which feature to build with.
    #[error("{}", disabled_message(feature, device))]
    BackendDisabled {
        /// The cargo feature to enable (`gige`, `v4l2`).
        feature: &'static str,
        /// The device asked for.
        device: String,
    },
}

/// How a camera is reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraKind {
    /// GenICam camera through Aravis (GigE Vision; USB3 Vision devices are listed too).
    Gige,
    /// A V4L2 device (`/dev/video*`).
    V4l2,
    /// Still images from disk ([`FileCamera`]).
    File,
}

impl fmt::Display for CameraKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Gige => "gige",
            Self::V4l2 => "v4l2",
            Self::File => "file",
        })
    }
}

/// What identifies a camera.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// The id to open it by (`settings.device`): Aravis device id, `/dev/videoN`, or a path.
    pub id: String,
    /// Vendor (V4L2: the driver).
    pub vendor: String,
    /// Model (V4L2: the card name).
    pub model: String,
    /// Backend.
    pub kind: CameraKind,
    /// Where it is: IP address (GigE), bus info (V4L2), path (file); empty when unknown.
    pub address: String,
}

impl fmt::Display for CameraInfo {
    /// One line, as `--list-cameras` prints it: `kind id vendor model address`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}\t{}\t{}\t{}\t{}",
            self.kind, self.id, self.vendor, self.model, self.address
        )
    }
}

/// The pixels of a captured frame.
#[derive(Debug, Clone)]
pub enum FramePixels {
    /// Converted to RGB.
    Rgb(RgbImage),
    /// The camera's own JPEG (MJPEG passthrough), already validated and with Huffman tables.
    Jpeg(Vec<u8>),
}

/// One frame from a camera.
#[derive(Debug, Clone)]
pub struct CapturedFrame {
    /// The pixels.
    pub pixels: FramePixels,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Capture time, nanoseconds: the camera's own clock when `timestamp_from_camera`, else the
    /// host's wall clock (Unix epoch) when the frame was received.
    pub timestamp_ns: u64,
    /// Whether `timestamp_ns` comes from the camera (its clock, not the host's epoch).
    pub timestamp_from_camera: bool,
    /// The host's wall clock (Unix epoch, nanoseconds) when the frame was received.
    pub received_ns: u64,
    /// The frame's id: the camera's block/frame id when it gives one, else a counter from 0.
    pub frame_id: u64,
}

impl CapturedFrame {
    /// The frame as RGB (a JPEG frame is decoded).
    pub fn to_rgb(&self) -> Result<RgbImage, CameraError> {
        match &self.pixels {
            FramePixels::Rgb(img) => Ok(img.clone()),
            FramePixels::Jpeg(bytes) => pixel::decode_jpeg(bytes),
        }
    }

    /// The frame as JPEG: a JPEG frame as it came, an RGB frame encoded at `quality` (1-100).
    pub fn to_jpeg(&self, quality: u8) -> Result<Vec<u8>, CameraError> {
        match &self.pixels {
            FramePixels::Rgb(img) => pixel::encode_jpeg(img, quality),
            FramePixels::Jpeg(bytes) => Ok(bytes.clone()),
        }
    }
}

/// A camera that captures frames one at a time.
pub trait Camera: Send {
    /// What the camera is.
    fn info(&self) -> CameraInfo;
    /// The next frame (blocks up to the camera's timeout).
    fn capture(&mut self) -> Result<CapturedFrame, CameraError>;
}

/// Every camera the enabled backends can see (Aravis discovery takes about a second), GigE
/// first, each backend's list sorted by id. A backend that fails is logged and contributes none.
pub fn list_cameras() -> Vec<CameraInfo> {
    #[allow(unused_mut)] // Both backends may be compiled out.
    let mut all = Vec::new();
    #[cfg(feature = "gige")]
    match gige::list() {
        Ok(found) => all.extend(found),
        Err(e) => tracing::warn!("gige discovery: {e}"),
    }
    #[cfg(all(feature = "v4l2", target_os = "linux"))]
    all.extend(v4l2::list());
    all
}

/// The driver [`open`] takes for `device`: a `/dev/video*` path is V4L2, an existing image file
/// or folder is a [`FileCamera`], anything else (an Aravis device id, an IP address, or nothing:
/// the first camera found) is GigE Vision.
pub fn driver_for(device: &str) -> CameraKind {
    if device.starts_with("/dev/video") {
        CameraKind::V4l2
    } else if !device.is_empty() && std::path::Path::new(device).exists() {
        CameraKind::File
    } else {
        CameraKind::Gige
    }
}

/// Whether this build has the driver `settings.device` needs ([`driver_for`]), without opening
/// anything: [`CameraError::BackendDisabled`], naming the cargo feature to enable, when it does
/// not. Nodes call it at start, so that a missing driver fails there and not mid-session.
pub fn check_driver(settings: &CameraSettings) -> Result<CameraKind, CameraError> {
    let device = settings.device.as_deref().unwrap_or("");
    let kind = driver_for(device);
    let built_in = match kind {
        CameraKind::File => true,
        CameraKind::V4l2 => cfg!(all(feature = "v4l2", target_os = "linux")),
        CameraKind::Gige => cfg!(feature = "gige"),
    };
    if built_in {
        return Ok(kind);
    }
    Err(CameraError::BackendDisabled {
        feature: feature_of(kind),
        device: device.to_string(),
    })
}

/// The cargo feature of a driver that needs one.
fn feature_of(kind: CameraKind) -> &'static str {
    match kind {
        CameraKind::V4l2 => "v4l2",
        _ => "gige",
    }
}

/// What [`CameraError::BackendDisabled`] says: the driver, the feature, what it needs.
fn disabled_message(feature: &str, device: &str) -> String {
    let (driver, needs) = match feature {
        "v4l2" => ("V4L2", "Linux only"),
        _ => (
            "GigE Vision (Aravis)",
            "needs libaravis-0.8: tools/aravis.sh or libaravis-dev",
        ),
    };
    let mut msg = format!(
        "camera {device:?} needs the {driver} driver, which is not built into this binary: \
         rebuild with `--features {feature}` (`cargo build --release -p urs --features {feature}`; \
         {needs})"
    );
    if feature == "gige" && !device.is_empty() {
        msg.push_str(&format!(
            "; {device:?} is no existing image file or folder, so it was taken for a GigE \
             camera's id or address"
        ));
    }
    msg
}

/// Opens the camera `settings.device` names: a `/dev/video*` path (V4L2), an existing image file
/// or folder ([`FileCamera`]), else an Aravis device id or IP address (none: the first GigE camera).
/// A driver left out of this build is [`CameraError::BackendDisabled`] ([`check_driver`]).
pub fn open(settings: &CameraSettings) -> Result<Box<dyn Camera>, CameraError> {
    let kind = check_driver(settings)?;
    let device = settings.device.as_deref().unwrap_or("");
    match kind {
        CameraKind::File => Ok(Box::new(FileCamera::open(device)?)),
        #[cfg(all(feature = "v4l2", target_os = "linux"))]
        CameraKind::V4l2 => Ok(Box::new(v4l2::V4l2Camera::open(settings)?)),
        #[cfg(feature = "gige")]
        CameraKind::Gige => Ok(Box::new(gige::GigeCamera::open(settings)?)),
        // check_driver refused the drivers compiled out.
        #[allow(unreachable_patterns)]
        other => Err(CameraError::BackendDisabled {
            feature: feature_of(other),
            device: device.to_string(),
        }),
    }
}

/// The host's wall clock, nanoseconds since the Unix epoch (0 if the clock is before it).
pub(crate) fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(device: &str) -> CameraSettings {
        CameraSettings {
            device: Some(device.into()),
            ..CameraSettings::default()
        }
    }

    #[test]
    fn drivers_are_chosen_by_the_device() {
        let dir = std::env::temp_dir().display().to_string();
        assert_eq!(driver_for("/dev/video0"), CameraKind::V4l2);
        assert_eq!(driver_for(&dir), CameraKind::File);
        assert_eq!(driver_for("192.168.1.20"), CameraKind::Gige);
        assert_eq!(driver_for(""), CameraKind::Gige);
        // Image files need no driver, whatever the build.
        assert_eq!(check_driver(&settings(&dir)).ok(), Some(CameraKind::File));
    }

    #[cfg(not(feature = "gige"))]
    #[test]
    fn a_gige_camera_without_the_driver_names_the_feature() {
        let s = settings("Aravis-Fake-GV01");
        let msg = check_driver(&s).map(|_| ()).unwrap_err().to_string();
        assert!(msg.contains("`--features gige`"), "{msg}");
        assert!(msg.contains("Aravis-Fake-GV01"), "{msg}");
        assert!(msg.contains("libaravis"), "{msg}");
        let opened = open(&s).map(|_| ()).unwrap_err().to_string();
        assert_eq!(opened, msg);
    }

    #[cfg(not(all(feature = "v4l2", target_os = "linux")))]
    #[test]
    fn a_v4l2_camera_without_the_driver_names_the_feature() {
        let msg = check_driver(&settings("/dev/video0"))
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(msg.contains("`--features v4l2`"), "{msg}");
    }
}
