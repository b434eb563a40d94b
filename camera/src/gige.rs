//! GenICam cameras (GigE Vision; USB3 Vision too) through the system's Aravis 0.8.
//!
//! A camera keeps the last client's settings, so [`GigeCamera::open`] sets every one of
//! [`CameraSettings`] explicitly. GigE cameras are opened by IP address (a device id is looked up
//! in the discovery list first): as root, Aravis otherwise listens with a packet socket on an
//! interface of its choosing and may receive nothing. The packet socket is disabled (the stream
//! uses a plain UDP socket, whose buffer is sized to the payload: with a fixed small buffer most
//! packets are lost). Acquisition is continuous into a bounded pool of `buffer_count` buffers;
//! [`GigeCamera::capture`] pops the next complete one and gives it back to the pool at once.

use std::collections::BTreeMap;
use std::net::IpAddr;
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use aravis::glib::prelude::Cast;
use aravis::prelude::*;
use aravis::{
    AcquisitionMode, Aravis, Auto, Buffer, BufferPayloadType, BufferStatus, GvPacketSizeAdjustment,
    GvStream, GvStreamOption, GvStreamSocketBuffer, Stream,
};
use serde::Serialize;
use tracing::{debug, warn};

use crate::pixel::{to_rgb, PixelFormat};
use crate::settings::CameraSettings;
use crate::{now_ns, Camera, CameraError, CameraInfo, CameraKind, CapturedFrame, FramePixels};

/// Aravis's global state may be taken once per process; discovery goes through this lock.
static ARAVIS: OnceLock<Option<Mutex<Aravis>>> = OnceLock::new();

fn aravis() -> Result<MutexGuard<'static, Aravis>, CameraError> {
    let cell = ARAVIS.get_or_init(|| Aravis::initialize().ok().map(Mutex::new));
    let lock = cell.as_ref().ok_or_else(|| {
        CameraError::Capture("Aravis was initialised elsewhere in this process".into())
    })?;
    // A panic while listing leaves nothing half-done in Aravis: the poisoned lock is usable.
    Ok(lock.lock().unwrap_or_else(|p| p.into_inner()))
}

fn to_aravis(format: PixelFormat) -> Option<aravis::PixelFormat> {
    Some(match format {
        PixelFormat::Auto => return None,
        PixelFormat::Mono8 => aravis::PixelFormat::MONO_8,
        PixelFormat::Mono16 => aravis::PixelFormat::MONO_16,
        PixelFormat::Rgb8 => aravis::PixelFormat::RGB_8_PACKED,
        PixelFormat::BayerRg8 => aravis::PixelFormat::BAYER_RG_8,
        PixelFormat::BayerGr8 => aravis::PixelFormat::BAYER_GR_8,
        PixelFormat::BayerGb8 => aravis::PixelFormat::BAYER_GB_8,
        PixelFormat::BayerBg8 => aravis::PixelFormat::BAYER_BG_8,
    })
}

fn from_aravis(format: aravis::PixelFormat) -> Option<PixelFormat> {
    PixelFormat::CONCRETE
        .into_iter()
        .find(|&f| to_aravis(f) == Some(format))
}

/// The GigE Vision and USB3 Vision cameras on the network and the bus (a discovery broadcast
/// on every interface, about a second), sorted by id.
pub fn list() -> Result<Vec<CameraInfo>, CameraError> {
    let devices = aravis()?.get_device_list();
    let mut out: Vec<CameraInfo> = devices
        .into_iter()
        .map(|d| CameraInfo {
            id: d.id.to_string_lossy().into_owned(),
            vendor: d.vendor.to_string_lossy().into_owned(),
            model: d.model.to_string_lossy().into_owned(),
            kind: CameraKind::Gige,
            address: d.address.to_string_lossy().into_owned(),
        })
        .collect();
    out.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(out)
}

