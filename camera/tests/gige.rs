//! The GigE Vision driver against Aravis's fake camera (`arv-fake-gv-camera-0.8 -i lo`, the real
//! protocol on UDP 127.0.0.1:3956), started as a child process by each test.
//!
//! The fake camera comes from `tools/aravis.sh` (`.tools/aravis/usr/bin/`) or `URS_ARV_FAKE_CAMERA`;
//! without it the tests are skipped with a message, unless `URS_REQUIRE_GIGE=1` (then they fail).
//! Only one fake camera can serve port 3956: the tests of this file take [`FAKE_CAMERA_PORT`] in
//! turn, and no other test binary may start one while they run.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use urs_camera::gige::{self, GigeCamera};
use urs_camera::{
    list_cameras, pixel, Camera, CameraKind, CameraSettings, FramePixels, PixelFormat, Region,
};
use urs_protocol::Roi;
use urs_vision::RoiExt;

/// Held while a fake camera runs: one at a time on 127.0.0.1:3956.
static FAKE_CAMERA_PORT: Mutex<()> = Mutex::new(());

/// The fake camera process, killed on drop.
struct FakeCamera {
    child: Child,
    _port: MutexGuard<'static, ()>,
}

impl Drop for FakeCamera {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn fake_camera_path() -> PathBuf {
    std::env::var_os("URS_ARV_FAKE_CAMERA")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../.tools/aravis/usr/bin/arv-fake-gv-camera-0.8")
        })
}

