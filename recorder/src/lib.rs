//! The recorder node: writes everything under a key expression (default `urs/**`) to MCAP, a
//! channel per cell and message kind (each message with its key), one schema per message type,
//! message indexes and a summary, so the files open in any MCAP reader. The format itself lives
//! in `urs-recording`.
//!
//! In: every sample under `keys` (minus `exclude`), and the configurations of the nodes already
//! running (it queries `urs/*/config/*/*` once at start: nodes answer with their
//! [`urs_protocol::NodeConfig`]). Out: the `.mcap` file(s); its presence
//! `urs/<cell>/node/recorder/<id>` and its own configuration `urs/<cell>/config/recorder/<id>`.
//! The recorder never slows the pipeline: samples go through a bounded queue to a writer thread,
//! and if the disk cannot keep up the overflow is counted and reported, not waited for.
//!
//! It never stops silently and never overwrites: into a folder (`output_dir`) each file is new,
//! numbered on from the files already there; a named `output` that exists is refused unless
//! `overwrite`. The writer closes its chunk every `flush_ms` (default 200 ms), so a recorder
//! killed with -9 loses at most that much (`urs record --recover` saves the rest). A write
//! failure (the disk, `max_total_bytes` reached) is logged, the file closed as far as it can
//! be, and [`run`] returns the error (the process exits non-zero, and its service restarts it).
//! Every file carries the messages dropped while it was written, by reason (queue full,
//! oversized, write error: metadata record `urs.dropped`, shown by `urs info`).

mod writer;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{SyncSender, TrySendError};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tracing::{info, warn};
use urs_bus::zenoh::key_expr::KeyExpr;
use urs_bus::zenoh::Session;
use urs_bus::{BusError, Clock, Counters, Shutdown};
use urs_recording::{
    Output, RecordingError, RecordingSummary, SinkOptions, SplitPolicy, SplitWriter,
};

use writer::{drop_count, dropped_of};
pub use writer::{start_writer, Sample};

/// Errors of the recorder.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// The recording cannot be written.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// An `exclude` entry is not a key expression.
    #[error("exclude {key:?}: {source}")]
    Exclude {
        /// The entry.
        key: String,
        /// What Zenoh said.
        #[source]
        source: urs_bus::zenoh::Error,
    },
    /// The writer thread panicked (the file is left without its summary: `urs record --recover`).
    #[error("recording {path}: the writer thread panicked")]
    WriterPanicked {
        /// The file.
        path: PathBuf,
    },
    /// The task waiting for the writer thread failed.
    #[error("recording {path}: waiting for the writer: {source}")]
    Join {
        /// The file.
        path: PathBuf,
        /// What tokio said.
        #[source]
        source: tokio::task::JoinError,
    },
}

