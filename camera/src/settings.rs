//! Camera settings: one JSON file (`deploy/camera.example.json` has every field), every field
//! optional with the default its doc comment gives.
//!
//! A GigE camera keeps the last client's settings (packet size, rate, region, format), so the
//! GigE driver sets every one of these explicitly on open, defaults included.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::pixel::PixelFormat;
use crate::CameraError;

/// A region of interest on the sensor, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// Left edge.
    pub x: u32,
    /// Top edge.
    pub y: u32,
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
}

/// How to open and configure a camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraSettings {
    /// Which camera: an Aravis device id (`Aravis-Fake-GV01`), an IP address (`192.168.1.20`),
    /// a V4L2 device (`/dev/video0`) or an image file or folder. Default: none, the first GigE
    /// camera found.
    pub device: Option<String>,
    /// Exposure time, microseconds; auto exposure is turned off. Default: 10000 (10 ms).
    pub exposure_us: f64,
    /// Analogue gain, dB; auto gain is turned off. Default: 0.
    pub gain_db: f64,
    /// Pixel format on the wire. Default: `Auto` (RGB8, else a Bayer pattern, else Mono8, else
    /// Mono16, of what the camera offers; V4L2: MJPEG, YUYV, RGB3, GREY).
    pub pixel_format: PixelFormat,
    /// Region of interest. Default: none, the full sensor (V4L2: its largest size).
    pub region: Option<Region>,
    /// Acquisition frame rate, frames per second. Default: 10.
    pub frame_rate_hz: f64,
    /// Buffers in the stream's pool (frames that can wait while one is processed), 1-64.
    /// Default: 8.
    pub buffer_count: u32,
    /// GigE Vision stream packet size, bytes. Default: none, negotiated with the camera
    /// (the largest size that passes the link's MTU).
    pub packet_size: Option<u32>,
    /// Longest wait for one complete frame, milliseconds. Default: 2000.
    pub timeout_ms: u64,
    /// JPEG quality of frames encoded from RGB, 1-100. Default: 90.
    pub jpeg_quality: u8,
}

impl Default for CameraSettings {
    fn default() -> Self {
        Self {
            device: None,
            exposure_us: 10_000.0,
            gain_db: 0.0,
            pixel_format: PixelFormat::Auto,
            region: None,
            frame_rate_hz: 10.0,
            buffer_count: 8,
            packet_size: None,
            timeout_ms: 2000,
            jpeg_quality: 90,
        }
    }
}

impl CameraSettings {
    /// Reads and checks a settings file.
    pub fn load(path: &Path) -> Result<Self, CameraError> {
        let config = |source: Box<dyn std::error::Error + Send + Sync>| CameraError::Config {
            path: path.display().to_string(),
            source,
        };
        let text = std::fs::read_to_string(path).map_err(|e| config(e.into()))?;
        let settings: Self = serde_json::from_str(&text).map_err(|e| config(e.into()))?;
        settings.validate().map_err(|e| config(e.into()))?;
        Ok(settings)
    }

    /// Refuses values no camera can take.
    pub fn validate(&self) -> Result<(), CameraError> {
        let bad = |name: &'static str, reason: String| Err(CameraError::Setting { name, reason });
        if !(self.exposure_us.is_finite() && self.exposure_us > 0.0) {
            return bad(
                "exposure_us",
                format!("{} is not a positive time", self.exposure_us),
            );
        }
        if !self.gain_db.is_finite() {
            return bad("gain_db", format!("{} is not a number", self.gain_db));
        }
        if !(self.frame_rate_hz.is_finite() && self.frame_rate_hz > 0.0) {
            return bad(
                "frame_rate_hz",
                format!("{} is not a positive rate", self.frame_rate_hz),
            );
        }
        if !(1..=64).contains(&self.buffer_count) {
            return bad(
                "buffer_count",
                format!("{} is not in 1-64", self.buffer_count),
            );
        }
        if self.timeout_ms == 0 {
            return bad("timeout_ms", "0 would never wait for a frame".into());
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return bad(
                "jpeg_quality",
                format!("{} is not in 1-100", self.jpeg_quality),
            );
        }
        if let Some(r) = self.region {
            if r.width == 0 || r.height == 0 {
                return bad("region", format!("{}x{} is empty", r.width, r.height));
            }
        }
        if let Some(p) = self.packet_size {
            // GigE Vision: at least the 36-byte headers plus some payload; IP caps at 64 KiB.
            if !(576..=65_000).contains(&p) {
                return bad("packet_size", format!("{p} is not in 576-65000"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn example_file_has_every_field_and_parses() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/camera.example.json");
        let settings = CameraSettings::load(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let value: serde_json::Value = serde_json::from_str(&text).unwrap();
        let defaults = serde_json::to_value(CameraSettings::default()).unwrap();
        for key in defaults.as_object().unwrap().keys() {
            assert!(value.get(key).is_some(), "{key} missing from the example");
        }
        assert_eq!(settings.pixel_format, PixelFormat::Mono8);
        assert!(settings.region.is_some());
    }

    #[test]
    fn defaults_and_refusals() {
        let s: CameraSettings = serde_json::from_str("{}").unwrap();
        assert_eq!(s, CameraSettings::default());
        assert!(s.validate().is_ok());
        assert!(serde_json::from_str::<CameraSettings>(r#"{"exposure": 1}"#).is_err());
        assert!(serde_json::from_str::<CameraSettings>(r#"{"pixel_format": "YUV"}"#).is_err());
        let s: CameraSettings = serde_json::from_str(r#"{"pixel_format": "BayerGR8"}"#).unwrap();
        assert_eq!(s.pixel_format, PixelFormat::BayerGr8);
        for bad in [
            r#"{"buffer_count": 0}"#,
            r#"{"jpeg_quality": 0}"#,
            r#"{"timeout_ms": 0}"#,
            r#"{"exposure_us": -1}"#,
            r#"{"region": {"x": 0, "y": 0, "width": 0, "height": 4}}"#,
            r#"{"packet_size": 10}"#,
        ] {
            let s: CameraSettings = serde_json::from_str(bad).unwrap();
            assert!(s.validate().is_err(), "{bad}");
        }
    }
}