/// What went wrong with the buffers of a stream, and the stream's own counters.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct GigeStats {
    /// Complete frames returned by `capture`.
    pub frames: u64,
    /// Buffers that came back incomplete (missing packets, packet timeout, wrong packet id).
    pub incomplete: u64,
    /// Buffers whose image did not fit the buffer.
    pub size_mismatch: u64,
    /// Buffers aborted by the stream.
    pub aborted: u64,
    /// Buffers failed for another reason, or whose payload is not an image.
    pub other_failures: u64,
    /// `capture` calls that got no buffer at all within the timeout.
    pub timeouts: u64,
    /// Frames never seen: gaps in the frame ids of the buffers that came back (the pool was
    /// empty, or the camera skipped them).
    pub dropped: u64,
    /// The stream's completed buffers (`arv_stream_get_statistics`).
    pub stream_completed: u64,
    /// The stream's failed buffers.
    pub stream_failures: u64,
    /// The stream's underruns (a frame arrived when no buffer was free).
    pub stream_underruns: u64,
    /// Packets the camera re-sent on request (`arv_gv_stream_get_statistics`).
    pub resent_packets: u64,
    /// Packets that never arrived.
    pub missing_packets: u64,
    /// Every integer counter the stream reports, by Aravis's name (`n_missing_frames`, ...).
    pub stream_info: BTreeMap<String, u64>,
}

/// An open GenICam camera, acquiring.
pub struct GigeCamera {
    info: CameraInfo,
    // Dropped before the camera (field order): the stream holds the device.
    stream: Stream,
    camera: aravis::Camera,
    timeout: Duration,
    last_frame_id: Option<u64>,
    stats: GigeStats,
    format: PixelFormat,
    region: (i32, i32, i32, i32),
    frame_rate_hz: Option<f64>,
}

fn glib_err(name: &'static str) -> impl Fn(aravis::glib::Error) -> CameraError {
    move |e| CameraError::Setting {
        name,
        reason: e.to_string(),
    }
}

fn open_err(id: &str) -> impl Fn(aravis::glib::Error) -> CameraError + '_ {
    move |e| CameraError::Open {
        id: id.to_string(),
        reason: e.to_string(),
    }
}

/// The name to open a camera by: an IP address as given; a device id, physical id or address
/// looked up in the discovery list (a GigE camera then by its address); none, the first found.
fn resolve(device: Option<&str>) -> Result<String, CameraError> {
    if let Some(d) = device {
        if d.parse::<IpAddr>().is_ok() {
            return Ok(d.to_string());
        }
    }
    let found = aravis()?.get_device_list();
    let by_address = |d: &aravis::DeviceInfo| {
        let address = d.address.to_string_lossy();
        if d.protocol.to_string_lossy() == "GigEVision" && address.parse::<IpAddr>().is_ok() {
            address.into_owned()
        } else {
            d.id.to_string_lossy().into_owned()
        }
    };
    match device {
        None => found
            .iter()
            .map(by_address)
            .next()
            .ok_or_else(|| CameraError::NotFound("any GigE camera".into())),
        Some(want) => found
            .iter()
            .find(|d| {
                [&d.id, &d.physical_id, &d.address]
                    .iter()
                    .any(|s| s.to_string_lossy() == want)
            })
            .map(by_address)
            .ok_or_else(|| CameraError::NotFound(want.to_string())),
    }
}

