//! Edge footprint: camera-edge's own code path at 10 frames/s of 1280x1024 from a GigE Vision
//! camera (Aravis's fake camera on loopback): capture into the bounded buffer pool, Bayer to RGB,
//! JPEG, the frame message, a Zenoh put. Prints CPU time per frame (user + system, this process
//! only; the camera simulator runs in its own), the peak resident memory and the frames' sizes.
//!
//!     tools/aravis.sh && cargo bench -p urs-camera-edge --bench footprint --features gige
//!
//! `URS_ARV_FAKE_CAMERA` overrides the fake camera's path, `URS_FOOTPRINT_FRAMES` the number of
//! frames (default 100). Without the fake camera it says so and does nothing.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use urs_camera::{self as camera, CameraSettings, PixelFormat, Region};
use urs_protocol::{Frame, ImageEncoding, Key};

fn proc_field(file: &str, key: &str) -> u64 {
    std::fs::read_to_string(file)
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

/// User + system CPU time of this process, seconds (from /proc/self/stat, clock ticks of 100 Hz).
fn cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<u64> = after
        .split_whitespace()
        .map(|v| v.parse().unwrap_or(0))
        .collect();
    // Fields 14 and 15 of stat (utime, stime) are 11 and 12 after the command name.
    (f.get(11).copied().unwrap_or(0) + f.get(12).copied().unwrap_or(0)) as f64 / 100.0
}

fn main() {
    let fake = std::env::var_os("URS_ARV_FAKE_CAMERA")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../.tools/aravis/usr/bin/arv-fake-gv-camera-0.8")
        });
    if !fake.exists() {
        eprintln!(
            "footprint: no fake camera at {} (run tools/aravis.sh)",
            fake.display()
        );
        return;
    }
    let frames: usize = std::env::var("URS_FOOTPRINT_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100);
    let mut sim = Command::new(&fake)
        .args(["-i", "lo"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e}", fake.display()));
    std::thread::sleep(Duration::from_millis(1500));
    let settings = CameraSettings {
        device: Some("127.0.0.1".into()),
        pixel_format: PixelFormat::BayerRg8,
        region: Some(Region {
            x: 0,
            y: 0,
            width: 1280,
            height: 1024,
        }),
        frame_rate_hz: 10.0,
        ..CameraSettings::default()
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap_or_else(|e| panic!("runtime: {e}"));
    let session = rt
        .block_on(urs_bus::open(&urs_bus::BusConfig::default()))
        .unwrap_or_else(|e| panic!("zenoh: {e}"));
    let mut cam = camera::open(&settings).unwrap_or_else(|e| panic!("camera: {e}"));
    // Warm-up: the pool fills, the encoder's tables are built.
    for _ in 0..5 {
        cam.capture().unwrap_or_else(|e| panic!("capture: {e}"));
    }
    let (cpu0, t0) = (cpu_s(), Instant::now());
    let mut bytes = 0usize;
    let (mut capture_cpu, mut jpeg_cpu) = (0.0, 0.0);
    for i in 0..frames {
        let c = cpu_s();
        let f = cam.capture().unwrap_or_else(|e| panic!("capture: {e}"));
        let j = cpu_s();
        let data = f
            .to_jpeg(settings.jpeg_quality)
            .unwrap_or_else(|e| panic!("jpeg: {e}"));
        jpeg_cpu += cpu_s() - j;
        capture_cpu += j - c;
        bytes += data.len();
        let frame = Frame {
            session: "footprint".into(),
            object: i as u32,
            view: 0,
            capture_ns: f.received_ns,
            encoding: ImageEncoding::Jpeg,
            width: f.width,
            height: f.height,
            data,
            roi: None,
        };
        let key = Key::Frame {
            cell: "footprint".into(),
            session: "footprint".into(),
            worker: "none".into(),
            object: i as u32,
            view: 0,
        };
        rt.block_on(urs_bus::publish(&session, &key, &frame))
            .unwrap_or_else(|e| panic!("publish: {e}"));
    }
    let (cpu, wall) = (cpu_s() - cpu0, t0.elapsed().as_secs_f64());
    let hwm_kb = proc_field("/proc/self/status", "VmHWM:");
    let rss_kb = proc_field("/proc/self/status", "VmRSS:");
    println!(
        "footprint: of which capture and Bayer to RGB {:.1} ms/frame, JPEG encoding {:.1} ms/frame",
        capture_cpu * 1e3 / frames as f64,
        jpeg_cpu * 1e3 / frames as f64
    );
    println!(
        "footprint: {frames} frames of 1280x1024 BayerRG8 at {:.1} frames/s; CPU {:.1} ms/frame ({:.0} % of one core); \
         JPEG {:.0} KB/frame; resident {:.1} MB (peak {:.1} MB)",
        frames as f64 / wall,
        cpu * 1e3 / frames as f64,
        cpu / wall * 100.0,
        bytes as f64 / frames as f64 / 1024.0,
        rss_kb as f64 / 1024.0,
        hwm_kb as f64 / 1024.0
    );
    drop(cam);
    let _ = sim.kill();
    let _ = sim.wait();
}
