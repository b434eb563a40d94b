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
/// metadata record and is complete (summary and indexes) on its own. Each new file starts with the
/// latest node configuration of every node seen so far (`urs/<cell>/config/<role>/<id>`), so that
/// one file alone says what the nodes ran with (`urs verify` re-runs with it).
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
    /// The latest node configuration of each node: key, payload, publish time.
    configs: BTreeMap<String, (Vec<u8>, u64)>,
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
            configs: BTreeMap::new(),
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
            // The configurations the nodes run with, again at the start of the new file.
            for (k, (p, published)) in &self.configs {
                self.sink.write(k, p, log_time_ns, *published)?;
            }
        }
        self.first_ns.get_or_insert(log_time_ns);
        self.bytes += payload.len() as u64;
        let kind = self
            .sink
            .write(key, payload, log_time_ns, publish_time_ns)?;
        if kind == Some(MessageKind::NodeConfig) {
            self.configs
                .insert(key.to_string(), (payload.to_vec(), publish_time_ns));
        }
        Ok(kind)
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

#[cfg(test)]
mod tests {
    use urs_protocol::{encode, Key, NodeConfig};

    use super::*;
    use crate::Recording;

    #[test]
    fn every_file_starts_with_the_latest_node_configurations() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("r.mcap");
        let policy = SplitPolicy {
            max_bytes: Some(1),
            max_span_ns: None,
        };
        let mut w = SplitWriter::create(&base, BTreeMap::new(), false, policy).unwrap();
        let config = |started_ns| NodeConfig {
            cell: "c".into(),
            role: "arm-bridge".into(),
            id: "arm0".into(),
            started_ns,
            version: "0.1.0".into(),
            config_json: "{}".into(),
        };
        let key = Key::NodeConfig {
            cell: "c".into(),
            role: "arm-bridge".into(),
            id: "arm0".into(),
        }
        .to_string();
        // Each write past the first fills a file: three files, the last two after a restart.
        w.write(&key, &encode(&config(1)).unwrap(), 10, 10).unwrap();
        w.write(&key, &encode(&config(2)).unwrap(), 20, 20).unwrap();
        w.write("urs/c/other", b"raw", 30, 30).unwrap();
        let summary = w.finish().unwrap();
        assert_eq!(summary.files.len(), 3);
        let started: Vec<Vec<u64>> = summary
            .files
            .iter()
            .map(|f| {
                Recording::open(f)
                    .unwrap()
                    .node_configs()
                    .iter()
                    .map(|c| c.started_ns)
                    .collect()
            })
            .collect();
        assert_eq!(started, vec![vec![1], vec![1, 2], vec![2]]);
    }
}