impl GigeCamera {
    /// Opens the camera `settings.device` names (see [`CameraSettings::device`]), applies every
    /// setting and starts acquiring.
    pub fn open(settings: &CameraSettings) -> Result<Self, CameraError> {
        settings.validate()?;
        let name = resolve(settings.device.as_deref())?;
        let camera = aravis::Camera::new(Some(&name)).map_err(open_err(&name))?;
        // A previous client may have left it acquiring.
        if let Err(e) = camera.stop_acquisition() {
            debug!("{name}: stop_acquisition: {e}");
        }
        let Applied {
            format,
            region,
            frame_rate_hz,
        } = apply(&camera, settings, &name)?;
        if camera.is_gv_device() {
            match settings.packet_size {
                Some(size) => {
                    camera.gv_set_packet_size_adjustment(GvPacketSizeAdjustment::Never);
                    camera
                        .gv_set_packet_size(size as i32)
                        .map_err(glib_err("packet_size"))?;
                }
                None => camera
                    .gv_auto_packet_size()
                    .map_err(glib_err("packet_size"))?,
            }
            camera.gv_set_stream_options(GvStreamOption::PACKET_SOCKET_DISABLED);
        }
        camera
            .set_acquisition_mode(AcquisitionMode::Continuous)
            .map_err(glib_err("acquisition_mode"))?;
        let payload = camera.payload().map_err(open_err(&name))?;
        let stream = camera.create_stream().map_err(open_err(&name))?;
        if let Some(gv) = stream.dynamic_cast_ref::<GvStream>() {
            gv.set_socket_buffer(GvStreamSocketBuffer::Auto);
        }
        for _ in 0..settings.buffer_count {
            stream.push_buffer(Buffer::new_allocate(payload as usize));
        }
        camera.start_acquisition().map_err(open_err(&name))?;
        let text = |r: Result<aravis::glib::GString, aravis::glib::Error>| {
            r.map(|s| s.to_string()).unwrap_or_default()
        };
        let info = CameraInfo {
            id: text(camera.device_id()),
            vendor: text(camera.vendor_name()),
            model: text(camera.model_name()),
            kind: CameraKind::Gige,
            address: name.clone(),
        };
        debug!(
            "{name}: {format} {}x{} at {:?} Hz, payload {payload} bytes, {} buffers",
            region.2, region.3, frame_rate_hz, settings.buffer_count
        );
        Ok(Self {
            info,
            stream,
            camera,
            timeout: Duration::from_millis(settings.timeout_ms),
            last_frame_id: None,
            stats: GigeStats::default(),
            format,
            region,
            frame_rate_hz,
        })
    }

    /// The pixel format in use.
    pub fn pixel_format(&self) -> PixelFormat {
        self.format
    }

    /// The region of the sensor in use, as the camera reports it.
    pub fn region(&self) -> urs_protocol::Roi {
        let r = self.region;
        let u = |v: i32| u32::try_from(v).unwrap_or(0);
        urs_protocol::Roi {
            x: u(r.0),
            y: u(r.1),
            width: u(r.2),
            height: u(r.3),
        }
    }

    /// The frame rate the camera reports after setting it (none: it has no frame rate control).
    pub fn frame_rate_hz(&self) -> Option<f64> {
        self.frame_rate_hz
    }

    /// The counters so far, with the stream's own.
    pub fn stats(&self) -> GigeStats {
        let mut s = self.stats.clone();
        let (completed, failures, underruns) = self.stream.statistics();
        s.stream_completed = completed;
        s.stream_failures = failures;
        s.stream_underruns = underruns;
        if let Some(gv) = self.stream.dynamic_cast_ref::<GvStream>() {
            let (resent, missing) = gv.statistics();
            s.resent_packets = resent;
            s.missing_packets = missing;
        }
        for id in 0..self.stream.n_infos() {
            if self.stream.info_type(id) == aravis::glib::Type::U64 {
                if let Some(name) = self.stream.info_name(id) {
                    s.stream_info
                        .insert(name.to_string(), self.stream.info_uint64(id));
                }
            }
        }
        s
    }

    /// Throws away the frames waiting in the pool (their buffers go back to it), so the next
    /// `capture` returns a frame taken after this call.
    pub fn flush(&mut self) -> usize {
        let mut n = 0;
        while let Some(buffer) = self.stream.try_pop_buffer() {
            self.note_frame_id(buffer.frame_id());
            self.stream.push_buffer(buffer);
            n += 1;
        }
        n
    }

    fn note_frame_id(&mut self, id: u64) {
        if let Some(last) = self.last_frame_id {
            // GigE Vision 1.x block ids are 16 bits and wrap; a smaller id is a wrap or a
            // restart, not a loss.
            if id > last + 1 {
                self.stats.dropped += id - last - 1;
            }
        }
        self.last_frame_id = Some(id);
    }

    fn failed(&mut self, status: BufferStatus) -> String {
        match status {
            BufferStatus::MissingPackets | BufferStatus::Timeout | BufferStatus::WrongPacketId => {
                self.stats.incomplete += 1
            }
            BufferStatus::SizeMismatch => self.stats.size_mismatch += 1,
            BufferStatus::Aborted => self.stats.aborted += 1,
            _ => self.stats.other_failures += 1,
        }
        format!("{status:?}")
    }

