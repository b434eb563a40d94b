//! Writing one MCAP file: a channel per cell and message kind (see [`crate::layout`]), schemas
//! added as kinds first appear, chunks closed on a short interval by the caller
//! ([`McapSink::flush`]) so that a killed writer loses at most that much.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use urs_protocol::{peek_header, schema_text, MessageKind, SCHEMA_ENCODING};

use crate::frame_image;
use crate::layout::{
    cell_of, channel_topic, envelope_into, ENVELOPE_DOC, KEYED_ENCODING, KEYED_RAW_ENCODING,
};
use crate::read::RecordedMessage;
use crate::viewable::{view_topic, ViewSchema, Viewables, PROTOBUF};
use crate::RecordingError;

/// Topic ending of a cell's camera channel (`/urs/<cell>/camera`).
const CAMERA_SUFFIX: &str = "/camera";

/// Messages a recorder could not write, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Dropped {
    /// The writer fell behind and its queue was full.
    pub queue_full: u64,
    /// Larger than the recorder takes (`max_message_bytes`).
    pub oversized: u64,
    /// Arrived after writing failed (the recorder then stops).
    pub write_error: u64,
}

impl Dropped {
    /// Name of the metadata record that carries the counts of one file.
    pub const RECORD: &'static str = "urs.dropped";

    /// Every dropped message.
    pub fn total(&self) -> u64 {
        self.queue_full + self.oversized + self.write_error
    }

    /// Adds another count.
    pub fn add(&mut self, other: &Dropped) {
        self.queue_full += other.queue_full;
        self.oversized += other.oversized;
        self.write_error += other.write_error;
    }

    /// The counts since `earlier`.
    pub fn since(&self, earlier: &Dropped) -> Dropped {
        Dropped {
            queue_full: self.queue_full.saturating_sub(earlier.queue_full),
            oversized: self.oversized.saturating_sub(earlier.oversized),
            write_error: self.write_error.saturating_sub(earlier.write_error),
        }
    }

    /// As the metadata record's fields.
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("queue_full".into(), self.queue_full.to_string()),
            ("oversized".into(), self.oversized.to_string()),
            ("write_error".into(), self.write_error.to_string()),
        ])
    }

    /// From the metadata record's fields (absent or unreadable fields count 0).
    pub fn from_metadata(m: &BTreeMap<String, String>) -> Dropped {
        let get = |k: &str| m.get(k).and_then(|v| v.parse().ok()).unwrap_or(0);
        Dropped {
            queue_full: get("queue_full"),
            oversized: get("oversized"),
            write_error: get("write_error"),
        }
    }
}

/// What a finished recording holds.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RecordingSummary {
    /// The (first) file.
    pub path: PathBuf,
    /// Messages written.
    pub messages: u64,
    /// Messages per channel topic.
    pub per_channel: BTreeMap<String, u64>,
    /// Messages dropped (see [`Dropped`]; filled in by the recorder).
    pub dropped: u64,
    /// Messages dropped, by reason.
    pub dropped_by_reason: Dropped,
    /// Every file written, in order (several when split).
    pub files: Vec<PathBuf>,
}

/// How a [`McapSink`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SinkOptions {
    /// Write viewable copies of the messages that have one (default true).
    pub viewable: bool,
    /// zstd-compress chunks (default false: the bulk is JPEG, which does not compress).
    pub compress: bool,
    /// Uncompressed chunk size at which a chunk is closed (default 4 MiB).
    pub chunk_size: u64,
    /// Replace an existing file (default false: an existing path is refused).
    pub overwrite: bool,
}

impl Default for SinkOptions {
    fn default() -> Self {
        Self {
            viewable: true,
            compress: false,
            chunk_size: 4 * 1024 * 1024,
            overwrite: false,
        }
    }
}

/// An MCAP file being written: channels and schemas are added as kinds first appear.
pub struct McapSink {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: BTreeMap<String, u16>,
    channels: BTreeMap<(String, u16, String), (u16, u32)>,
    options: SinkOptions,
    summary: RecordingSummary,
    envelope: Vec<u8>,
    unflushed: bool,
    viewables: Viewables,
}

/// Creates `path` (and its folder); refused when it exists unless `overwrite`.
pub(crate) fn create_file(path: &Path, overwrite: bool) -> Result<File, RecordingError> {
    let io = |source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let mut open = std::fs::OpenOptions::new();
    open.write(true);
    if overwrite {
        open.create(true).truncate(true);
    } else {
        open.create_new(true);
    }
    open.open(path).map_err(|source| {
        if source.kind() == std::io::ErrorKind::AlreadyExists {
            RecordingError::Exists {
                path: path.to_path_buf(),
            }
        } else {
            io(source)
        }
    })
}

impl McapSink {
    /// Creates the file (refused if it exists) with the default [`SinkOptions`] and writes the
    /// metadata record (urs version and whatever the caller adds).
    pub fn create(path: &Path, metadata: BTreeMap<String, String>) -> Result<Self, RecordingError> {
        Self::create_with(path, metadata, SinkOptions::default())
    }

