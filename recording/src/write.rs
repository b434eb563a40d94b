//! Writing one MCAP file: channels and schemas are added as keys and message kinds first appear.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use base64::Engine;
use urs_protocol::{
    decode_keyed, peek_header, schema_text, Inbound, MessageKind, MESSAGE_ENCODING, SCHEMA_ENCODING,
};

use crate::read::RecordedMessage;
use crate::RecordingError;

/// What a finished recording holds.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RecordingSummary {
    /// The file.
    pub path: PathBuf,
    /// Messages written.
    pub messages: u64,
    /// Messages per channel (key).
    pub per_channel: BTreeMap<String, u64>,
    /// Messages dropped because the writer fell behind (filled in by the recorder).
    pub dropped: u64,
    /// Every file written, in order (several when split).
    pub files: Vec<PathBuf>,
}

/// JSON schema of Foxglove's `foxglove.CompressedImage`, so viewers show the frames.
const COMPRESSED_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;
/// JSON schema of the decisions as JSON (the fields of `urs.Decision`).
const DECISION_JSON_SCHEMA: &str = r#"{"title":"urs.DecisionJson","type":"object","properties":{"session":{"type":"string"},"cell":{"type":"string"},"method":{"type":"string"},"bins":{"type":"integer"},"seed":{"type":"integer"},"features_used":{"type":"integer"},"assignments":{"type":"array","items":{"type":"object","properties":{"object":{"type":"integer"},"bin":{"type":"integer"},"confidence":{"type":"number"}}}}}}"#;

/// Message encoding of payloads that are not urs messages (recorded raw, without schema).
const RAW_ENCODING: &str = "application/octet-stream";

/// Topic of the viewable frames of a cell (one image stream for every object and view).
pub fn viz_camera_topic(cell: &str) -> String {
    format!("/urs/{cell}/camera")
}

/// Topic of the decisions of a cell as JSON.
pub fn viz_decision_topic(cell: &str) -> String {
    format!("/urs/{cell}/decision")
}

/// An MCAP file being written: channels and schemas are added as keys and kinds first appear.
pub struct McapSink {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: BTreeMap<String, u16>,
    channels: BTreeMap<(String, u16, String), (u16, u32)>,
    viz: bool,
    summary: RecordingSummary,
}

impl McapSink {
    /// Creates the file and writes the metadata record (urs version and whatever the caller adds).
    /// Frames and decisions are also written as viewable JSON (Foxglove `CompressedImage`).
    pub fn create(path: &Path, metadata: BTreeMap<String, String>) -> Result<Self, RecordingError> {
        let io = |source| RecordingError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mcap = |source| RecordingError::Write {
            path: path.to_path_buf(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let file = File::create(path).map_err(io)?;
        // The library string is part of the file: it stays `urs-recorder` (the committed
        // recordings and the byte-identical recording of the same input rely on it).
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("urs")
            .library(format!("urs-recorder {}", env!("CARGO_PKG_VERSION")));
        let mut writer = options.create(BufWriter::new(file)).map_err(mcap)?;
        let mut meta = metadata;
        meta.insert("urs_version".into(), env!("CARGO_PKG_VERSION").into());
        meta.insert(
            "format_version".into(),
            urs_protocol::FORMAT_VERSION.to_string(),
        );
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
            viz: true,
            summary: RecordingSummary {
                path: path.to_path_buf(),
                ..RecordingSummary::default()
            },
        })
    }

    /// Turns the viewable JSON copies of frames and decisions off (smaller files).
    pub fn without_viz(mut self) -> Self {
        self.viz = false;
        self
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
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
        let key = (topic.to_string(), schema_id, encoding.to_string());
        let (channel_id, sequence) = match self.channels.get_mut(&key) {
            Some((id, seq)) => {
                *seq += 1;
                (*id, *seq)
            }
            None => {
                let id = self
                    .writer
                    .add_channel(schema_id, topic, encoding, &BTreeMap::new())
                    .map_err(|e| self.mcap_err(e))?;
                self.channels.insert(key, (id, 1));
                (id, 1)
            }
        };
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
        self.summary.messages += 1;
        *self
            .summary
            .per_channel
            .entry(topic.to_string())
            .or_default() += 1;
        Ok(())
    }

    /// Copies a message read from another recording (same channel, schema and times).
    pub fn write_message(&mut self, m: &RecordedMessage) -> Result<(), RecordingError> {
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

    /// Writes one payload received on `key`: the raw bytes on the key's channel with the schema of
    /// the kind its header names, plus, for frames and decisions whose key and body agree, a
    /// viewable JSON copy. Returns the kind, or `None` for a payload that is not a urs message
    /// (recorded raw, without schema).
    pub fn write(
        &mut self,
        key: &str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<Option<MessageKind>, RecordingError> {
        let kind = peek_header(payload).ok().map(|h| h.kind);
        match kind {
            Some(k) => self.write_raw(
                key,
                Some((k.schema_name(), SCHEMA_ENCODING, schema_text(k).as_bytes())),
                MESSAGE_ENCODING,
                log_time_ns,
                publish_time_ns,
                payload,
            )?,
            None => self.write_raw(
                key,
                None,
                RAW_ENCODING,
                log_time_ns,
                publish_time_ns,
                payload,
            )?,
        }
        if self.viz && matches!(kind, Some(MessageKind::Frame | MessageKind::Decision)) {
            self.write_viz(key, payload, log_time_ns, publish_time_ns)?;
        }
        Ok(kind)
    }

    fn write_viz(
        &mut self,
        key: &str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<(), RecordingError> {
        // A message its key disowns gets no viewable copy (it is still recorded raw).
        let Ok((parsed, message)) = decode_keyed(key, payload) else {
            return Ok(());
        };
        let cell = parsed.cell();
        let json = match message {
            Inbound::Frame(f) => {
                let stamp = f.capture_ns;
                let doc = serde_json::json!({
                    "timestamp": {"sec": stamp / 1_000_000_000, "nsec": stamp % 1_000_000_000},
                    "frame_id": format!("{}/object-{}/view-{}", f.session, f.object, f.view),
                    "data": base64::engine::general_purpose::STANDARD.encode(&f.data),
                    "format": f.encoding.as_str(),
                });
                Some((
                    viz_camera_topic(cell),
                    "foxglove.CompressedImage",
                    COMPRESSED_IMAGE_SCHEMA,
                    doc,
                ))
            }
            Inbound::Decision(d) => serde_json::to_value(&d).ok().map(|doc| {
                (
                    viz_decision_topic(cell),
                    "urs.DecisionJson",
                    DECISION_JSON_SCHEMA,
                    doc,
                )
            }),
            _ => None,
        };
        if let Some((topic, name, schema, doc)) = json {
            let bytes = serde_json::to_vec(&doc).map_err(|source| RecordingError::Json {
                path: self.path.clone(),
                source,
            })?;
            self.write_raw(
                &topic,
                Some((name, "jsonschema", schema.as_bytes())),
                "json",
                log_time_ns,
                publish_time_ns,
                &bytes,
            )?;
        }
        Ok(())
    }

    /// Writes the summary section and closes the file.
    pub fn finish(mut self) -> Result<RecordingSummary, RecordingError> {
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        Ok(self.summary)
    }
}