    fn summary(&self) -> String {
        let s = &self.stats;
        format!(
            "{} incomplete, {} size mismatches, {} aborted, {} other failures",
            s.incomplete, s.size_mismatch, s.aborted, s.other_failures
        )
    }
}

/// Packed pixel data of an image buffer (row padding removed).
fn packed_image(buffer: &Buffer, format: PixelFormat, w: u32, h: u32) -> Vec<u8> {
    let mut data = buffer.image_data();
    let row = w as usize * format.bytes_per_pixel();
    let expected = row * h as usize;
    let (pad_x, _) = buffer.image_padding();
    if data.len() > expected && pad_x > 0 {
        let stride = row + pad_x as usize;
        data = (0..h as usize)
            .filter_map(|r| data.get(r * stride..r * stride + row))
            .flatten()
            .copied()
            .collect();
    } else if data.len() > expected {
        data.truncate(expected);
    }
    data
}

impl Camera for GigeCamera {
    fn info(&self) -> CameraInfo {
        self.info.clone()
    }

    fn capture(&mut self) -> Result<CapturedFrame, CameraError> {
        let deadline = Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let buffer = if left.is_zero() {
                None
            } else {
                self.stream
                    .timeout_pop_buffer(u64::try_from(left.as_micros()).unwrap_or(u64::MAX))
            };
            let Some(buffer) = buffer else {
                self.stats.timeouts += 1;
                return Err(CameraError::Timeout {
                    timeout_ms: self.timeout.as_millis() as u64,
                    detail: self.summary(),
                });
            };
            let received_ns = now_ns();
            self.note_frame_id(buffer.frame_id());
            let status = buffer.status();
            if status != BufferStatus::Success {
                let why = self.failed(status);
                debug!("{}: buffer {} {why}", self.info.id, buffer.frame_id());
                self.stream.push_buffer(buffer);
                continue;
            }
            if buffer.payload_type() != BufferPayloadType::Image {
                self.stats.other_failures += 1;
                debug!("{}: payload {:?}", self.info.id, buffer.payload_type());
                self.stream.push_buffer(buffer);
                continue;
            }
            let (w, h) = (buffer.image_width(), buffer.image_height());
            let raw_format = buffer.image_pixel_format();
            let frame_id = buffer.frame_id();
            let timestamp = buffer.timestamp();
            let Some(format) = from_aravis(raw_format) else {
                self.stream.push_buffer(buffer);
                return Err(CameraError::UnsupportedFormat(format!(
                    "0x{:08x}",
                    raw_format.raw()
                )));
            };
            let (w, h) = (u32::try_from(w).unwrap_or(0), u32::try_from(h).unwrap_or(0));
            let data = packed_image(&buffer, format, w, h);
            // The data is copied: the buffer goes back to the pool before the conversion.
            self.stream.push_buffer(buffer);
            let img = to_rgb(format, w, h, &data)?;
            self.stats.frames += 1;
            return Ok(CapturedFrame {
                pixels: FramePixels::Rgb(img),
                width: w,
                height: h,
                timestamp_ns: if timestamp != 0 {
                    timestamp
                } else {
                    received_ns
                },
                timestamp_from_camera: timestamp != 0,
                received_ns,
                frame_id,
            });
        }
    }
}

impl Drop for GigeCamera {
    fn drop(&mut self) {
        if let Err(e) = self.camera.stop_acquisition() {
            debug!("{}: stop_acquisition: {e}", self.info.id);
        }
    }
}

/// What the camera reports after [`apply`].
struct Applied {
    format: PixelFormat,
    region: (i32, i32, i32, i32),
    frame_rate_hz: Option<f64>,
}