/// Starts the fake camera on `lo` and waits until discovery sees it; None (test skipped) when
/// the binary is missing and `URS_REQUIRE_GIGE` is not 1.
fn start_fake_camera() -> Option<FakeCamera> {
    let port = FAKE_CAMERA_PORT
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    let path = fake_camera_path();
    if !path.exists() {
        let msg = format!(
            "fake GigE camera not found at {} (run tools/aravis.sh or set URS_ARV_FAKE_CAMERA)",
            path.display()
        );
        if std::env::var("URS_REQUIRE_GIGE").as_deref() == Ok("1") {
            panic!("{msg}; URS_REQUIRE_GIGE=1");
        }
        eprintln!("SKIPPED: {msg}");
        return None;
    }
    let child = Command::new(&path)
        .args(["-i", "lo"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", path.display()));
    let mut fake = FakeCamera { child, _port: port };
    let t0 = Instant::now();
    loop {
        if let Some(status) = fake.child.try_wait().unwrap() {
            panic!("the fake camera exited at once ({status}): is port 3956 taken?");
        }
        let found = gige::list().unwrap();
        if found.iter().any(|c| c.address == "127.0.0.1") {
            eprintln!("fake camera discovered in {:?}", t0.elapsed());
            return Some(fake);
        }
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "the fake camera was not discovered within 15 s (found {found:?})"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn settings(format: PixelFormat, region: Option<Region>, rate_hz: f64) -> CameraSettings {
    CameraSettings {
        device: Some("127.0.0.1".into()),
        pixel_format: format,
        region,
        frame_rate_hz: rate_hz,
        exposure_us: 2000.0,
        ..CameraSettings::default()
    }
}

fn region(x: u32, y: u32, width: u32, height: u32) -> Option<Region> {
    Some(Region {
        x,
        y,
        width,
        height,
    })
}

fn rgb(frame: &urs_camera::CapturedFrame) -> &image::RgbImage {
    match &frame.pixels {
        FramePixels::Rgb(img) => img,
        FramePixels::Jpeg(_) => panic!("a GigE frame is RGB"),
    }
}

/// Captures `n` frames; returns them and the frame rate they came at.
fn capture_n(camera: &mut GigeCamera, n: usize) -> (Vec<image::RgbImage>, f64) {
    // The first frame can take a frame period plus the stream's start.
    let first = camera.capture().unwrap();
    let t0 = Instant::now();
    let mut frames = vec![rgb(&first).clone()];
    let mut last_id = first.frame_id;
    for _ in 1..n {
        let f = camera.capture().unwrap();
        assert!(
            f.frame_id > last_id,
            "frame ids go up: {} then {}",
            last_id,
            f.frame_id
        );
        last_id = f.frame_id;
        assert_eq!((f.width, f.height), rgb(&f).dimensions());
        frames.push(rgb(&f).clone());
    }
    let fps = (n - 1) as f64 / t0.elapsed().as_secs_f64();
    (frames, fps)
}

fn spread(img: &image::RgbImage) -> (u8, u8) {
    let lo = img.as_raw().iter().copied().min().unwrap();
    let hi = img.as_raw().iter().copied().max().unwrap();
    (lo, hi)
}

#[test]
fn discovers_opens_and_captures_mono8_then_bayer_then_full_sensor() {
    let Some(_fake) = start_fake_camera() else {
        return;
    };
    let t_test = Instant::now();
    let listed = list_cameras();
    let info = listed
        .iter()
        .find(|c| c.kind == CameraKind::Gige && c.address == "127.0.0.1")
        .unwrap();
    eprintln!("listed: {info}");

    // Mono8, 640x480, 100 fps, opened by its device id (looked up, then opened by address).
    let mut s = settings(PixelFormat::Mono8, region(0, 0, 640, 480), 100.0);
    s.device = Some(info.id.clone());
    let mut camera = GigeCamera::open(&s).unwrap();
    assert_eq!(camera.pixel_format(), PixelFormat::Mono8);
    assert_eq!(camera.region(), Roi::from_corners(0, 0, 640, 480));
    assert_eq!(camera.info().kind, CameraKind::Gige);
    let (frames, fps) = capture_n(&mut camera, 20);
    let stats = camera.stats();
    eprintln!(
        "Mono8 640x480: 20 frames at {fps:.1} fps (asked 100, camera reports {:?}); {stats:?}",
        camera.frame_rate_hz()
    );
    for f in &frames {
        assert_eq!(f.dimensions(), (640, 480));
        assert!(
            f.pixels().all(|p| p[0] == p[1] && p[1] == p[2]),
            "grey is grey"
        );
        let (lo, hi) = spread(f);
        assert!(hi - lo > 50, "a non-trivial image: values {lo}..{hi}");
    }
    assert!(
        frames.windows(2).all(|w| w[0] != w[1]),
        "consecutive frames differ"
    );
    assert_eq!(stats.frames, 20);
    assert_eq!(stats.timeouts, 0);
    assert!(stats.incomplete <= 2, "{stats:?}");
    assert!(stats.stream_completed >= 20, "{stats:?}");
    assert!(!stats.stream_info.is_empty());
    assert!(fps > 30.0, "{fps:.1} fps at 100 asked");
    drop(camera);

    // A Bayer pattern on an offset region, opened by IP address.
    let s = settings(PixelFormat::BayerGr8, region(16, 8, 320, 240), 50.0);
    let mut camera = GigeCamera::open(&s).unwrap();
    assert_eq!(
        camera.region(),
        Roi {
            x: 16,
            y: 8,
            width: 320,
            height: 240
        }
    );
    let (frames, fps) = capture_n(&mut camera, 20);
    let stats = camera.stats();
    eprintln!("BayerGR8 320x240: 20 frames at {fps:.1} fps; {stats:?}");
    for f in &frames {
        assert_eq!(f.dimensions(), (320, 240));
        let (lo, hi) = spread(f);
        assert!(hi - lo > 50, "a non-trivial image: values {lo}..{hi}");
    }
    assert!(
        frames.windows(2).all(|w| w[0] != w[1]),
        "consecutive frames differ"
    );
    assert_eq!(stats.frames, 20);
    drop(camera);

    // No region: the full sensor, not the previous client's region (the camera keeps it).
    let s = settings(PixelFormat::Auto, None, 20.0);
    let mut camera = GigeCamera::open(&s).unwrap();
    let Roi {
        width: w,
        height: h,
        ..
    } = camera.region();
    assert!(w > 320 && h > 240, "full sensor {w}x{h}");
    let frame = camera.capture().unwrap();
    assert_eq!((frame.width, frame.height), (w, h));
    eprintln!(
        "Auto chose {} at {w}x{h}; the whole test took {:?}",
        camera.pixel_format(),
        t_test.elapsed()
    );
}

#[test]
fn a_captured_frame_converts_and_encodes_as_jpeg() {
    let Some(_fake) = start_fake_camera() else {
        return;
    };
    for format in [
        PixelFormat::Mono8,
        PixelFormat::Mono16,
        PixelFormat::BayerRg8,
    ] {
        let s = settings(format, region(0, 0, 256, 192), 30.0);
        let mut camera = GigeCamera::open(&s).unwrap();
        let frame = camera.capture().unwrap();
        let img = frame.to_rgb().unwrap();
        assert_eq!(img.dimensions(), (256, 192));
        let jpeg = frame.to_jpeg(s.jpeg_quality).unwrap();
        assert_eq!(&jpeg[..2], &[0xFF, 0xD8]);
        let back = pixel::decode_jpeg(&jpeg).unwrap();
        assert_eq!(back.dimensions(), (256, 192));
        let mean_err = back
            .as_raw()
            .iter()
            .zip(img.as_raw())
            .map(|(&a, &b)| f64::from(a.abs_diff(b)))
            .sum::<f64>()
            / img.as_raw().len() as f64;
        eprintln!(
            "{format}: JPEG {} bytes, mean abs error {mean_err:.2}",
            jpeg.len()
        );
        assert!(mean_err < 4.0, "{format}: mean abs error {mean_err}");
        // A timeout is an error, not a hang: a camera at 1 fps with a 50 ms timeout.
        drop(camera);
    }
    let mut s = settings(PixelFormat::Mono8, region(0, 0, 64, 64), 1.0);
    s.timeout_ms = 50;
    let mut camera = GigeCamera::open(&s).unwrap();
    let mut timeouts = 0;
    for _ in 0..3 {
        if camera.capture().is_err() {
            timeouts += 1;
        }
    }
    assert!(timeouts >= 1, "at 1 fps, 50 ms waits time out");
    assert_eq!(camera.stats().timeouts, timeouts);
}

#[test]
fn list_cameras_lines_show_the_fake_camera() {
    let Some(_fake) = start_fake_camera() else {
        return;
    };
    // What `urs node camera-edge --list-cameras` prints, one line per camera.
    let text: String = list_cameras().iter().map(|c| format!("{c}\n")).collect();
    eprintln!("--list-cameras:\n{text}");
    assert!(
        text.lines()
            .any(|l| l.starts_with("gige\t") && l.ends_with("\t127.0.0.1")),
        "{text}"
    );
    // An unknown device is a clear error.
    let s = CameraSettings {
        device: Some("no-such-camera".into()),
        ..CameraSettings::default()
    };
    let err = GigeCamera::open(&s).err().unwrap();
    assert!(err.to_string().contains("no-such-camera"), "{err}");
}
