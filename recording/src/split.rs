//! A recording in several files: a new one starts past a size or a time span.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use urs_protocol::MessageKind;

use crate::{McapSink, RecordingError, RecordingSummary};

/// The path of the n-th file of a split recording: `base` itself for n = 0, then
/// `<stem>-0001.<ext>`, `<stem>-0002.<ext>`, ... beside it.
pub fn split_path(base: &Path, n: u32) -> PathBuf {
    if n == 0 {
        return base.to_path_buf();
    }
    let stem = base.file_stem().and_then(|s| s.to_str()).unwrap_or("urs");
    let ext = base.extension().and_then(|s| s.to_str()).unwrap_or("mcap");
    base.with_file_name(format!("{stem}-{n:04}.{ext}"))
}

/// When to close a file and open the next (never, when both are `None`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SplitPolicy {
    /// Payload bytes written to one file before the next starts.
    pub max_bytes: Option<u64>,
    /// Log-time span of one file, nanoseconds, before the next starts.
    pub max_span_ns: Option<u64>,
}

/// A recording written to one file, or to several by [`SplitPolicy`]: every file carries the same
/// metadata record and is complete (summary and indexes) on its own.
pub struct SplitWriter {
    base: PathBuf,
    metadata: BTreeMap<String, String>,
    viz: bool,
    policy: SplitPolicy,
    sink: McapSink,
    part: u32,
    bytes: u64,
    first_ns: Option<u64>,
    total: RecordingSummary,
}

impl SplitWriter {
    /// Creates the first file, `base`; `viz` writes the viewable JSON copies of frames and
    /// decisions.
    pub fn create(
        base: &Path,
        metadata: BTreeMap<String, String>,
        viz: bool,
        policy: SplitPolicy,
    ) -> Result<Self, RecordingError> {
        let sink = Self::sink(base, &metadata, viz)?;
        Ok(Self {
            base: base.to_path_buf(),
            metadata,
            viz,
            policy,
            sink,
            part: 0,
            bytes: 0,
            first_ns: None,
            total: RecordingSummary {
                path: base.to_path_buf(),
                ..RecordingSummary::default()
            },
        })
    }

    fn sink(
        path: &Path,
        metadata: &BTreeMap<String, String>,
        viz: bool,
    ) -> Result<McapSink, RecordingError> {
        let sink = McapSink::create(path, metadata.clone())?;
        Ok(if viz { sink } else { sink.without_viz() })
    }

    /// The number of the file being written (0 for `base`, see [`split_path`]).
    pub fn part(&self) -> u32 {
        self.part
    }

    /// The file being written.
    pub fn current_path(&self) -> &Path {
        self.sink.path()
    }

    /// Writes one payload received on `key` (see [`McapSink::write`]), first starting a new file
    /// when the current one is full.
    pub fn write(
        &mut self,
        key: &str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<Option<MessageKind>, RecordingError> {
        let span = self.first_ns.map_or(0, |f| log_time_ns.saturating_sub(f));
        let full = self.policy.max_bytes.is_some_and(|m| self.bytes >= m)
            || self.policy.max_span_ns.is_some_and(|m| span >= m);
        if full {
            let next = Self::sink(
                &split_path(&self.base, self.part + 1),
                &self.metadata,
                self.viz,
            )?;
            self.part += 1;
            let done = std::mem::replace(&mut self.sink, next).finish()?;
            merge(&mut self.total, done);
            self.bytes = 0;
            self.first_ns = None;
        }
        self.first_ns.get_or_insert(log_time_ns);
        self.bytes += payload.len() as u64;
        self.sink.write(key, payload, log_time_ns, publish_time_ns)
    }

    /// Finishes the current file; the summary covers every file.
    pub fn finish(self) -> Result<RecordingSummary, RecordingError> {
        let Self {
            sink, mut total, ..
        } = self;
        merge(&mut total, sink.finish()?);
        Ok(total)
    }
}

fn merge(total: &mut RecordingSummary, part: RecordingSummary) {
    total.messages += part.messages;
    for (k, v) in part.per_channel {
        *total.per_channel.entry(k).or_default() += v;
    }
    total.files.push(part.path);
}
