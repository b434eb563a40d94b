//! Reading recordings back, in bounded memory: [`MessageReader`] streams a file record by record
//! (one chunk decompressed at a time, read through a small buffer), [`Recording::open`] collects
//! the messages of a file; and the recovery of a file whose writer died before its summary.
//!
//! Both layouts read: the keyed one (a channel per cell and kind, each message in an envelope
//! with its key, [`crate::layout`]) and the first one (a channel per key). Either way a
//! [`RecordedMessage`] of a urs message has its Zenoh key as `topic` and the urs message as
//! `data`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use urs_protocol::{decode_keyed, Inbound, InboundError, Key, MessageKind};

use crate::frame_image;
use crate::layout::{open_envelope, KEYED_ENCODING, KEYED_RAW_ENCODING};
use crate::{Dropped, McapSink, RecordingError, SinkOptions};

/// Message encoding of payloads that are not urs messages.
pub const RAW_ENCODING: &str = "application/octet-stream";

/// One recorded message.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// The Zenoh key for urs messages (and payloads that are not urs messages), else the
    /// channel topic.
    pub topic: String,
    /// The MCAP channel's topic (`urs/<cell>/Frame`, or the key itself in the first layout).
    pub channel: String,
    /// Schema name (`urs.Frame`, `foxglove.CompressedImage`, ...), if the channel has one.
    pub schema: Option<String>,
    /// Schema encoding, if any.
    pub schema_encoding: String,
    /// Schema text.
    pub schema_data: Vec<u8>,
    /// Message encoding: `x-urs-bincode` for urs messages (whatever the layout), else the
    /// channel's.
    pub encoding: String,
    /// Receive time, ns since the epoch.
    pub log_time_ns: u64,
    /// Sender time, ns since the epoch.
    pub publish_time_ns: u64,
    /// The payload (a urs message, without the envelope).
    pub data: Vec<u8>,
}

impl RecordedMessage {
    /// Whether the message is a urs message, not a viewable copy.
    pub fn is_urs(&self) -> bool {
        self.encoding == urs_protocol::MESSAGE_ENCODING
    }

    /// The message decoded as its key promises, with key and body checked to agree
    /// (`urs_protocol::decode_keyed`).
    pub fn decode(&self) -> Result<(Key, Inbound), InboundError> {
        decode_keyed(&self.topic, &self.data)
    }
}

/// A whole recording's messages in memory (see [`MessageReader`] to stream one instead).
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// The file.
    pub path: PathBuf,
    /// Size of the file.
    pub size_bytes: u64,
    /// Every message, in file order (= log-time order for urs recordings).
    pub messages: Vec<RecordedMessage>,
    /// Metadata records by name (a later record replaces an earlier one of the same name).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

struct SchemaInfo {
    name: String,
    encoding: String,
    data: Vec<u8>,
}

struct ChannelInfo {
    topic: String,
    encoding: String,
    schema: Option<Arc<SchemaInfo>>,
    /// A camera channel whose images hold urs frames ([`crate::frame_image`]).
    frame_images: bool,
}

/// Reads a file message by message through a fixed buffer: memory holds one chunk (a few MB),
/// whatever the file's size. Metadata records are collected as they pass
/// ([`Self::metadata`]: complete once the iterator has ended).
pub struct MessageReader {
    path: PathBuf,
    file: File,
    size_bytes: u64,
    reader: LinearReader,
    schemas: BTreeMap<u16, Arc<SchemaInfo>>,
    channels: BTreeMap<u16, ChannelInfo>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    read_any: bool,
    done: bool,
}

