//! Reading recordings back: every message with its channel, and the metadata records; and the
//! recovery of a file whose writer died before writing its summary.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use urs_protocol::{decode_keyed, Inbound, InboundError, Key};

use crate::{McapSink, RecordingError};

/// One recorded message.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    /// Channel topic (the Zenoh key for raw channels).
    pub topic: String,
    /// Schema name (`urs.Frame`, `foxglove.CompressedImage`, ...), if the channel has one.
    pub schema: Option<String>,
    /// Schema encoding, if any.
    pub schema_encoding: String,
    /// Schema text.
    pub schema_data: Vec<u8>,
    /// Message encoding of the channel.
    pub encoding: String,
    /// Receive time, ns since the epoch.
    pub log_time_ns: u64,
    /// Sender time, ns since the epoch.
    pub publish_time_ns: u64,
    /// The payload.
    pub data: Vec<u8>,
}

impl RecordedMessage {
    /// Whether the message is a urs message (a raw channel), not a viewable copy.
    pub fn is_urs(&self) -> bool {
        self.encoding == urs_protocol::MESSAGE_ENCODING
    }

    /// The message decoded as its key promises, with key and body checked to agree
    /// (`urs_protocol::decode_keyed`).
    pub fn decode(&self) -> Result<(Key, Inbound), InboundError> {
        decode_keyed(&self.topic, &self.data)
    }
}

/// A whole recording in memory.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// The file.
    pub path: PathBuf,
    /// Size of the file.
    pub size_bytes: u64,
    /// Every message, in file order (= log-time order for urs recordings).
    pub messages: Vec<RecordedMessage>,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

fn convert(m: mcap::Message<'_>) -> RecordedMessage {
    let (schema, schema_encoding, schema_data) = match &m.channel.schema {
        Some(s) => (Some(s.name.clone()), s.encoding.clone(), s.data.to_vec()),
        None => (None, String::new(), Vec::new()),
    };
    RecordedMessage {
        topic: m.channel.topic.clone(),
        schema,
        schema_encoding,
        schema_data,
        encoding: m.channel.message_encoding.clone(),
        log_time_ns: m.log_time,
        publish_time_ns: m.publish_time,
        data: m.data.into_owned(),
    }
}

fn metadata_of(bytes: &[u8]) -> BTreeMap<String, BTreeMap<String, String>> {
    let mut out = BTreeMap::new();
    let Ok(reader) = mcap::read::LinearReader::new_with_options(
        bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    ) else {
        return out;
    };
    for record in reader {
        match record {
            Ok(mcap::records::Record::Metadata(m)) => {
                out.insert(m.name, m.metadata);
            }
            Ok(_) => {}
            // Metadata is read as far as the file is readable (a damaged tail has none).
            Err(_) => break,
        }
    }
    out
}

fn read_file(path: &Path) -> Result<Vec<u8>, RecordingError> {
    std::fs::read(path).map_err(|source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    })
}

impl Recording {
    /// Reads a complete recording; a damaged one is an error (see [`recover`]).
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let bytes = read_file(path)?;
        let messages = mcap::MessageStream::new(&bytes)
            .map_err(|source| RecordingError::NotMcap {
                path: path.to_path_buf(),
                source,
            })?
            .map(|m| m.map(convert))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|source| match source {
                mcap::McapError::BadMagic => RecordingError::NotMcap {
                    path: path.to_path_buf(),
                    source,
                },
                source => RecordingError::Damaged {
                    path: path.to_path_buf(),
                    source,
                },
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            size_bytes: bytes.len() as u64,
            messages,
            metadata: metadata_of(&bytes),
        })
    }

    /// The messages carrying urs messages (raw channels), in order.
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
}

/// Rewrites the readable part of a recording (e.g. one whose recorder was killed with -9: every
/// complete chunk) into a complete MCAP file with a summary.
pub fn recover(src: &Path, dst: &Path) -> Result<Recovered, RecordingError> {
    let bytes = read_file(src)?;
    let stream =
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|source| RecordingError::NotMcap {
            path: src.to_path_buf(),
            source,
        })?;
    let mut metadata = metadata_of(&bytes).remove("urs").unwrap_or_default();
    metadata.insert("recovered_from".into(), src.display().to_string());
    let mut sink = McapSink::create(dst, metadata)?;
    let mut report = Recovered::default();
    for m in stream {
        match m {
            Ok(m) => {
                sink.write_message(&convert(m))?;
                report.messages += 1;
            }
            Err(e) => {
                report.was_damaged = true;
                report.stopped_at = Some(e.to_string());
                break;
            }
        }
    }
    if mcap::read::footer(&bytes).is_err() {
        report.was_damaged = true;
    }
    sink.finish()?;
    Ok(report)
}
