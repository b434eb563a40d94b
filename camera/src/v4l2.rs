//! V4L2 cameras (`/dev/video*`: UVC webcams, capture cards) through `linuxvideo` (pure Rust,
//! no libv4l, no bindgen).
//!
//! The format is negotiated by [`choose_format`], a pure function of what the device offers:
//! MJPEG when offered at the requested size (the frames are passed through as JPEG, with the
//! standard Huffman tables added when missing, [`super::mjpeg::fix_frame`]), else YUYV
//! (converted to RGB), else RGB3, else GREY, else MJPEG at another size; each at the offered
//! size nearest the request. Exposure and gain are left to the device (not set through V4L2
//! controls yet).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use linuxvideo::format::{FrameSizes, PixFormat, PixelFormat as Fourcc};
use linuxvideo::{BufType, CapabilityFlags, Device, Fract};
use tracing::{debug, warn};

use crate::pixel::{to_rgb, yuyv_to_rgb, PixelFormat};
use crate::settings::CameraSettings;
use crate::{mjpeg, now_ns, Camera, CameraError, CameraInfo, CameraKind, CapturedFrame};
use crate::{FramePixels, Region};

/// MJPEG: JPEG frames, usually without Huffman tables.
pub const MJPG: [u8; 4] = *b"MJPG";
/// JPEG: as MJPEG on some drivers.
pub const JPEG: [u8; 4] = *b"JPEG";
/// YUYV 4:2:2.
pub const YUYV: [u8; 4] = *b"YUYV";
/// Packed 8-bit RGB.
pub const RGB3: [u8; 4] = *b"RGB3";
/// 8-bit grey.
pub const GREY: [u8; 4] = *b"GREY";

/// The sizes a device offers for one format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OfferedSizes {
    /// A list of sizes (UVC webcams).
    Discrete(Vec<(u32, u32)>),
    /// Any size in a range, on a grid (`step` 1 for continuous).
    Stepwise {
        /// Smallest (width, height).
        min: (u32, u32),
        /// Largest (width, height).
        max: (u32, u32),
        /// Width and height steps.
        step: (u32, u32),
    },
}

impl OfferedSizes {
    /// The largest size offered (by area).
    fn largest(&self) -> Option<(u32, u32)> {
        match self {
            Self::Discrete(sizes) => sizes
                .iter()
                .copied()
                .max_by_key(|&(w, h)| u64::from(w) * u64::from(h)),
            Self::Stepwise { max, .. } => Some(*max),
        }
    }

    fn contains(&self, size: (u32, u32)) -> bool {
        self.nearest(size) == Some(size)
    }

    /// The offered size nearest `want` (sum of the width and height differences; ties go to
    /// the larger size).
    fn nearest(&self, want: (u32, u32)) -> Option<(u32, u32)> {
        let distance = |(w, h): (u32, u32)| want.0.abs_diff(w) + want.1.abs_diff(h);
        match self {
            Self::Discrete(sizes) => sizes.iter().copied().min_by(|&a, &b| {
                distance(a)
                    .cmp(&distance(b))
                    .then((u64::from(b.0) * u64::from(b.1)).cmp(&(u64::from(a.0) * u64::from(a.1))))
            }),
            Self::Stepwise { min, max, step } => {
                let snap = |v: u32, lo: u32, hi: u32, step: u32| {
                    let step = step.max(1);
                    let v = v.clamp(lo, hi.max(lo));
                    let k = (v - lo + step / 2) / step;
                    (lo + k * step).min(hi.max(lo))
                };
                Some((
                    snap(want.0, min.0, max.0, step.0),
                    snap(want.1, min.1, max.1, step.1),
                ))
            }
        }
    }
}

/// One format a device offers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OfferedFormat {
    /// The V4L2 fourcc (`MJPG`, `YUYV`, ...).
    pub fourcc: [u8; 4],
    /// Its sizes.
    pub sizes: OfferedSizes,
}

/// The format and size to ask the device for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FormatChoice {
    /// The fourcc.
    pub fourcc: [u8; 4],
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
}