impl MessageReader {
    /// Opens a file; `lenient` reads a file without its end (a killed writer's) as far as it
    /// goes, without an error at the torn end.
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        Self::open_with(path, false)
    }

    fn open_with(path: &Path, lenient: bool) -> Result<Self, RecordingError> {
        let io = |source| RecordingError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let size_bytes = file.metadata().map_err(io)?.len();
        let options = LinearReaderOptions::default()
            .with_skip_end_magic(lenient)
            // The chunk CRCs are checked as chunks are read (a torn chunk is an error).
            .with_validate_chunk_crcs(true);
        Ok(Self {
            path: path.to_path_buf(),
            file,
            size_bytes,
            reader: LinearReader::new_with_options(options),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            metadata: BTreeMap::new(),
            read_any: false,
            done: false,
        })
    }

    /// The file's size.
    pub fn size_bytes(&self) -> u64 {
        self.size_bytes
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The metadata records read so far.
    pub fn metadata(&self) -> &BTreeMap<String, BTreeMap<String, String>> {
        &self.metadata
    }

    /// The metadata records read so far, taken.
    pub fn take_metadata(&mut self) -> BTreeMap<String, BTreeMap<String, String>> {
        std::mem::take(&mut self.metadata)
    }

    fn error(&self, source: mcap::McapError) -> RecordingError {
        match source {
            mcap::McapError::BadMagic => RecordingError::NotMcap {
                path: self.path.clone(),
                source,
            },
            _ if !self.read_any => RecordingError::NotMcap {
                path: self.path.clone(),
                source,
            },
            source => RecordingError::Damaged {
                path: self.path.clone(),
                source,
            },
        }
    }

    fn next_message(&mut self) -> Result<Option<RecordedMessage>, RecordingError> {
        loop {
            let event = match self.reader.next_event() {
                None => return Ok(None),
                Some(Err(e)) => return Err(self.error(e)),
                Some(Ok(e)) => e,
            };
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(need) => {
                    let want = need.max(256 * 1024);
                    let buf = self.reader.insert(want);
                    let n = match self.file.read(buf) {
                        Ok(n) => n,
                        Err(source) => {
                            return Err(RecordingError::Io {
                                path: self.path.clone(),
                                source,
                            })
                        }
                    };
                    self.reader.notify_read(n);
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            let record = match mcap::parse_record(opcode, data) {
                Ok(r) => r,
                Err(e) => {
                    let e = self.error(e);
                    return Err(e);
                }
            };
            self.read_any = true;
            use mcap::records::Record;
            match record {
                Record::Schema { header, data } => {
                    self.schemas.insert(
                        header.id,
                        Arc::new(SchemaInfo {
                            name: header.name,
                            encoding: header.encoding,
                            data: data.into_owned(),
                        }),
                    );
                }
                Record::Channel(c) => {
                    let schema = self.schemas.get(&c.schema_id).cloned();
                    self.channels.insert(
                        c.id,
                        ChannelInfo {
                            frame_images: c.metadata.contains_key(frame_image::CHANNEL_META),
                            topic: c.topic,
                            encoding: c.message_encoding,
                            schema,
                        },
                    );
                }
                Record::Metadata(m) => {
                    self.metadata.insert(m.name, m.metadata);
                }
                Record::Message { header, data } => {
                    let Some(channel) = self.channels.get(&header.channel_id) else {
                        return Err(RecordingError::Damaged {
                            path: self.path.clone(),
                            source: mcap::McapError::UnknownChannel(
                                header.sequence,
                                header.channel_id,
                            ),
                        });
                    };
                    return Ok(Some(convert(channel, &header, &data)));
                }
                _ => {}
            }
        }
    }
}

impl Iterator for MessageReader {
    type Item = Result<RecordedMessage, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.next_message() {
            Ok(Some(m)) => Some(Ok(m)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }
}

fn convert(
    channel: &ChannelInfo,
    header: &mcap::records::MessageHeader,
    data: &[u8],
) -> RecordedMessage {
    let (schema, schema_encoding, schema_data) = match &channel.schema {
        Some(s) => (Some(s.name.clone()), s.encoding.clone(), s.data.clone()),
        None => (None, String::new(), Vec::new()),
    };
    if channel.frame_images {
        if let Some((key, payload)) = frame_image::open(data) {
            let kind = MessageKind::Frame;
            return RecordedMessage {
                topic: key,
                channel: channel.topic.clone(),
                schema: Some(kind.schema_name().to_string()),
                schema_encoding: urs_protocol::SCHEMA_ENCODING.to_string(),
                schema_data: urs_protocol::schema_text(kind).as_bytes().to_vec(),
                encoding: urs_protocol::MESSAGE_ENCODING.to_string(),
                log_time_ns: header.log_time,
                publish_time_ns: header.publish_time,
                data: payload,
            };
        }
    }
    let keyed = match channel.encoding.as_str() {
        KEYED_ENCODING => Some(urs_protocol::MESSAGE_ENCODING),
        KEYED_RAW_ENCODING => Some(RAW_ENCODING),
        _ => None,
    };
    let (topic, encoding, data) = match keyed.and_then(|enc| open_envelope(data).map(|o| (enc, o)))
    {
        Some((enc, (key, payload))) => (key.to_string(), enc.to_string(), payload.to_vec()),
        // The first layout (a channel per key), a viewable copy, or a torn envelope (then
        // neither a urs message nor decodable: left for what reads it to refuse).
        None => (
            channel.topic.clone(),
            channel.encoding.clone(),
            data.to_vec(),
        ),
    };
    RecordedMessage {
        topic,
        channel: channel.topic.clone(),
        schema,
        schema_encoding,
        schema_data,
        encoding,
        log_time_ns: header.log_time,
        publish_time_ns: header.publish_time,
        data,
    }
}

impl Recording {
    /// Reads a complete recording; a damaged one is an error (see [`recover`]).
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let mut reader = MessageReader::open(path)?;
        let mut messages = Vec::new();
        for m in reader.by_ref() {
            messages.push(m?);
        }
        Ok(Self {
            path: path.to_path_buf(),
            size_bytes: reader.size_bytes(),
            messages,
            metadata: reader.take_metadata(),
        })
    }

    /// Streams a recording (bounded memory; see [`MessageReader`]).
    pub fn stream(path: &Path) -> Result<MessageReader, RecordingError> {
        MessageReader::open(path)
    }

    /// The messages carrying urs messages, in order.
    pub fn urs_messages(&self) -> impl Iterator<Item = &RecordedMessage> {
        self.messages.iter().filter(|m| m.is_urs())
    }

    /// Every urs message, in order, decoded through `urs_protocol::decode_keyed`: the refused
    /// ones (undecodable, or whose key and body disagree) with their error.
    pub fn decoded(
        &self,
    ) -> impl Iterator<Item = (&RecordedMessage, Result<(Key, Inbound), InboundError>)> {
        self.urs_messages().map(|m| (m, m.decode()))
    }

    /// The node configurations in the recording (`urs/<cell>/config/<role>/<id>`), in order.
    pub fn node_configs(&self) -> Vec<urs_protocol::NodeConfig> {
        self.decoded()
            .filter_map(|(_, d)| match d {
                Ok((_, Inbound::NodeConfig(c))) => Some(c),
                _ => None,
            })
            .collect()
    }

    /// The messages the recorder dropped while writing this file, by reason (zero for files
    /// made before recorders counted them).
    pub fn dropped(&self) -> Dropped {
        self.metadata
            .get(Dropped::RECORD)
            .map(Dropped::from_metadata)
            .unwrap_or_default()
    }
}

/// What [`recover`] saved.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Recovered {
    /// Messages saved.
    pub messages: u64,
    /// Whether the source was damaged (false: it was complete and is copied as is).
    pub was_damaged: bool,
    /// Why reading stopped, for a damaged file.
    pub stopped_at: Option<String>,
    /// Viewable copies of frame images left out: a recording of the first layouts holds each
    /// frame twice (the urs frame, and a `foxglove.CompressedImage` copy of its JPEG); the copy
    /// writes each frame as its own image, so keeping the old copy showed every image twice.
    pub image_copies_dropped: u64,
}