/// The recorder's configuration (what `urs record` / `urs node recorder` options fill in).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct RecorderConfig {
    /// Cell the recorder announces itself in (default `cell0`).
    pub cell: String,
    /// The recorder's id (default `recorder`): its presence token `urs/<cell>/node/recorder/<id>`
    /// and its configuration's key. Under TLS it is the id of its certificate
    /// (`<cell>.recorder.<id>`), the only one the router's ACL lets it announce.
    pub id: String,
    /// Key expression to record (default `urs/**`).
    pub keys: String,
    /// Output file (default `urs.mcap`; refused if it exists, unless `overwrite`). Unused when
    /// `output_dir` is given.
    pub output: PathBuf,
    /// Output folder: files `<cell>-<nnnnnn>-<start time>.mcap`, numbered on from those already
    /// there (default none: `output`).
    pub output_dir: Option<PathBuf>,
    /// Replace an existing `output` (default false).
    pub overwrite: bool,
    /// Samples queued for the writer before new ones are dropped and counted (default 8192).
    pub queue: usize,
    /// Keys not to record, even when they match `keys` (key expressions; default none).
    pub exclude: Vec<String>,
    /// Start a new file (`<name>-0001.mcap`, ..., or the folder's next number) once this many
    /// megabytes of payload are written (default: never).
    pub split_size_mb: Option<u64>,
    /// Start a new file once the current one spans this many seconds (default: never).
    pub split_duration_s: Option<u64>,
    /// Stop (non-zero exit) before the recorder's files take more than this many bytes, the
    /// folder's earlier files included (default: no limit).
    pub max_total_bytes: Option<u64>,
    /// Close the open chunk and hand it to the OS at least this often, ms: what a recorder
    /// killed with -9 can lose (default 200).
    pub flush_ms: u64,
    /// Messages larger than this are dropped and counted as oversized (default 32 MiB).
    pub max_message_bytes: usize,
    /// zstd-compress chunks (default false: frames are JPEG, which does not compress).
    pub compress: bool,
    /// Do not write the viewable copies (scene, transforms, logs, JSON; default false). Frames
    /// stay their own Foxglove images: stored once, they cost nothing.
    pub no_viz: bool,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self {
            cell: "cell0".into(),
            id: "recorder".into(),
            keys: "urs/**".into(),
            output: PathBuf::from("urs.mcap"),
            output_dir: None,
            overwrite: false,
            queue: 8192,
            exclude: Vec::new(),
            split_size_mb: None,
            split_duration_s: None,
            max_total_bytes: None,
            flush_ms: 200,
            max_message_bytes: 32 * 1024 * 1024,
            compress: false,
            no_viz: false,
        }
    }
}

impl RecorderConfig {
    /// The path of the n-th file of a split recording (n = 0 is `output` itself).
    pub fn split_path(&self, n: u32) -> PathBuf {
        urs_recording::split_path(&self.output, n)
    }

    /// When to start a new file, and when to stop.
    pub fn split_policy(&self) -> SplitPolicy {
        SplitPolicy {
            max_bytes: self.split_size_mb.map(|mb| mb.saturating_mul(1_000_000)),
            max_span_ns: self
                .split_duration_s
                .map(|s| s.saturating_mul(1_000_000_000)),
            max_total_bytes: self.max_total_bytes,
        }
    }

    /// Where the files go.
    pub fn output(&self) -> Output {
        match &self.output_dir {
            Some(dir) => Output::Dir {
                dir: dir.clone(),
                prefix: self.cell.clone(),
            },
            None => Output::File(self.output.clone()),
        }
    }

    /// How each file is written.
    pub fn sink_options(&self) -> SinkOptions {
        SinkOptions {
            viewable: !self.no_viz,
            compress: self.compress,
            overwrite: self.overwrite,
            ..SinkOptions::default()
        }
    }
}

/// Counter names of the recorder.
pub mod counters {
    /// Messages written.
    pub const WRITTEN: &str = "messages_recorded";
    /// Messages dropped, every reason.
    pub const DROPPED: &str = "messages_dropped";
    /// Messages dropped because the writer fell behind (its queue was full).
    pub const DROPPED_QUEUE_FULL: &str = "messages_dropped_queue_full";
    /// Messages dropped because they were larger than `max_message_bytes`.
    pub const DROPPED_OVERSIZED: &str = "messages_dropped_oversized";
    /// Messages dropped because writing had failed.
    pub const DROPPED_WRITE_ERROR: &str = "messages_dropped_write_error";
    /// Payloads that are not urs messages (recorded raw, without schema).
    pub const UNPARSED: &str = "messages_unparsed";
}

/// What the subscriber loop hands to the writer thread: the filter, the clock and the queue.
struct Intake {
    exclude: Vec<KeyExpr<'static>>,
    only: Option<KeyExpr<'static>>,
    clock: std::sync::Arc<dyn Clock>,
    tx: SyncSender<Sample>,
    dropped: u64,
    max_message_bytes: usize,
    counters: Counters,
}