/// Chooses what to capture from what is offered, for a requested size (none: the largest size
/// any usable format offers). MJPEG when offered at exactly that size; else YUYV, RGB3, GREY,
/// MJPEG/JPEG in this order, the first offered, at its size nearest the request. None when no
/// offered format is usable.
pub fn choose_format(offered: &[OfferedFormat], want: Option<(u32, u32)>) -> Option<FormatChoice> {
    let usable = |f: &&OfferedFormat| [MJPG, JPEG, YUYV, RGB3, GREY].contains(&f.fourcc);
    let target = match want {
        Some(size) => size,
        None => offered
            .iter()
            .filter(usable)
            .filter_map(|f| f.sizes.largest())
            .max_by_key(|&(w, h)| u64::from(w) * u64::from(h))?,
    };
    let find = |fourcc: [u8; 4]| offered.iter().find(|f| f.fourcc == fourcc);
    for jpeg in [MJPG, JPEG] {
        if let Some(f) = find(jpeg).filter(|f| f.sizes.contains(target)) {
            return Some(FormatChoice {
                fourcc: f.fourcc,
                width: target.0,
                height: target.1,
            });
        }
    }
    for fourcc in [YUYV, RGB3, GREY, MJPG, JPEG] {
        if let Some((width, height)) = find(fourcc).and_then(|f| f.sizes.nearest(target)) {
            return Some(FormatChoice {
                fourcc,
                width,
                height,
            });
        }
    }
    None
}

fn fourcc_name(fourcc: [u8; 4]) -> String {
    String::from_utf8_lossy(&fourcc).into_owned()
}

fn open_error(path: &Path, reason: impl ToString) -> CameraError {
    CameraError::Open {
        id: path.display().to_string(),
        reason: reason.to_string(),
    }
}

fn info_of(path: &Path, device: &Device) -> Option<CameraInfo> {
    let caps = device.capabilities().ok()?;
    if !caps
        .device_capabilities()
        .contains(CapabilityFlags::VIDEO_CAPTURE)
    {
        // Metadata nodes of UVC cameras and output devices.
        return None;
    }
    Some(CameraInfo {
        id: path.display().to_string(),
        vendor: caps.driver().to_string(),
        model: caps.card().to_string(),
        kind: CameraKind::V4l2,
        address: caps.bus_info().to_string(),
    })
}

/// The V4L2 capture devices (`/dev/video*` that can capture video), sorted by path. None when
/// there is no `/dev/video*`; a node that cannot be opened is logged and skipped.
pub fn list() -> Vec<CameraInfo> {
    let Ok(dir) = std::fs::read_dir("/dev") else {
        return Vec::new();
    };
    let mut paths: Vec<PathBuf> = dir
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("video"))
        })
        .collect();
    paths.sort();
    paths
        .into_iter()
        .filter_map(|p| match Device::open(&p) {
            Ok(device) => info_of(&p, &device),
            Err(e) => {
                warn!("{}: {e}", p.display());
                None
            }
        })
        .collect()
}

fn offered_formats(device: &Device) -> Result<Vec<OfferedFormat>, std::io::Error> {
    let mut out = Vec::new();
    for desc in device.formats(BufType::VIDEO_CAPTURE) {
        let fourcc = desc?.pixel_format();
        let sizes = match device.frame_sizes(fourcc) {
            Ok(FrameSizes::Discrete(sizes)) => {
                OfferedSizes::Discrete(sizes.iter().map(|s| (s.width(), s.height())).collect())
            }
            Ok(FrameSizes::Stepwise(s)) | Ok(FrameSizes::Continuous(s)) => OfferedSizes::Stepwise {
                min: (s.min_width(), s.min_height()),
                max: (s.max_width(), s.max_height()),
                step: (s.step_width(), s.step_height()),
            },
            Err(e) => {
                debug!("no frame sizes for {:?}: {e}", fourcc);
                continue;
            }
        };
        out.push(OfferedFormat {
            fourcc: fourcc.as_fourcc(),
            sizes,
        });
    }
    Ok(out)
}

/// An open V4L2 camera, streaming (memory-mapped buffers).
pub struct V4l2Camera {
    info: CameraInfo,
    stream: linuxvideo::stream::ReadStream,
    fourcc: [u8; 4],
    width: u32,
    height: u32,
    bytes_per_line: u32,
    timeout: Duration,
    frame_id: u64,
    /// Buffers the driver flagged as corrupt, or MJPEG frames that failed the checks.
    pub bad_frames: u64,
}