/// Whether `m` is a viewable copy of a frame's image as the first layouts wrote it: a
/// `foxglove.CompressedImage` that is not itself a urs frame (in today's layout a frame is its
/// own image and reads back as a urs message).
fn is_frame_image_copy(m: &RecordedMessage) -> bool {
    !m.is_urs() && m.schema.as_deref() == Some("foxglove.CompressedImage")
}

/// Rewrites the readable part of a recording (e.g. one whose recorder was killed with -9: every
/// complete chunk, and so everything up to the writer's last flush) into a complete MCAP file
/// with a summary, streaming (bounded memory), in today's layout (each frame its own image; the
/// old layouts' separate image copies are left out: [`Recovered::image_copies_dropped`]). `dst`
/// must not exist.
pub fn recover(src: &Path, dst: &Path) -> Result<Recovered, RecordingError> {
    let mut reader = MessageReader::open_with(src, true)?;
    let options = SinkOptions {
        viewable: false,
        ..SinkOptions::default()
    };
    // The first record is the `urs` metadata record: read the first message (or the end) to
    // have it before the copy's header is written.
    let first = match reader.next() {
        Some(Err(e @ (RecordingError::NotMcap { .. } | RecordingError::Io { .. }))) => {
            return Err(e)
        }
        other => other,
    };
    let mut metadata = reader.metadata().get("urs").cloned().unwrap_or_default();
    metadata.insert("recovered_from".into(), src.display().to_string());
    let mut sink = McapSink::create_with(dst, metadata, options)?;
    let mut report = Recovered::default();
    for m in first.into_iter().chain(reader.by_ref()) {
        match m {
            Ok(m) if is_frame_image_copy(&m) => report.image_copies_dropped += 1,
            Ok(m) => {
                sink.write_message(&m)?;
                report.messages += 1;
            }
            Err(e) => {
                report.was_damaged = true;
                report.stopped_at = Some(e.to_string());
                break;
            }
        }
    }
    // A file without its end (no footer, no end magic) is damaged even when every chunk read.
    if !ends_with_magic(src)? {
        report.was_damaged = true;
    }
    if let Some(d) = reader.metadata().get(Dropped::RECORD) {
        sink.write_metadata(Dropped::RECORD, d.clone())?;
    }
    sink.finish()?;
    Ok(report)
}

fn ends_with_magic(path: &Path) -> Result<bool, RecordingError> {
    use std::io::{Seek, SeekFrom};
    let io = |source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    if len < 8 {
        return Ok(false);
    }
    f.seek(SeekFrom::End(-8)).map_err(io)?;
    let mut tail = [0u8; 8];
    f.read_exact(&mut tail).map_err(io)?;
    Ok(tail == mcap::MAGIC)
}
