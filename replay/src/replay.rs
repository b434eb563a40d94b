//! `urs replay`: republishes a recording's urs messages to Zenoh in recorded order.

use std::time::{Duration, Instant};

use serde::Serialize;
use std::path::Path;
use urs_bus::zenoh::key_expr::KeyExpr;
use urs_bus::zenoh::Session;
use urs_bus::{publish_bytes, BusError};

use urs_recording::{RecordedMessage, Recording};

/// Replay speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    /// A multiple of recorded time (1.0 = as recorded).
    Factor(f64),
    /// As fast as the link takes it.
    Max,
}

/// A replay speed that is neither a positive number nor `max`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("rate {0:?}: a positive number or `max`")]
pub struct BadRate(pub String);

impl std::str::FromStr for Rate {
    type Err = BadRate;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "max" {
            return Ok(Rate::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if f > 0.0 && f.is_finite() => Ok(Rate::Factor(f)),
            _ => Err(BadRate(s.to_string())),
        }
    }
}

/// Options of a replay (`urs replay`'s flags fill them in).
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayOptions {
    /// Speed (default 1.0: as recorded).
    pub rate: Rate,
    /// Start over at the end, until interrupted (default false).
    pub repeat: bool,
    /// Only keys matching these key expressions (default: everything).
    pub keys: Vec<String>,
    /// Skip keys matching these key expressions (default none).
    pub exclude: Vec<String>,
    /// Skip this many seconds from the start of the recording (default 0).
    pub start_s: f64,
    /// Replay this many seconds at most (default: to the end).
    pub duration_s: Option<f64>,
    /// Publish under another cell: `old=new` (default: the recorded cells).
    pub remap_cell: Option<String>,
    /// Wait for Enter before each message (step mode; default false).
    pub step: bool,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self {
            rate: Rate::Factor(1.0),
            repeat: false,
            keys: Vec::new(),
            exclude: Vec::new(),
            start_s: 0.0,
            duration_s: None,
            remap_cell: None,
            step: false,
        }
    }
}

/// What a replay did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ReplayReport {
    /// Messages published.
    pub messages: u64,
    /// Payload bytes published.
    pub bytes: u64,
    /// Wall-clock time, seconds.
    pub elapsed_s: f64,
    /// Messages per second achieved.
    pub messages_per_s: f64,
    /// Megabytes per second achieved.
    pub mb_per_s: f64,
}

fn key_exprs(list: &[String]) -> Result<Vec<KeyExpr<'static>>, ReplayError> {
    list.iter()
        .map(|k| {
            KeyExpr::try_from(k.clone()).map_err(|source| ReplayError::KeyExpr {
                key: k.clone(),
                source,
            })
        })
        .collect()
}