impl V4l2Camera {
    /// Opens `settings.device` (default `/dev/video0`), negotiates the format for
    /// `settings.region`'s size (its offset is ignored: V4L2 has no region of interest here) and
    /// `settings.frame_rate_hz`, and starts streaming.
    pub fn open(settings: &CameraSettings) -> Result<Self, CameraError> {
        settings.validate()?;
        let path = PathBuf::from(settings.device.as_deref().unwrap_or("/dev/video0"));
        let device = Device::open(&path).map_err(|e| open_error(&path, e))?;
        let info = info_of(&path, &device)
            .ok_or_else(|| open_error(&path, "not a video capture device"))?;
        let offered = offered_formats(&device).map_err(|e| open_error(&path, e))?;
        let want = settings
            .region
            .map(|Region { width, height, .. }| (width, height));
        if settings.pixel_format != PixelFormat::Auto {
            warn!(
                "{}: pixel_format {} ignored, V4L2 formats are negotiated",
                path.display(),
                settings.pixel_format
            );
        }
        let choice = choose_format(&offered, want).ok_or_else(|| {
            let names: Vec<String> = offered.iter().map(|f| fourcc_name(f.fourcc)).collect();
            open_error(
                &path,
                format!("offers no usable format (MJPG, YUYV, RGB3, GREY), only {names:?}"),
            )
        })?;
        let capture = device
            .video_capture(PixFormat::new(
                choice.width,
                choice.height,
                Fourcc::from_fourcc(choice.fourcc),
            ))
            .map_err(|e| open_error(&path, e))?;
        let format = capture.format();
        let (fourcc, width, height, bytes_per_line) = (
            format.pixel_format().as_fourcc(),
            format.width(),
            format.height(),
            format.bytes_per_line(),
        );
        if ![MJPG, JPEG, YUYV, RGB3, GREY].contains(&fourcc) {
            return Err(open_error(
                &path,
                format!("the driver chose format {}", fourcc_name(fourcc)),
            ));
        }
        // Frame interval 1/rate, in thousandths so fractional rates survive.
        let rate_milli = (settings.frame_rate_hz * 1000.0).round().max(1.0) as u32;
        match capture.set_frame_interval(Fract::new(1000, rate_milli)) {
            Ok(got) => debug!("frame interval {got:?}"),
            Err(e) => warn!("{}: frame rate not set: {e}", path.display()),
        }
        let stream = capture.into_stream().map_err(|e| open_error(&path, e))?;
        debug!(
            "{}: {} {width}x{height}",
            path.display(),
            fourcc_name(fourcc)
        );
        Ok(Self {
            info,
            stream,
            fourcc,
            width,
            height,
            bytes_per_line,
            timeout: Duration::from_millis(settings.timeout_ms),
            frame_id: 0,
            bad_frames: 0,
        })
    }

    /// The negotiated fourcc and size.
    pub fn format(&self) -> FormatChoice {
        FormatChoice {
            fourcc: self.fourcc,
            width: self.width,
            height: self.height,
        }
    }

    fn convert(&self, data: &[u8]) -> Result<FramePixels, CameraError> {
        let (w, h) = (self.width, self.height);
        if self.fourcc == MJPG || self.fourcc == JPEG {
            return Ok(FramePixels::Jpeg(mjpeg::fix_frame(data)?));
        }
        let packed_row = match self.fourcc {
            YUYV => (w as usize).div_ceil(2) * 4,
            RGB3 => w as usize * 3,
            _ => w as usize,
        };
        let packed = unpad(data, packed_row, self.bytes_per_line as usize, h as usize)?;
        let img = match self.fourcc {
            YUYV => yuyv_to_rgb(w, h, &packed)?,
            RGB3 => to_rgb(PixelFormat::Rgb8, w, h, &packed)?,
            _ => to_rgb(PixelFormat::Mono8, w, h, &packed)?,
        };
        Ok(FramePixels::Rgb(img))
    }
}

/// The rows of a buffer whose lines are `stride` bytes apart, without the padding.
fn unpad(data: &[u8], row: usize, stride: usize, rows: usize) -> Result<Vec<u8>, CameraError> {
    let stride = stride.max(row);
    let need = if rows == 0 {
        0
    } else {
        stride * (rows - 1) + row
    };
    if data.len() < need {
        return Err(CameraError::Capture(format!(
            "frame of {} bytes, {rows} rows of {row} bytes every {stride} need {need}",
            data.len()
        )));
    }
    Ok((0..rows)
        .flat_map(|r| &data[r * stride..r * stride + row])
        .copied()
        .collect())
}

impl Camera for V4l2Camera {
    fn info(&self) -> CameraInfo {
        self.info.clone()
    }