    /// Creates the file with these options and writes the metadata record.
    pub fn create_with(
        path: &Path,
        metadata: BTreeMap<String, String>,
        options: SinkOptions,
    ) -> Result<Self, RecordingError> {
        let mcap = |source| RecordingError::Write {
            path: path.to_path_buf(),
            source,
        };
        let file = create_file(path, options.overwrite)?;
        // The library string is part of the file: it stays `urs-recorder` (the byte-identical
        // recording of the same input relies on it).
        let write_options = mcap::WriteOptions::new()
            .compression(options.compress.then_some(mcap::Compression::Zstd))
            .chunk_size(Some(options.chunk_size))
            .profile("urs")
            .library(format!("urs-recorder {}", env!("CARGO_PKG_VERSION")));
        let mut writer = write_options
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(mcap)?;
        let mut meta = metadata;
        meta.insert("urs_version".into(), env!("CARGO_PKG_VERSION").into());
        meta.insert(
            "format_version".into(),
            urs_protocol::FORMAT_VERSION.to_string(),
        );
        meta.insert("layout".into(), "keyed".into());
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "urs".into(),
                metadata: meta,
            })
            .map_err(mcap)?;
        Ok(Self {
            path: path.to_path_buf(),
            writer,
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            options,
            summary: RecordingSummary {
                path: path.to_path_buf(),
                ..RecordingSummary::default()
            },
            envelope: Vec::new(),
            unflushed: false,
            viewables: Viewables::new(),
        })
    }

    /// The viewable copies' state (the recent manifests), taken: what the next file of a split
    /// recording goes on with ([`Self::continue_viewables`]).
    pub(crate) fn take_viewables(&mut self) -> Viewables {
        std::mem::take(&mut self.viewables)
    }

    /// Goes on with the viewable copies' state of the file before, so that a decision just past a
    /// split still colours the pick poses of a manifest recorded before it.
    pub(crate) fn continue_viewables(&mut self, viewables: Viewables) {
        self.viewables = viewables;
    }

    /// Turns the viewable copies off (smaller files).
    pub fn without_viz(mut self) -> Self {
        self.options.viewable = false;
        self
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The summary so far.
    pub fn summary(&self) -> &RecordingSummary {
        &self.summary
    }

    fn mcap_err(&self, source: mcap::McapError) -> RecordingError {
        RecordingError::Write {
            path: self.path.clone(),
            source,
        }
    }

    fn schema_id(
        &mut self,
        name: &str,
        encoding: &str,
        data: &[u8],
    ) -> Result<u16, RecordingError> {
        if let Some(id) = self.schemas.get(name) {
            return Ok(*id);
        }
        let id = self
            .writer
            .add_schema(name, encoding, data)
            .map_err(|e| self.mcap_err(e))?;
        self.schemas.insert(name.to_string(), id);
        Ok(id)
    }

    fn channel(
        &mut self,
        topic: &str,
        schema_id: u16,
        encoding: &str,
    ) -> Result<(u16, u32), RecordingError> {
        let key = (topic.to_string(), schema_id, encoding.to_string());
        if let Some((id, seq)) = self.channels.get_mut(&key) {
            *seq += 1;
            return Ok((*id, *seq));
        }
        let metadata = if encoding == KEYED_ENCODING || encoding == KEYED_RAW_ENCODING {
            BTreeMap::from([("envelope".to_string(), ENVELOPE_DOC.to_string())])
        } else if topic.ends_with(CAMERA_SUFFIX) && encoding == PROTOBUF {
            // The cell's camera channel: its images are the urs frames (see `frame_image`).
            BTreeMap::from([(
                frame_image::CHANNEL_META.to_string(),
                frame_image::CHANNEL_DOC.to_string(),
            )])
        } else {
            BTreeMap::new()
        };
        let id = self
            .writer
            .add_channel(schema_id, topic, encoding, &metadata)
            .map_err(|e| self.mcap_err(e))?;
        self.channels.insert(key, (id, 1));
        Ok((id, 1))
    }

    /// Writes one message on a channel given by topic, schema (name, encoding, text) and message
    /// encoding; the channel is created on first use.
    pub fn write_raw(
        &mut self,
        topic: &str,
        schema: Option<(&str, &str, &[u8])>,
        encoding: &str,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        // Schema id 0 means "no schema" in MCAP.
        let schema_id = match schema {
            Some((name, enc, text)) => self.schema_id(name, enc, text)?,
            None => 0,
        };
        let (channel_id, sequence) = self.channel(topic, schema_id, encoding)?;
        self.writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence,
                    log_time: log_time_ns,
                    publish_time: publish_time_ns,
                },
                data,
            )
            .map_err(|e| self.mcap_err(e))?;
        self.unflushed = true;
        self.summary.messages += 1;
        match self.summary.per_channel.get_mut(topic) {
            Some(n) => *n += 1,
            None => {
                self.summary.per_channel.insert(topic.to_string(), 1);
            }
        }
        Ok(())
    }

    /// Writes one payload received on `key` on its kind's channel, in the envelope that keeps
    /// the key (no viewable copy); a frame whose key agrees with its body as the cell's camera
    /// image that holds it whole ([`crate::frame_image`]: the image stored once). Returns the
    /// kind, `None` for a payload that is not a urs message (written on the cell's `unparsed`
    /// channel).
    pub fn write_keyed(
        &mut self,
        key: &str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<Option<MessageKind>, RecordingError> {
        let kind = peek_header(payload).ok().map(|h| h.kind);
        let mut envelope = std::mem::take(&mut self.envelope);
        if kind == Some(MessageKind::Frame)
            && frame_image::encode(key, payload, &mut envelope).is_some()
        {
            // The frame once, as the cell's camera image that holds it whole.
            let topic = view_topic(cell_of(key), "camera");
            let schema = ViewSchema::CompressedImage;
            let name = schema.name();
            let written = self.write_raw(
                &topic,
                Some((&name, schema.encoding(), schema.data())),
                schema.message_encoding(),
                log_time_ns,
                publish_time_ns,
                &envelope,
            );
            self.envelope = envelope;
            return written.map(|()| kind);
        }
        let topic = channel_topic(key, kind);
        if envelope_into(key, payload, &mut envelope).is_none() {
            self.envelope = envelope;
            return Err(RecordingError::KeyTooLong {
                path: self.path.clone(),
                len: key.len(),
            });
        }
        let written = match kind {
            Some(k) => self.write_raw(
                &topic,
                Some((k.schema_name(), SCHEMA_ENCODING, schema_text(k).as_bytes())),
                KEYED_ENCODING,
                log_time_ns,
                publish_time_ns,
                &envelope,
            ),
            None => self.write_raw(
                &topic,
                None,
                KEYED_RAW_ENCODING,
                log_time_ns,
                publish_time_ns,
                &envelope,
            ),
        };
        self.envelope = envelope;
        written.map(|()| kind)
    }

    /// Copies a message read from another recording: a urs message (or a payload that is not
    /// one) onto its kind's channel with its key, anything else (a viewable copy) on its own
    /// channel, same schema and times.
    pub fn write_message(&mut self, m: &RecordedMessage) -> Result<(), RecordingError> {
        if m.is_urs() || m.encoding == crate::read::RAW_ENCODING {
            self.write_keyed(&m.topic, &m.data, m.log_time_ns, m.publish_time_ns)?;
            return Ok(());
        }
        let schema = m
            .schema
            .as_deref()
            .map(|name| (name, m.schema_encoding.as_str(), m.schema_data.as_slice()));
        self.write_raw(
            &m.topic,
            schema,
            &m.encoding,
            m.log_time_ns,
            m.publish_time_ns,
            &m.data,
        )
    }

    /// Writes one payload received on `key`: the payload on its kind's channel (see
    /// [`Self::write_keyed`]), plus its viewable copies when on. Returns the kind, or `None`
    /// for a payload that is not a urs message.
    pub fn write(
        &mut self,
        key: &str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<Option<MessageKind>, RecordingError> {
        let kind = self.write_keyed(key, payload, log_time_ns, publish_time_ns)?;
        // A frame is its own image (`write_keyed`): no copy, nothing decoded.
        if self.options.viewable && kind.is_some() && kind != Some(MessageKind::Frame) {
            for v in self.viewables.copies_of_payload(key, payload, log_time_ns) {
                let name = v.schema.name();
                self.write_raw(
                    &v.topic,
                    Some((&name, v.schema.encoding(), v.schema.data())),
                    v.schema.message_encoding(),
                    log_time_ns,
                    publish_time_ns,
                    &v.data,
                )?;
            }
        }
        Ok(kind)
    }

    /// Writes a metadata record (a later record of the same name replaces an earlier one for
    /// readers).
    pub fn write_metadata(
        &mut self,
        name: &str,
        metadata: BTreeMap<String, String>,
    ) -> Result<(), RecordingError> {
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: name.into(),
                metadata,
            })
            .map_err(|e| self.mcap_err(e))?;
        self.unflushed = true;
        Ok(())
    }

    /// Closes the open chunk and hands everything written so far to the operating system, so
    /// that a writer killed afterwards loses none of it (`urs record --recover` reads it back).
    /// Nothing happens when nothing was written since the last flush.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        if !self.unflushed {
            return Ok(());
        }
        self.writer.flush().map_err(|e| self.mcap_err(e))?;
        self.unflushed = false;
        Ok(())
    }

    /// Writes the summary section and closes the file.
    pub fn finish(mut self) -> Result<RecordingSummary, RecordingError> {
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        Ok(self.summary)
    }
}