/// Why a replay of a file stopped.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The recording cannot be read.
    #[error(transparent)]
    Recording(#[from] urs_recording::RecordingError),
    /// A `--key` or `--exclude` is not a key expression.
    #[error("key expression {key:?}: {source}")]
    KeyExpr {
        /// The expression given.
        key: String,
        /// Zenoh's error.
        #[source]
        source: urs_bus::zenoh::Error,
    },
    /// `--remap-cell` is not `old=new`.
    #[error("--remap-cell {0:?}: use old=new")]
    RemapSyntax(String),
    /// The new cell id of `--remap-cell` is not an id.
    #[error("--remap-cell: {0}")]
    RemapCell(#[source] urs_protocol::KeyError),
    /// Step mode cannot read the terminal.
    #[error("step mode needs a terminal: {0}")]
    Terminal(#[source] std::io::Error),
}

struct Filter {
    include: Vec<KeyExpr<'static>>,
    exclude: Vec<KeyExpr<'static>>,
    remap: Option<(String, String)>,
}

impl Filter {
    fn new(args: &ReplayOptions) -> Result<Self, ReplayError> {
        let include = key_exprs(&args.keys)?;
        let exclude = key_exprs(&args.exclude)?;
        let remap = match &args.remap_cell {
            Some(r) => {
                let (from, to) = r
                    .split_once('=')
                    .ok_or_else(|| ReplayError::RemapSyntax(r.clone()))?;
                urs_protocol::keys::validate_id("cell", to).map_err(ReplayError::RemapCell)?;
                Some((format!("urs/{from}/"), format!("urs/{to}/")))
            }
            None => None,
        };
        Ok(Self {
            include,
            exclude,
            remap,
        })
    }

    fn keeps(&self, m: &RecordedMessage) -> bool {
        if !m.is_urs() {
            return false;
        }
        let Ok(k) = KeyExpr::try_from(m.topic.as_str()) else {
            return false;
        };
        (self.include.is_empty() || self.include.iter().any(|i| i.intersects(&k)))
            && !self.exclude.iter().any(|x| x.intersects(&k))
    }
}

/// One pass over the messages: (the first kept message's log time, the report so far).
async fn pass<E>(
    session: &Session,
    messages: impl Iterator<Item = Result<RecordedMessage, E>>,
    filter: &Filter,
    args: &ReplayOptions,
    report: &mut ReplayReport,
) -> Result<(), ReplayError>
where
    ReplayError: From<E>,
{
    let started = Instant::now();
    let mut window: Option<(u64, Option<u64>)> = None;
    for m in messages {
        let m = m?;
        if !filter.keeps(&m) {
            continue;
        }
        // Times count from the first urs message kept (file order is log-time order).
        let (start_ns, end_ns) = *window.get_or_insert_with(|| {
            let start = m.log_time_ns + (args.start_s * 1e9) as u64;
            (start, args.duration_s.map(|d| start + (d * 1e9) as u64))
        });
        if m.log_time_ns < start_ns || end_ns.is_some_and(|e| m.log_time_ns > e) {
            continue;
        }
        if let Rate::Factor(f) = args.rate {
            let due = Duration::from_nanos(((m.log_time_ns - start_ns) as f64 / f) as u64);
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                tokio::time::sleep(wait).await;
            }
        }
        if args.step {
            eprintln!(
                "next: {} ({} bytes) — Enter to publish",
                m.topic,
                m.data.len()
            );
            let mut line = String::new();
            std::io::stdin()
                .read_line(&mut line)
                .map_err(ReplayError::Terminal)?;
        }
        let key = match &filter.remap {
            Some((from, to)) if m.topic.starts_with(from.as_str()) => {
                format!("{to}{}", &m.topic[from.len()..])
            }
            _ => m.topic.clone(),
        };
        let bytes = m.data.len() as u64;
        publish_bytes(session, &key, m.data).await?;
        report.messages += 1;
        report.bytes += bytes;
    }
    Ok(())
}

fn rates(report: &mut ReplayReport, began: Instant) {
    report.elapsed_s = began.elapsed().as_secs_f64();
    if report.elapsed_s > 0.0 {
        report.messages_per_s = report.messages as f64 / report.elapsed_s;
        report.mb_per_s = report.bytes as f64 / 1e6 / report.elapsed_s;
    }
}

/// Replays the urs messages of a recording in memory (the viewable copies are not
/// republished), on the keys they were recorded on.
pub async fn replay(
    session: &Session,
    rec: &Recording,
    args: &ReplayOptions,
) -> Result<ReplayReport, ReplayError> {
    let filter = Filter::new(args)?;
    let mut report = ReplayReport::default();
    let began = Instant::now();
    loop {
        let messages = rec
            .messages
            .iter()
            .cloned()
            .map(Ok::<_, std::convert::Infallible>);
        pass(session, messages, &filter, args, &mut report).await?;
        if !args.repeat {
            break;
        }
    }
    rates(&mut report, began);
    Ok(report)
}

impl From<std::convert::Infallible> for ReplayError {
    fn from(e: std::convert::Infallible) -> Self {
        match e {}
    }
}

/// Replays a recording file, streaming it (bounded memory: one chunk at a time).
pub async fn replay_file(
    session: &Session,
    path: &Path,
    args: &ReplayOptions,
) -> Result<ReplayReport, ReplayError> {
    let filter = Filter::new(args)?;
    let mut report = ReplayReport::default();
    let began = Instant::now();
    loop {
        let messages = Recording::stream(path)?;
        pass(session, messages, &filter, args, &mut report).await?;
        if !args.repeat {
            break;
        }
    }
    rates(&mut report, began);
    Ok(report)
}