/// Sets format, region, exposure, gain and frame rate; returns what the camera then reports.
fn apply(
    camera: &aravis::Camera,
    settings: &CameraSettings,
    name: &str,
) -> Result<Applied, CameraError> {
    // Pixel format.
    let available: Vec<aravis::PixelFormat> = camera
        .dup_available_pixel_formats()
        .map_err(glib_err("pixel_format"))?
        .into_iter()
        .filter_map(|v| u32::try_from(v).ok())
        .map(aravis::PixelFormat::from_raw)
        .collect();
    let format = match settings.pixel_format {
        PixelFormat::Auto => PixelFormat::CONCRETE
            .into_iter()
            .find(|&f| to_aravis(f).is_some_and(|a| available.contains(&a)))
            .ok_or_else(|| CameraError::Setting {
                name: "pixel_format",
                reason: format!("{name} offers none of {:?}", PixelFormat::CONCRETE),
            })?,
        f => f,
    };
    let wire =
        to_aravis(format).ok_or_else(|| CameraError::UnsupportedFormat(format.to_string()))?;
    camera
        .set_pixel_format(wire)
        .map_err(glib_err("pixel_format"))?;

    // Region: the full sensor when none, so another client's region does not stay.
    let (x, y, w, h) = match settings.region {
        Some(r) => {
            let i = |v: u32| i32::try_from(v).unwrap_or(i32::MAX);
            (i(r.x), i(r.y), i(r.width), i(r.height))
        }
        None => {
            let (sw, sh) = camera.sensor_size().map_err(glib_err("region"))?;
            (0, 0, sw, sh)
        }
    };
    camera.set_region(x, y, w, h).map_err(glib_err("region"))?;
    let region = camera.region().map_err(glib_err("region"))?;
    if region != (x, y, w, h) {
        warn!("{name}: region {x},{y} {w}x{h} asked, the camera uses {region:?}");
    }

    // Exposure and gain, manual.
    if camera.is_exposure_auto_available().unwrap_or(false) {
        camera
            .set_exposure_time_auto(Auto::Off)
            .map_err(glib_err("exposure_us"))?;
    }
    if camera.is_exposure_time_available().unwrap_or(false) {
        let us = clamp_to(
            camera.exposure_time_bounds().ok(),
            settings.exposure_us,
            "exposure_us",
            name,
        );
        camera
            .set_exposure_time(us)
            .map_err(glib_err("exposure_us"))?;
    } else {
        warn!("{name}: no exposure control, exposure_us not applied");
    }
    if camera.is_gain_auto_available().unwrap_or(false) {
        camera
            .set_gain_auto(Auto::Off)
            .map_err(glib_err("gain_db"))?;
    }
    if camera.is_gain_available().unwrap_or(false) {
        let db = clamp_to(camera.gain_bounds().ok(), settings.gain_db, "gain_db", name);
        camera.set_gain(db).map_err(glib_err("gain_db"))?;
    } else {
        warn!("{name}: no gain control, gain_db not applied");
    }

    // Frame rate.
    let rate = if camera.is_frame_rate_available().unwrap_or(false) {
        let hz = clamp_to(
            camera.frame_rate_bounds().ok(),
            settings.frame_rate_hz,
            "frame_rate_hz",
            name,
        );
        camera
            .set_frame_rate(hz)
            .map_err(glib_err("frame_rate_hz"))?;
        camera.frame_rate().ok()
    } else {
        warn!("{name}: no frame rate control, frame_rate_hz not applied");
        None
    };
    Ok(Applied {
        format,
        region,
        frame_rate_hz: rate,
    })
}

fn clamp_to(bounds: Option<(f64, f64)>, v: f64, setting: &str, name: &str) -> f64 {
    match bounds {
        Some((lo, hi)) if lo <= hi && !(lo..=hi).contains(&v) => {
            let c = v.clamp(lo, hi);
            warn!("{name}: {setting} {v} outside {lo}..{hi}, using {c}");
            c
        }
        _ => v,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_format_maps_both_ways() {
        for f in PixelFormat::CONCRETE {
            assert_eq!(from_aravis(to_aravis(f).unwrap()), Some(f));
        }
        assert_eq!(to_aravis(PixelFormat::Auto), None);
        assert_eq!(from_aravis(aravis::PixelFormat::YUV_422_PACKED), None);
    }

    #[test]
    fn out_of_range_values_are_clamped() {
        assert_eq!(clamp_to(Some((10.0, 20.0)), 5.0, "x", "cam"), 10.0);
        assert_eq!(clamp_to(Some((10.0, 20.0)), 15.0, "x", "cam"), 15.0);
        assert_eq!(clamp_to(None, 99.0, "x", "cam"), 99.0);
    }
}
