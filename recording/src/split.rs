//! A recording in several files: a new one starts past a size or a time span.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use urs_protocol::MessageKind;

use crate::layout::{dir_file_name, dir_files};
use crate::{Dropped, McapSink, RecordingError, RecordingSummary, SinkOptions};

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

/// When to close a file and open the next (never, when both are `None`), and when to stop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SplitPolicy {
    /// Payload bytes written to one file before the next starts.
    pub max_bytes: Option<u64>,
    /// Log-time span of one file, nanoseconds, before the next starts.
    pub max_span_ns: Option<u64>,
    /// Bytes the recorder's files may take in all (the earlier files of its folder included):
    /// past it, writing fails with [`RecordingError::QuotaReached`].
    pub max_total_bytes: Option<u64>,
}

/// Where a [`SplitWriter`] writes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// This file, then `<stem>-0001.<ext>`, ... beside it ([`split_path`]); none may exist
    /// (unless the sink options say overwrite).
    File(PathBuf),
    /// A folder: files named by number and start time ([`crate::layout::dir_file_name`]), the
    /// number continuing from the highest already there (a restarted recorder never reuses
    /// one).
    Dir {
        /// The folder.
        dir: PathBuf,
        /// The files' name prefix (the recorder uses the cell).
        prefix: String,
    },
}

/// A recording written to one file, or to several by [`SplitPolicy`]: every file carries the same
/// metadata record and is complete (summary and indexes) on its own. Each new file starts with the
/// latest node configuration of every node seen so far (`urs/<cell>/config/<role>/<id>`), so that
/// one file alone says what the nodes ran with (`urs verify` re-runs with it). Each file also
/// carries the messages dropped while it was written ([`Dropped`], metadata record
/// `urs.dropped`, updated at each [`Self::flush`]).
pub struct SplitWriter {
    output: Output,
    metadata: BTreeMap<String, String>,
    options: SinkOptions,
    policy: SplitPolicy,
    sink: McapSink,
    part: u32,
    number: u64,
    bytes: u64,
    first_ns: Option<u64>,
    total: RecordingSummary,
    /// The latest node configuration of each node: key, payload, publish time.
    configs: BTreeMap<String, (Vec<u8>, u64)>,
    /// Bytes of the folder's earlier files.
    existing_bytes: u64,
    /// Payload bytes written by this writer.
    written_bytes: u64,
    /// Dropped counts (cumulative, from the caller), when the current file began and as last
    /// written into it.
    dropped: Dropped,
    dropped_at_open: Dropped,
    dropped_written: Option<Dropped>,
}

impl SplitWriter {
    /// Creates the first file, `base` (refused if it exists); `viz` writes the viewable copies.
    pub fn create(
        base: &Path,
        metadata: BTreeMap<String, String>,
        viz: bool,
        policy: SplitPolicy,
    ) -> Result<Self, RecordingError> {
        let options = SinkOptions {
            viewable: viz,
            ..SinkOptions::default()
        };
        Self::create_with(
            Output::File(base.to_path_buf()),
            metadata,
            options,
            policy,
            0,
        )
    }

    /// Creates the first file of `output`; `start_ns` names it in a folder.
    pub fn create_with(
        output: Output,
        metadata: BTreeMap<String, String>,
        options: SinkOptions,
        policy: SplitPolicy,
        start_ns: u64,
    ) -> Result<Self, RecordingError> {
        let (number, existing_bytes) = match &output {
            Output::File(_) => (0, 0),
            Output::Dir { dir, prefix } => {
                let files = dir_files(dir, prefix).map_err(|source| RecordingError::Io {
                    path: dir.clone(),
                    source,
                })?;
                let next = files.last().map_or(1, |(n, _, _)| n + 1);
                (next, files.iter().map(|(_, _, size)| size).sum())
            }
        };
        let path = Self::path_of(&output, number, start_ns);
        let sink = McapSink::create_with(&path, metadata.clone(), options)?;
        Ok(Self {
            output,
            metadata,
            options,
            policy,
            sink,
            part: 0,
            number,
            bytes: 0,
            first_ns: None,
            total: RecordingSummary {
                path,
                ..RecordingSummary::default()
            },
            configs: BTreeMap::new(),
            existing_bytes,
            written_bytes: 0,
            dropped: Dropped::default(),
            dropped_at_open: Dropped::default(),
            dropped_written: None,
        })
    }

    fn path_of(output: &Output, number: u64, start_ns: u64) -> PathBuf {
        match output {
            Output::File(base) => split_path(base, number as u32),
            Output::Dir { dir, prefix } => dir.join(dir_file_name(prefix, number, start_ns)),
        }
    }

    /// The number of the file being written (0 for `base` and counting up in file mode; the
    /// file's number in a folder).
    pub fn part(&self) -> u32 {
        self.part
    }

    /// The file being written.
    pub fn current_path(&self) -> &Path {
        self.sink.path()
    }

    /// The recorder's cumulative dropped counts, written into the current file at the next
    /// [`Self::flush`] (and when it is finished).
    pub fn set_dropped(&mut self, dropped: Dropped) {
        self.dropped = dropped;
    }