impl Intake {
    fn take(&mut self, s: urs_bus::zenoh::sample::Sample) {
        if self.exclude.iter().any(|x| x.intersects(s.key_expr()))
            || self
                .only
                .as_ref()
                .is_some_and(|k| !k.intersects(s.key_expr()))
        {
            return;
        }
        let log_time_ns = self.clock.now_ns();
        if s.payload().len() > self.max_message_bytes {
            warn!(
                key = s.key_expr().as_str(),
                bytes = s.payload().len(),
                limit = self.max_message_bytes,
                "message too large to record: dropped"
            );
            self.dropped += 1;
            drop_count(&self.counters, counters::DROPPED_OVERSIZED);
            return;
        }
        let sample = Sample {
            key: s.key_expr().as_str().to_string(),
            payload: s.payload().to_bytes().into_owned(),
            log_time_ns,
            // The sender's timestamp (urs sessions turn Zenoh timestamping on); receive time
            // when a peer sends without one.
            publish_time_ns: s
                .timestamp()
                .map(|t| t.get_time().as_nanos())
                .unwrap_or(log_time_ns),
        };
        match self.tx.try_send(sample) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                if self.dropped.is_multiple_of(1000) {
                    warn!(
                        "recorder falling behind: {} messages dropped",
                        self.dropped + 1
                    );
                }
                self.dropped += 1;
                drop_count(&self.counters, counters::DROPPED_QUEUE_FULL);
            }
            Err(TrySendError::Disconnected(_)) => {
                self.dropped += 1;
                drop_count(&self.counters, counters::DROPPED_WRITE_ERROR);
            }
        }
    }
}

/// Records until `shutdown`, then finishes the file and returns its summary.
pub async fn run(
    session: Session,
    config: RecorderConfig,
    metadata: BTreeMap<String, String>,
    clock: std::sync::Arc<dyn Clock>,
    counters: Counters,
    mut shutdown: Shutdown,
) -> Result<RecordingSummary, RecorderError> {
    // The recorder's own configuration travels with the file.
    let mut metadata = metadata;
    metadata.insert("recorded_keys".into(), config.keys.clone());
    metadata.insert("excluded_keys".into(), config.exclude.join(" "));
    let writer = SplitWriter::create_with(
        config.output(),
        metadata,
        config.sink_options(),
        config.split_policy(),
        clock.now_ns(),
    )?;
    let first_file = writer.current_path().to_path_buf();
    let exclude: Vec<KeyExpr<'static>> = config
        .exclude
        .iter()
        .map(|k| {
            KeyExpr::try_from(k.clone()).map_err(|source| RecorderError::Exclude {
                key: k.clone(),
                source,
            })
        })
        .collect::<Result<_, _>>()?;
    let subscriber = session
        .declare_subscriber(&config.keys)
        .await
        .map_err(BusError::zenoh("subscribe", config.keys.clone()))?;
    let id = config.id.clone();
    // Recording matters more than announcing: a configuration the bus refuses (after the
    // publish retries, counted) is logged and the recorder records on.
    let _config = match urs_bus::announce_config(
        &session,
        &config.cell,
        urs_bus::roles::RECORDER,
        &id,
        &config,
        &counters,
    )
    .await
    {
        Ok(a) => Some(a),
        Err(e) => {
            warn!("configuration not announced: {e}");
            None
        }
    };
    // Announced after subscribing and after its own configuration went out, so a camera that
    // waits for the recorder loses nothing, and the first file starts with what the recorder runs
    // (recorded like every other node's configuration, through the subscription).
    let _presence =
        urs_bus::announce(&session, &config.cell, urs_bus::roles::RECORDER, &id).await?;
    let own_key = urs_protocol::Key::NodeConfig {
        cell: config.cell.clone(),
        role: urs_bus::roles::RECORDER.to_string(),
        id: id.clone(),
    }
    .to_string();
    // Nodes that started before the recorder: their configurations, asked for once.
    let config_keys = urs_protocol::keys::select::configs("*");
    let mut replies = match session.get(&config_keys).await {
        Ok(r) => Some(r),
        Err(e) => {
            warn!("cannot ask the nodes for their configurations: {e}");
            None
        }
    };

    let (tx, handle, mut ended) = start_writer(
        writer,
        config.queue,
        counters.clone(),
        Duration::from_millis(config.flush_ms.max(1)),
    );
    info!(keys = config.keys, file = %first_file.display(), "recording");
    let mut intake = Intake {
        exclude,
        only: KeyExpr::try_from(config.keys.clone()).ok(),
        clock,
        tx,
        dropped: 0,
        max_message_bytes: config.max_message_bytes,
        counters: counters.clone(),
    };
    let mut configs_seen: std::collections::BTreeSet<String> = Default::default();
    loop {
        tokio::select! {
            _ = shutdown.wait() => break,
            // The writer stopped (a write failed): the error is returned below.
            _ = &mut ended => break,
            s = subscriber.recv_async() => match s {
                Ok(s) => {
                    if s.key_expr().as_str().contains("/config/") {
                        configs_seen.insert(s.key_expr().as_str().to_string());
                    }
                    intake.take(s)
                }
                Err(_) => break,
            },
            r = async {
                match &replies {
                    Some(r) => r.recv_async().await.ok(),
                    None => None,
                }
            }, if replies.is_some() => match r {
                Some(reply) => {
                    // A configuration that also came by the subscription (the recorder's own, a
                    // node that started meanwhile) is recorded once.
                    if let Ok(s) = reply.into_result() {
                        let key = s.key_expr().as_str();
                        if key != own_key && configs_seen.insert(key.to_string()) {
                            intake.take(s);
                        }
                    }
                }
                // Every node answered (or the query timed out).
                None => replies = None,
            },
        }
    }
    // Whatever already arrived is still written.
    while let Ok(Some(s)) = subscriber.try_recv() {
        intake.take(s);
    }
    let dropped = intake.dropped;
    drop(intake);
    let path = first_file;
    let mut summary = tokio::task::spawn_blocking(move || handle.join())
        .await
        .map_err(|source| RecorderError::Join {
            path: path.clone(),
            source,
        })?
        .map_err(|_| RecorderError::WriterPanicked { path })??;
    summary.dropped = dropped;
    summary.dropped_by_reason = dropped_of(&counters);
    info!(file = %summary.path.display(), messages = summary.messages, dropped, "recording finished");
    Ok(summary)
}

