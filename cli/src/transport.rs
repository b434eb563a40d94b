//! `urs bench transport`: Zenoh throughput of frame-sized messages between two hosts (two
//! processes: `--role sub` on one, `--role pub` on the other), with the same publisher settings
//! as the pipeline's frames (reliable, congestion control `Block`). The subscriber prints one
//! JSON object: messages received, lost (sequence gaps), frames/s and MB/s from the first to
//! the last message. `tools/netns.sh bench-transport` runs it across two network namespaces.

use std::time::{Duration, Instant};

use crate::args::bus::BusArgs;
use serde::Serialize;

/// Options of `urs bench transport`.
#[derive(Debug, Clone, clap::Args)]
pub struct TransportArgs {
    /// Zenoh options of this end.
    #[command(flatten)]
    pub bus: BusArgs,
    /// This end: the publisher or the subscriber.
    #[arg(long, value_enum)]
    pub role: Role,
    /// Payload bytes per message (150 KB: a 1280x1024 JPEG of a part on a table).
    #[arg(long, default_value_t = 153_600)]
    pub size: usize,
    /// Messages to send.
    #[arg(long, default_value_t = 5_000)]
    pub count: u64,
    /// Key expression to publish on.
    #[arg(long, default_value = "urs/bench/transport")]
    pub key: String,
    /// The subscriber gives up after this long without a message, seconds.
    #[arg(long, default_value_t = 10)]
    pub idle_s: u64,
}

/// Which end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    /// Publishes `--count` messages once a subscriber is present.
    Pub,
    /// Receives and measures.
    Sub,
}

/// What one end measured.
#[derive(Debug, Clone, Serialize)]
pub struct TransportReport {
    /// "pub" or "sub".
    pub role: &'static str,
    /// Payload bytes per message.
    pub size: usize,
    /// Messages sent (pub) or received (sub).
    pub messages: u64,
    /// Sequence numbers never received (sub).
    pub lost: u64,
    /// Messages per second.
    pub frames_per_s: f64,
    /// Payload megabytes (10^6) per second.
    pub mb_per_s: f64,
    /// Seconds from the first to the last message.
    pub seconds: f64,
}

const CELL: &str = "bench";
const SUB_ROLE: &str = "bench-sub";

/// Runs one end.
pub async fn run(args: &TransportArgs) -> anyhow::Result<TransportReport> {
    anyhow::ensure!(args.size >= 8, "--size must be at least 8 bytes");
    let session = urs_bus::open(&args.bus.clone().into_config()).await?;
    let report = match args.role {
        Role::Sub => {
            let sub = session
                .declare_subscriber(&args.key)
                .await
                .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", args.key))?;
            let _presence = urs_bus::announce(&session, CELL, SUB_ROLE, "0").await?;
            let mut seen = vec![false; args.count as usize];
            let mut received = 0u64;
            let mut first: Option<Instant> = None;
            let mut last = Instant::now();
            let idle = Duration::from_secs(args.idle_s.max(1));
            while received < args.count {
                let Ok(Ok(sample)) = tokio::time::timeout(idle, sub.recv_async()).await else {
                    break;
                };
                let now = Instant::now();
                first.get_or_insert(now);
                last = now;
                let bytes = sample.payload().to_bytes();
                let seq = bytes
                    .get(..8)
                    .and_then(|b| <[u8; 8]>::try_from(b).ok())
                    .map(u64::from_le_bytes);
                if let Some(slot) = seq.and_then(|s| seen.get_mut(s as usize)) {
                    if !*slot {
                        *slot = true;
                        received += 1;
                    }
                }
            }
            let secs = first.map_or(0.0, |f| last.duration_since(f).as_secs_f64());
            // The first message starts the clock: rates count the messages after it.
            let rate = if secs > 0.0 {
                received.saturating_sub(1) as f64 / secs
            } else {
                0.0
            };
            TransportReport {
                role: "sub",
                size: args.size,
                messages: received,
                lost: args.count - received,
                frames_per_s: rate,
                mb_per_s: rate * args.size as f64 / 1e6,
                seconds: secs,
            }
        }
        Role::Pub => {
            urs_bus::wait_for_roles(
                &session,
                CELL,
                &[SUB_ROLE.to_string()],
                Duration::from_secs(30),
            )
            .await?;
            let publisher = session
                .declare_publisher(args.key.clone())
                .congestion_control(urs_bus::zenoh::qos::CongestionControl::Block)
                .await
                .map_err(|e| anyhow::anyhow!("publisher {}: {e}", args.key))?;
            let mut payload = vec![0x5au8; args.size];
            let started = Instant::now();
            for seq in 0..args.count {
                payload[..8].copy_from_slice(&seq.to_le_bytes());
                publisher
                    .put(payload.clone())
                    .await
                    .map_err(|e| anyhow::anyhow!("put: {e}"))?;
            }
            let secs = started.elapsed().as_secs_f64();
            let rate = args.count as f64 / secs.max(1e-9);
            TransportReport {
                role: "pub",
                size: args.size,
                messages: args.count,
                lost: 0,
                frames_per_s: rate,
                mb_per_s: rate * args.size as f64 / 1e6,
                seconds: secs,
            }
        }
    };
    // Let the last messages leave before the session goes.
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    Ok(report)
}