    fn write_dropped(&mut self) -> Result<(), RecordingError> {
        let here = self.dropped.since(&self.dropped_at_open);
        if self.dropped_written != Some(here) {
            self.sink
                .write_metadata(Dropped::RECORD, here.to_metadata())?;
            self.dropped_written = Some(here);
        }
        Ok(())
    }

    /// Closes the open chunk and hands the file's bytes to the operating system (see
    /// [`McapSink::flush`]), with the dropped counts when they changed.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.write_dropped()?;
        self.sink.flush()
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
        if let Some(limit) = self.policy.max_total_bytes {
            let used = self.existing_bytes + self.written_bytes + payload.len() as u64;
            if used > limit {
                let dir = match &self.output {
                    Output::File(base) => base.parent().map(Path::to_path_buf).unwrap_or_default(),
                    Output::Dir { dir, .. } => dir.clone(),
                };
                return Err(RecordingError::QuotaReached {
                    path: self.sink.path().to_path_buf(),
                    dir,
                    limit,
                    used: used - payload.len() as u64,
                });
            }
        }
        let span = self.first_ns.map_or(0, |f| log_time_ns.saturating_sub(f));
        let full = self.policy.max_bytes.is_some_and(|m| self.bytes >= m)
            || self.policy.max_span_ns.is_some_and(|m| span >= m);
        if full {
            let path = Self::path_of(&self.output, self.number + 1, log_time_ns);
            let mut next = McapSink::create_with(&path, self.metadata.clone(), self.options)?;
            // The recent manifests go on: a decision just past the split is still drawn.
            next.continue_viewables(self.sink.take_viewables());
            self.write_dropped()?;
            self.part += 1;
            self.number += 1;
            let done = std::mem::replace(&mut self.sink, next).finish()?;
            merge(&mut self.total, done);
            self.dropped_at_open = self.dropped;
            self.dropped_written = None;
            self.bytes = 0;
            self.first_ns = None;
            // The configurations the nodes run with, again at the start of the new file.
            for (k, (p, published)) in &self.configs {
                self.sink.write(k, p, log_time_ns, *published)?;
            }
        }
        self.first_ns.get_or_insert(log_time_ns);
        self.bytes += payload.len() as u64;
        self.written_bytes += payload.len() as u64;
        let kind = self
            .sink
            .write(key, payload, log_time_ns, publish_time_ns)?;
        if kind == Some(MessageKind::NodeConfig) {
            self.configs
                .insert(key.to_string(), (payload.to_vec(), publish_time_ns));
        }
        Ok(kind)
    }

    /// Finishes the current file (with its dropped counts); the summary covers every file.
    pub fn finish(mut self) -> Result<RecordingSummary, RecordingError> {
        self.write_dropped()?;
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
    fn a_decision_past_a_split_still_colours_the_poses_of_its_manifest() {
        use urs_protocol::{
            Assignment, ClusteringSpec, Decision, Method, ObjectSpec, Pose, SessionManifest,
        };
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("r.mcap");
        let policy = SplitPolicy {
            max_bytes: Some(1),
            ..SplitPolicy::default()
        };
        let mut w = SplitWriter::create(&base, BTreeMap::new(), true, policy).unwrap();
        let objects = 3u32;
        let manifest = SessionManifest {
            session: "s".into(),
            cell: "c".into(),
            created_ns: 1,
            source: "test".into(),
            bins: 2,
            seed: 1,
            clustering: ClusteringSpec::default(),
            objects: (0..objects)
                .map(|id| ObjectSpec {
                    id,
                    pose: Pose::default(),
                    views: 1,
                    label: None,
                })
                .collect(),
            feature_space: None,
        };
        let decision = Decision {
            memory: None,
            session: "s".into(),
            cell: "c".into(),
            method: Method::SingleView,
            clustering: ClusteringSpec::default(),
            bins: 2,
            seed: 1,
            model_sha256: "ab".into(),
            features_used: objects,
            assignments: (0..objects)
                .map(|object| Assignment {
                    object,
                    bin: object % 2,
                    confidence: 1.0,
                })
                .collect(),
        };
        let key = |k: Key| k.to_string();
        let mkey = key(Key::Manifest {
            cell: "c".into(),
            session: "s".into(),
        });
        let dkey = key(Key::Decision {
            cell: "c".into(),
            session: "s".into(),
        });
        w.write(&mkey, &encode(&manifest).unwrap(), 10, 10).unwrap();
        w.write(&dkey, &encode(&decision).unwrap(), 20, 20).unwrap();
        let summary = w.finish().unwrap();
        assert_eq!(
            summary.files.len(),
            2,
            "the decision is in a file of its own"
        );
        let second = Recording::open(&summary.files[1]).unwrap();
        let scene: Vec<_> = second
            .messages
            .iter()
            .filter(|m| m.channel == "/urs/c/scene")
            .collect();
        assert_eq!(scene.len(), 1, "the decision's pick poses, coloured by bin");
    }

    #[test]
    fn every_file_starts_with_the_latest_node_configurations() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("r.mcap");
        let policy = SplitPolicy {
            max_bytes: Some(1),
            ..SplitPolicy::default()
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