    fn capture(&mut self) -> Result<CapturedFrame, CameraError> {
        let deadline = Instant::now() + self.timeout;
        let mut bad = 0u64;
        loop {
            // `dequeue` blocks without a timeout: wait for a filled buffer first.
            let ready = !self.stream.will_block().map_err(CameraError::Stream)?;
            if !ready {
                if Instant::now() >= deadline {
                    return Err(CameraError::Timeout {
                        timeout_ms: self.timeout.as_millis() as u64,
                        detail: format!("{bad} corrupt frames"),
                    });
                }
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
            let (data, corrupt) = self
                .stream
                .dequeue(|buf| Ok((buf.to_vec(), buf.is_error())))
                .map_err(CameraError::Stream)?;
            let received_ns = now_ns();
            let pixels = if corrupt {
                Err(CameraError::Capture("the driver flagged the buffer".into()))
            } else {
                self.convert(&data)
            };
            match pixels {
                Ok(pixels) => {
                    let frame_id = self.frame_id;
                    self.frame_id += 1;
                    return Ok(CapturedFrame {
                        pixels,
                        width: self.width,
                        height: self.height,
                        timestamp_ns: received_ns,
                        timestamp_from_camera: false,
                        received_ns,
                        frame_id,
                    });
                }
                Err(e) => {
                    bad += 1;
                    self.bad_frames += 1;
                    debug!("{}: frame dropped: {e}", self.info.id);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn discrete(fourcc: [u8; 4], sizes: &[(u32, u32)]) -> OfferedFormat {
        OfferedFormat {
            fourcc,
            sizes: OfferedSizes::Discrete(sizes.to_vec()),
        }
    }

    const WEBCAM: [(u32, u32); 4] = [(640, 480), (1280, 720), (1920, 1080), (320, 240)];

    #[test]
    fn mjpeg_at_the_requested_size_wins() {
        let offered = [
            discrete(YUYV, &WEBCAM),
            discrete(MJPG, &[(1920, 1080), (1280, 720), (640, 480)]),
        ];
        let c = choose_format(&offered, Some((1280, 720))).unwrap();
        assert_eq!((c.fourcc, c.width, c.height), (MJPG, 1280, 720));
        // No request: the largest size, which MJPEG offers.
        let c = choose_format(&offered, None).unwrap();
        assert_eq!((c.fourcc, c.width, c.height), (MJPG, 1920, 1080));
    }

    #[test]
    fn yuyv_at_the_nearest_size_when_mjpeg_lacks_the_size() {
        let offered = [
            discrete(MJPG, &[(1920, 1080)]),
            discrete(YUYV, &[(640, 480), (1280, 720)]),
        ];
        let c = choose_format(&offered, Some((800, 600))).unwrap();
        assert_eq!((c.fourcc, c.width, c.height), (YUYV, 640, 480));
        let c = choose_format(&offered, Some((1200, 700))).unwrap();
        assert_eq!((c.fourcc, c.width, c.height), (YUYV, 1280, 720));
        // Ties go to the larger size.
        let offered = [discrete(YUYV, &[(600, 400), (800, 600)])];
        let c = choose_format(&offered, Some((700, 500))).unwrap();
        assert_eq!((c.width, c.height), (800, 600));
    }

    #[test]
    fn rgb3_then_grey_then_mjpeg_elsewhere() {
        let offered = [discrete(GREY, &WEBCAM), discrete(RGB3, &[(320, 240)])];
        let c = choose_format(&offered, Some((640, 480))).unwrap();
        assert_eq!((c.fourcc, c.width, c.height), (RGB3, 320, 240));
        let offered = [discrete(GREY, &WEBCAM), discrete(*b"H264", &WEBCAM)];
        assert_eq!(
            choose_format(&offered, Some((640, 480))).unwrap().fourcc,
            GREY
        );
        let offered = [discrete(MJPG, &[(1280, 720)])];
        let c = choose_format(&offered, Some((640, 480))).unwrap();
        assert_eq!((c.fourcc, c.width, c.height), (MJPG, 1280, 720));
        assert!(choose_format(&[discrete(*b"H264", &WEBCAM)], None).is_none());
        assert!(choose_format(&[], Some((640, 480))).is_none());
    }

    #[test]
    fn stepwise_sizes_snap_to_the_grid() {
        let offered = [OfferedFormat {
            fourcc: YUYV,
            sizes: OfferedSizes::Stepwise {
                min: (48, 32),
                max: (1920, 1080),
                step: (16, 8),
            },
        }];
        let c = choose_format(&offered, Some((641, 479))).unwrap();
        assert_eq!((c.width, c.height), (640, 480));
        let c = choose_format(&offered, Some((4000, 10))).unwrap();
        assert_eq!((c.width, c.height), (1920, 32));
        let c = choose_format(&offered, None).unwrap();
        assert_eq!((c.width, c.height), (1920, 1080));
    }

    #[test]
    fn padded_rows_are_unpadded() {
        let data = [1, 2, 0, 0, 3, 4, 0, 0];
        assert_eq!(unpad(&data, 2, 4, 2).unwrap(), vec![1, 2, 3, 4]);
        assert_eq!(unpad(&data[..6], 2, 4, 2).unwrap(), vec![1, 2, 3, 4]);
        assert!(unpad(&data[..5], 2, 4, 2).is_err());
        assert_eq!(unpad(&[], 2, 0, 0).unwrap(), Vec::<u8>::new());
    }

    #[test]
    fn no_video_devices_here_lists_none_or_only_capture_devices() {
        for info in list() {
            assert_eq!(info.kind, CameraKind::V4l2);
            assert!(info.id.starts_with("/dev/video"));
        }
    }
}
