//! Recorder throughput and replay speed, over real Zenoh sessions on loopback.
//!
//! `cargo bench --profile dev -p urs --bench recording` (the dev profile builds dependencies at
//! opt-level 2, and spares a second full release build of Zenoh): a publisher sends frames (the
//! 320x240 JPEGs of the bundled sample, ~19 KB) as fast as Zenoh takes them (congestion control Block) to a recorder in
//! its own session; the figure is what the recorder wrote, and how much it had to drop (0 means it
//! kept up). Then the file is replayed with `--rate max` to a subscriber that counts arrivals.

use std::sync::Arc;
use std::time::{Duration, Instant};

use urs_bus::{BusConfig, Counters, Mode, SystemClock};
use urs_protocol::{Frame, ImageEncoding, Key};

const FRAMES: u32 = 3000;

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    // The 112 different images of the bundled sample, cycled: identical frames would make zstd's
    // job (and so the disk's) unrealistically easy.
    let root = ["samples/tools-blc2", "../samples/tools-blc2"]
        .into_iter()
        .find(|p| std::path::Path::new(p).is_dir())
        .ok_or_else(|| anyhow::anyhow!("run from the repository root"))?;
    let images: Vec<Vec<u8>> =
        urs_vision::load_folder(std::path::Path::new(root), urs_vision::Layout::Auto, None)?
            .into_iter()
            .flat_map(|o| o.views.into_iter().map(|v| v.data))
            .collect();
    let dir = tempfile::tempdir()?;
    let file = dir.path().join("bench.mcap");
    let port = urs_bus::free_loopback_port()?;
    let hub = urs_bus::open(&BusConfig {
        mode: Some(Mode::Router),
        ..BusConfig::loopback_hub(port)
    })
    .await?;
    let peer = BusConfig::loopback_peer(port);

    // 1. Recorder throughput.
    let counters = Counters::default();
    let args = urs_recorder::RecorderConfig {
        cell: "bench".into(),
        keys: "urs/bench/**".into(),
        output: file.clone(),
        ..urs_recorder::RecorderConfig::default()
    };
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let recorder = tokio::spawn(urs_recorder::run(
        urs_bus::open(&peer).await?,
        args,
        Default::default(),
        Arc::new(SystemClock),
        counters.clone(),
        shutdown,
    ));
    urs_bus::wait_for_roles(&hub, "bench", &["recorder".into()], Duration::from_secs(20)).await?;
    let publisher = urs_bus::open(&peer).await?;
    let started = Instant::now();
    let mut bytes = 0u64;
    for i in 0..FRAMES {
        let frame = Frame {
            session: "bench".into(),
            object: i,
            view: 0,
            capture_ns: u64::from(i),
            encoding: ImageEncoding::Jpeg,
            width: 320,
            height: 240,
            data: images[i as usize % images.len()].clone(),
            roi: None,
        };
        let key = Key::Frame {
            cell: "bench".into(),
            session: "bench".into(),
            worker: "w".into(),
            object: i,
            view: 0,
        };
        let payload = urs_protocol::encode(&frame)?;
        bytes += payload.len() as u64;
        urs_bus::publish_bytes(&publisher, &key.to_string(), payload).await?;
    }
    let sent = started.elapsed();
    // The counter counts raw urs messages (not their viewable copies): one per frame.
    while counters.get(urs_recorder::counters::WRITTEN)
        + counters.get(urs_recorder::counters::DROPPED)
        < u64::from(FRAMES)
    {
        if started.elapsed() > Duration::from_secs(120) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let written_at = started.elapsed();
    trigger.trigger();
    let summary = recorder.await??;
    let total = started.elapsed();
    let written = counters.get(urs_recorder::counters::WRITTEN);
    let dropped = counters.get(urs_recorder::counters::DROPPED);
    let size = std::fs::metadata(&file)?.len();
    println!(
        "recorder: {written}/{FRAMES} frames of {} B written, {dropped} dropped; publish {:.2} s, recorded {:.2} s: {:.0} msg/s, {:.1} MB/s of payload; file closed after {:.2} s ({:.1} MB, {} messages incl. viewable copies)",
        bytes / u64::from(FRAMES),
        sent.as_secs_f64(),
        written_at.as_secs_f64(),
        written as f64 / written_at.as_secs_f64(),
        bytes as f64 / 1e6 / written_at.as_secs_f64(),
        total.as_secs_f64(),
        size as f64 / 1e6,
        summary.messages
    );

    // 2. Replay at --rate max.
    let rec = urs_recording::Recording::open(&file)?;
    let listener = urs_bus::open(&peer).await?;
    let sub = listener
        .declare_subscriber("urs/bench/**")
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let _presence = urs_bus::announce(&listener, "bench", "listener", "bench").await?;
    let replayer = urs_bus::open(&peer).await?;
    urs_bus::wait_for_roles(
        &replayer,
        "bench",
        &["listener".into()],
        Duration::from_secs(20),
    )
    .await?;
    let count = tokio::spawn(async move {
        let mut n = 0u64;
        while n < u64::from(FRAMES) {
            match tokio::time::timeout(Duration::from_secs(10), sub.recv_async()).await {
                Ok(Ok(_)) => n += 1,
                _ => break,
            }
        }
        n
    });
    let replay_args = urs_replay::ReplayOptions {
        rate: urs_replay::Rate::Max,
        ..urs_replay::ReplayOptions::default()
    };
    let report = urs_replay::replay(&replayer, &rec, &replay_args).await?;
    let received = count.await?;
    println!(
        "replay --rate max: {} messages ({:.1} MB) in {:.2} s: {:.0} msg/s, {:.1} MB/s; {received} received",
        report.messages,
        report.bytes as f64 / 1e6,
        report.elapsed_s,
        report.messages_per_s,
        report.mb_per_s
    );
    Ok(())
}
