//! `urs bins`: what each bin of a cell holds, from consensus's bin memory, and `urs bins empty`,
//! the operator's event when a bin (or every bin) has been emptied.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context};
use serde::Serialize;
use urs_bus::{BusConfig, Counters, QueryBounds};
use urs_protocol::keys::select;
use urs_protocol::{BinMemoryState, BinsEmptied, Inbound, Key, MemoryCause, MessageKind};

/// Options of `urs bins` (`urs bins` shows the bins; `urs bins empty <bin>|--all` tells the
/// cell that bins were emptied: consensus forgets what they held, so the next kind that needs a
/// bin may take them; under the ACL only the operator's certificate may).
#[derive(Debug, Clone, clap::Args)]
pub struct BinsArgs {
    /// `empty`: the operator emptied `BIN` (or every bin, `--all`).
    #[arg(value_parser = ["empty"])]
    pub action: Option<String>,
    /// The bin emptied (0-based).
    #[arg(requires = "action", conflicts_with = "all")]
    pub bin: Option<u32>,
    /// Every bin emptied.
    #[arg(long, requires = "action")]
    pub all: bool,
    /// Who emptied it (recorded with the event).
    #[arg(long, default_value = "operator")]
    pub operator: String,
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// One JSON object (with every bin's session ids) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// How long to wait for consensus to answer, milliseconds.
    #[arg(long, default_value_t = 3000)]
    pub timeout_ms: u64,
}

/// One bin, as `urs bins --json` prints it.
#[derive(Debug, Serialize)]
struct BinReport {
    bin: usize,
    placed: u64,
    items: u32,
    sessions: Vec<String>,
}

/// `urs bins --json`.
#[derive(Debug, Serialize)]
struct Report {
    cell: String,
    version: u64,
    digest: String,
    model_sha256: String,
    capacity: u32,
    cause: MemoryCause,
    bins: Vec<BinReport>,
}

/// Runs `urs bins [empty ...]`. Exit status: 0 done; an error when no consensus with the bin
/// memory answers (or confirms an emptied bin) in time.
pub async fn run(bus: &BusConfig, args: &BinsArgs) -> anyhow::Result<()> {
    urs_protocol::keys::validate_id("cell", &args.cell)?;
    let session = urs_bus::open(bus).await?;
    let timeout = Duration::from_millis(args.timeout_ms.max(1));
    if args.action.is_some() && args.bin.is_none() && !args.all {
        bail!("urs bins empty: name the bin (`urs bins empty 2`) or `--all`");
    }
    match &args.action {
        None => {
            let state = latest(&session, &args.cell, timeout)
                .await?
                .with_context(|| {
                    format!(
                        "no consensus with the bin memory answered for cell {} within {} ms",
                        args.cell, args.timeout_ms
                    )
                })?;
            print_state(&state, args.json)?;
        }
        Some(_) => {
            let (bin, operator) = (if args.all { None } else { args.bin }, &args.operator);
            let created_ns = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64);
            let event = BinsEmptied {
                cell: args.cell.clone(),
                bin,
                event: format!("empty-{created_ns}"),
                operator: operator.clone(),
                created_ns,
            };
            // Watch for the version that applies it before publishing it.
            let versions = session
                .declare_subscriber(select::bin_memory(&args.cell))
                .await
                .map_err(|e| anyhow::anyhow!("subscribing to the bin memory: {e}"))?;
            let key = Key::BinsEmptied {
                cell: args.cell.clone(),
                bin,
            };
            urs_bus::publish_with_retry(&session, &key, &event, &Counters::default()).await?;
            let deadline = tokio::time::Instant::now() + timeout;
            loop {
                let sample = tokio::time::timeout_at(deadline, versions.recv_async()).await;
                let Ok(Ok(sample)) = sample else {
                    bail!(
                        "published {key}, but no consensus confirmed it within {} ms (is the \
                         bin memory on, and is this certificate the operator's?)",
                        args.timeout_ms
                    );
                };
                let Ok((_, Inbound::BinMemory(state))) = urs_protocol::decode_keyed(
                    sample.key_expr().as_str(),
                    &sample.payload().to_bytes(),
                ) else {
                    continue;
                };
                if matches!(&state.cause, MemoryCause::Emptied { event: e, .. } if *e == event.event)
                {
                    if !args.json {
                        let what = bin.map_or("every bin".to_string(), |b| format!("bin {b}"));
                        println!("{what} emptied: bin memory version {}", state.version);
                    }
                    print_state(&state, args.json)?;
                    break;
                }
            }
        }
    }
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}

/// The newest version any consensus of the cell serves.
async fn latest(
    session: &urs_bus::zenoh::Session,
    cell: &str,
    timeout: Duration,
) -> anyhow::Result<Option<BinMemoryState>> {
    let got = urs_bus::query_remote(
        session,
        &select::bin_memory(cell),
        &[MessageKind::BinMemory],
        QueryBounds {
            timeout,
            ..QueryBounds::default()
        },
        &Counters::default(),
    )
    .await;
    Ok(got
        .replies
        .into_iter()
        .filter_map(|(_, m)| match m {
            Inbound::BinMemory(s) => Some(s),
            _ => None,
        })
        .max_by_key(|s| s.version))
}

fn print_state(state: &BinMemoryState, json: bool) -> anyhow::Result<()> {
    if json {
        let report = Report {
            cell: state.cell.clone(),
            version: state.version,
            digest: state.digest.clone(),
            model_sha256: state.model_sha256.clone(),
            capacity: state.capacity,
            cause: state.cause.clone(),
            bins: state
                .bins
                .iter()
                .enumerate()
                .map(|(bin, b)| BinReport {
                    bin,
                    placed: b.placed,
                    items: b.items,
                    sessions: b.sessions.clone(),
                })
                .collect(),
        };
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "cell {}: bin memory version {} ({} items kept per bin at most)",
        state.cell, state.version, state.capacity
    );
    println!("{:>4}  {:>8}  {:>6}  last session", "bin", "placed", "kept");
    for (bin, b) in state.bins.iter().enumerate() {
        println!(
            "{bin:>4}  {:>8}  {:>6}  {}",
            b.placed,
            b.items,
            b.sessions.last().map_or("-", String::as_str)
        );
    }
    Ok(())
}