/// Opens a Zenoh session and records until `shutdown` (`urs record`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    config: RecorderConfig,
    shutdown: Shutdown,
) -> Result<RecordingSummary, RecorderError> {
    let session = urs_bus::open(bus).await?;
    run(
        session,
        config,
        BTreeMap::new(),
        std::sync::Arc::new(urs_bus::SystemClock),
        Counters::default(),
        shutdown,
    )
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_configuration_is_the_command_line_default() {
        let c = RecorderConfig::default();
        assert_eq!(
            (c.cell.as_str(), c.keys.as_str(), c.queue, c.no_viz),
            ("cell0", "urs/**", 8192, false)
        );
        assert_eq!(c.output, PathBuf::from("urs.mcap"));
        assert_eq!(c.split_policy(), SplitPolicy::default());
        // Every field may be left out of a configuration file.
        let parsed: RecorderConfig = serde_json::from_str("{\"keys\": \"urs/a/**\"}").unwrap();
        assert_eq!(
            parsed,
            RecorderConfig {
                keys: "urs/a/**".into(),
                ..RecorderConfig::default()
            }
        );
    }

    #[test]
    fn split_files_are_numbered_beside_the_output() {
        let c = RecorderConfig {
            output: PathBuf::from("/tmp/x/run.mcap"),
            split_size_mb: Some(2),
            split_duration_s: Some(3),
            ..RecorderConfig::default()
        };
        assert_eq!(c.split_path(0), PathBuf::from("/tmp/x/run.mcap"));
        assert_eq!(c.split_path(12), PathBuf::from("/tmp/x/run-0012.mcap"));
        assert_eq!(
            c.split_policy(),
            SplitPolicy {
                max_bytes: Some(2_000_000),
                max_span_ns: Some(3_000_000_000),
                max_total_bytes: None,
            }
        );
    }
}
