//! Recorder throughput through the real writer path: the bounded queue (`try_send`, never
//! waiting: a full queue drops and counts), the writer thread, the split writer and the MCAP sink
//! with the recorder's default options (uncompressed chunks, viewable copies on, chunks closed
//! every 200 ms). Every frame is written once, as the protobuf `foxglove.CompressedImage` that
//! holds the urs frame whole (`urs_recording::frame_image`: nothing decoded, the image copied
//! once into the message).
//!
//! `cargo bench -p urs-recorder --bench throughput` (release build; run from the repository
//! root). Frames are ~75 KB: four JPEGs of the bundled sample back to back, so the bytes have
//! JPEG's entropy (a 640x480 camera JPEG is 50-100 KB). Two runs: as fast as the producer can
//! push (the figure is payload MB/s from the first push to the file closed), then paced at
//! 250 MB/s for 2 s (what matters: 0 dropped). The file goes to `target/bench-recorder/`
//! (`URS_BENCH_DIR` to change), on disk, not tmpfs.

use std::collections::BTreeMap;
use std::sync::mpsc::TrySendError;
use std::time::{Duration, Instant};

use urs_bus::Counters;
use urs_protocol::{Frame, ImageEncoding, Key};
use urs_recorder::{counters, start_writer, RecorderConfig, Sample};
use urs_recording::{Output, SplitWriter};

fn frames() -> Vec<Vec<u8>> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../samples/tools-blc2");
    let mut jpegs: Vec<Vec<u8>> = Vec::new();
    for class in std::fs::read_dir(&root).expect("the bundled sample") {
        let class = class.expect("sample folder");
        for f in std::fs::read_dir(class.path()).expect("sample class") {
            let f = f.expect("sample file");
            jpegs.push(std::fs::read(f.path()).expect("sample image"));
        }
    }
    jpegs.sort();
    (0..jpegs.len())
        .map(|i| {
            let data: Vec<u8> = (0..4)
                .flat_map(|j| jpegs[(i + j * 7) % jpegs.len()].clone())
                .collect();
            let frame = Frame {
                session: "bench".into(),
                object: i as u32,
                view: 0,
                capture_ns: i as u64,
                encoding: ImageEncoding::Jpeg,
                width: 640,
                height: 480,
                data,
                roi: None,
            };
            urs_protocol::encode(&frame).expect("frame encodes")
        })
        .collect()
}

fn run(name: &str, payloads: &[Vec<u8>], count: usize, rate_mb_s: Option<f64>) {
    let dir = std::env::var_os("URS_BENCH_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/bench-recorder")
        });
    let _ = std::fs::remove_dir_all(dir.join(name));
    let config = RecorderConfig {
        cell: "bench".into(),
        output_dir: Some(dir.join(name)),
        ..RecorderConfig::default()
    };
    let writer = SplitWriter::create_with(
        Output::Dir {
            dir: dir.join(name),
            prefix: "bench".into(),
        },
        BTreeMap::new(),
        config.sink_options(),
        config.split_policy(),
        0,
    )
    .expect("bench file");
    let counters = Counters::default();
    let (tx, handle, _ended) = start_writer(
        writer,
        config.queue,
        counters.clone(),
        Duration::from_millis(config.flush_ms),
    );
    let started = Instant::now();
    let mut bytes = 0u64;
    let mut dropped = 0u64;
    for i in 0..count {
        let payload = payloads[i % payloads.len()].clone();
        if let Some(rate) = rate_mb_s {
            let due = Duration::from_secs_f64(bytes as f64 / (rate * 1e6));
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        bytes += payload.len() as u64;
        let key = Key::Frame {
            cell: "bench".into(),
            session: "bench".into(),
            worker: "w".into(),
            // The frame's own object: a key that disowns its body gets no viewable copy.
            object: (i % payloads.len()) as u32,
            view: 0,
        }
        .to_string();
        let t = started.elapsed().as_nanos() as u64;
        match tx.try_send(Sample {
            key,
            payload,
            log_time_ns: t,
            publish_time_ns: t,
        }) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => dropped += 1,
        }
    }
    drop(tx);
    let summary = handle
        .join()
        .expect("writer thread")
        .expect("recording written");
    let secs = started.elapsed().as_secs_f64();
    let size: u64 = summary
        .files
        .iter()
        .map(|f| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0))
        .sum();
    println!(
        "{name}: {count} frames of {} B, {:.1} MB of frame payload in {secs:.2} s: {:.0} MB/s, {dropped} dropped (written {}), file {:.1} MB, {} messages incl. viewable copies",
        bytes / count as u64,
        bytes as f64 / 1e6,
        bytes as f64 / 1e6 / secs,
        counters.get(counters::WRITTEN),
        size as f64 / 1e6,
        summary.messages
    );
    let _ = std::fs::remove_dir_all(dir.join(name));
}

fn main() {
    let payloads = frames();
    run("max", &payloads, 4000, None);
    // 2 s at 250 MB/s.
    let per = payloads[0].len() as f64;
    run("paced", &payloads, (500e6 / per) as usize, Some(250.0));
}
