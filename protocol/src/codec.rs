//! The wire format: `b"URS"`, the format version, the message kind, then a bincode 2 body.

use std::fmt;

use serde::{de::DeserializeOwned, Serialize};

use crate::{limits, ProtocolError};

/// Version of the wire format. Bump it on any change to a message layout: older readers then refuse
/// the new messages by name instead of misreading them.
pub const FORMAT_VERSION: u8 = 2;

const MAGIC: [u8; 3] = *b"URS";
/// Bytes before the bincode body.
pub const HEADER_LEN: usize = 5;

/// bincode's own allocation limit: no length prefix may claim more than the largest message.
const BINCODE_LIMIT: usize = limits::MAX_FRAME_MESSAGE_BYTES;

pub(crate) fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<BINCODE_LIMIT>()
}

/// The kind byte of the header, one per message type.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum MessageKind {
    /// [`crate::SessionManifest`]
    Manifest = 1,
    /// [`crate::Frame`]
    Frame = 2,
    /// [`crate::Features`]
    Features = 3,
    /// [`crate::Decision`]
    Decision = 4,
    /// [`crate::SessionError`]
    SessionError = 5,
    /// [`crate::ArmCommand`]
    ArmCommand = 6,
    /// [`crate::ArmStatus`]
    ArmStatus = 7,
    /// [`crate::FrameRejected`]
    FrameRejected = 8,
    /// [`crate::EStop`]
    EStop = 9,
    /// [`crate::ViewRequest`]
    ViewRequest = 10,
    /// [`crate::ViewReply`]
    ViewReply = 11,
    /// [`crate::NodeConfig`]
    NodeConfig = 12,
    /// A new version of a cell's bin memory ([`crate::BinMemoryState`]).
    BinMemory = 13,
    /// The operator emptied one bin or all of them ([`crate::BinsEmptied`]).
    BinsEmptied = 14,
    /// The answer camera-edge took for a view ([`crate::ViewAccepted`]).
    Accepted = 15,
}

impl MessageKind {
    /// All kinds, in kind-byte order.
    pub const ALL: [MessageKind; 15] = [
        MessageKind::Manifest,
        MessageKind::Frame,
        MessageKind::Features,
        MessageKind::Decision,
        MessageKind::SessionError,
        MessageKind::ArmCommand,
        MessageKind::ArmStatus,
        MessageKind::FrameRejected,
        MessageKind::EStop,
        MessageKind::ViewRequest,
        MessageKind::ViewReply,
        MessageKind::NodeConfig,
        MessageKind::BinMemory,
        MessageKind::BinsEmptied,
        MessageKind::Accepted,
    ];

    /// The kind of a header byte.
    pub fn from_byte(byte: u8) -> Result<Self, ProtocolError> {
        Self::ALL
            .into_iter()
            .find(|k| *k as u8 == byte)
            .ok_or(ProtocolError::UnknownKind(byte))
    }

    /// Schema name used in recordings (`urs.<Type>`).
    pub fn schema_name(self) -> &'static str {
        match self {
            MessageKind::Manifest => "urs.SessionManifest",
            MessageKind::Frame => "urs.Frame",
            MessageKind::Features => "urs.Features",
            MessageKind::Decision => "urs.Decision",
            MessageKind::SessionError => "urs.SessionError",
            MessageKind::ArmCommand => "urs.ArmCommand",
            MessageKind::ArmStatus => "urs.ArmStatus",
            MessageKind::FrameRejected => "urs.FrameRejected",
            MessageKind::EStop => "urs.EStop",
            MessageKind::ViewRequest => "urs.ViewRequest",
            MessageKind::ViewReply => "urs.ViewReply",
            MessageKind::NodeConfig => "urs.NodeConfig",
            MessageKind::BinMemory => "urs.BinMemory",
            MessageKind::BinsEmptied => "urs.BinsEmptied",
            MessageKind::Accepted => "urs.ViewAccepted",
        }
    }

    /// Largest encoded message of this kind.
    pub fn size_limit(self) -> usize {
        match self {
            MessageKind::Frame => limits::MAX_FRAME_MESSAGE_BYTES,
            // 1280 f32 values plus metadata; MAX_FEATURE_DIM f32 values at most.
            MessageKind::Features => limits::MAX_FEATURE_DIM * 5 + 4096,
            // Centroids (4 bytes a value at most) and the bins' session ids.
            MessageKind::BinMemory => crate::MAX_MEMORY_CENTROID_VALUES * 4 + (2 << 20),
            _ => limits::MAX_SMALL_MESSAGE_BYTES,
        }
    }
}

impl fmt::Display for MessageKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.schema_name().trim_start_matches("urs."))
    }
}

/// A message type with its kind byte and its consistency rules.
pub trait Message: Serialize + DeserializeOwned {
    /// The header's kind byte for this type.
    const KIND: MessageKind;
    /// Checks the rules a decoded value must follow (limits, consistency); called by [`decode`]
    /// and by [`encode`], so an invalid value is never sent either.
    fn validate(&self) -> Result<(), crate::Invalid>;

    /// Appends the bincode body. The default is serde's layout of the type; a type that grew a
    /// trailing field overrides this (and [`Message::decode_body`]) to keep its old bytes.
    fn encode_body(&self, out: &mut Vec<u8>) -> Result<(), bincode::error::EncodeError> {
        bincode::serde::encode_into_std_write(self, out, bincode_config()).map(|_| ())
    }

    /// Decodes a bincode body: the value and the bytes it used.
    fn decode_body(body: &[u8]) -> Result<(Self, usize), bincode::error::DecodeError> {
        bincode::serde::decode_from_slice(body, bincode_config())
    }
}

/// The parsed header of an encoded message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Format version of the sender.
    pub version: u8,
    /// Message kind.
    pub kind: MessageKind,
}

/// Reads the header alone: enough for a recorder to name the schema of a message.
pub fn peek_header(bytes: &[u8]) -> Result<Header, ProtocolError> {
    if bytes.len() < HEADER_LEN {
        return Err(ProtocolError::Truncated {
            len: bytes.len(),
            needed: HEADER_LEN,
        });
    }
    let magic = [bytes[0], bytes[1], bytes[2]];
    if magic != MAGIC {
        return Err(ProtocolError::BadMagic { found: magic });
    }
    if bytes[3] != FORMAT_VERSION {
        return Err(ProtocolError::UnsupportedVersion {
            found: bytes[3],
            supported: FORMAT_VERSION,
        });
    }
    Ok(Header {
        version: bytes[3],
        kind: MessageKind::from_byte(bytes[4])?,
    })
}

/// Encodes a message with its header, after checking it.
pub fn encode<M: Message>(message: &M) -> Result<Vec<u8>, ProtocolError> {
    message
        .validate()
        .map_err(|reason| ProtocolError::Invalid {
            kind: M::KIND,
            reason,
        })?;
    let mut out = Vec::with_capacity(256);
    out.extend_from_slice(&MAGIC);
    out.push(FORMAT_VERSION);
    out.push(M::KIND as u8);
    message
        .encode_body(&mut out)
        .map_err(|e| ProtocolError::Encode {
            kind: M::KIND,
            reason: e.to_string(),
        })?;
    if out.len() > M::KIND.size_limit() {
        return Err(ProtocolError::TooLarge {
            kind: M::KIND,
            len: out.len(),
            limit: M::KIND.size_limit(),
        });
    }
    Ok(out)
}

/// Decodes and checks a message of type `M`. Never panics, whatever the bytes.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, ProtocolError> {
    let header = peek_header(bytes)?;
    if header.kind != M::KIND {
        return Err(ProtocolError::WrongKind {
            expected: M::KIND,
            found: header.kind,
        });
    }
    if bytes.len() > M::KIND.size_limit() {
        return Err(ProtocolError::TooLarge {
            kind: M::KIND,
            len: bytes.len(),
            limit: M::KIND.size_limit(),
        });
    }
    let body = &bytes[HEADER_LEN..];
    let (message, used): (M, usize) =
        M::decode_body(body).map_err(|e| ProtocolError::Malformed {
            kind: M::KIND,
            reason: e.to_string(),
        })?;
    if used != body.len() {
        return Err(ProtocolError::TrailingBytes {
            kind: M::KIND,
            extra: body.len() - used,
        });
    }
    message
        .validate()
        .map_err(|reason| ProtocolError::Invalid {
            kind: M::KIND,
            reason,
        })?;
    Ok(message)
}

/// Wire encoding name of urs messages, as recordings name it.
pub const MESSAGE_ENCODING: &str = "x-urs-bincode";
/// Encoding name of the schema texts of [`schema_text`].
pub const SCHEMA_ENCODING: &str = "x-urs-schema";

/// A readable description of each message layout, stored with recordings so that a file explains
/// itself to a reader that has no urs source at hand.
pub fn schema_text(kind: MessageKind) -> &'static str {
    match kind {
        MessageKind::Manifest => "header: b\"URS\" u8 version=2 u8 kind=1; body: bincode 2 standard (varint)\nSessionManifest { session: String, cell: String, created_ns: u64, source: String, bins: u32, seed: u64, clustering: { method: enum(auto, single_view, mvec), linkage: enum(ward, average, complete, single), consensus_linkage: enum(..), partitions: u32 }, objects: [ObjectSpec { id: u32, views: u32, pose: { x_m: f64, y_m: f64, z_m: f64, yaw_rad: f64 }, label: Option<String> }] } then, only when the session's feature space is declared, a trailer Option<FeatureSpace { model_id: String, model_sha256: Option<String>, dim: Option<u32> }> (always Some)",
        MessageKind::Frame => "header: b\"URS\" u8 version=2 u8 kind=2; body: bincode 2 standard (varint)\nFrame { session: String, object: u32, view: u32, capture_ns: u64, encoding: enum(jpeg, png), width: u32, height: u32, data: bytes, roi: Option<{ x: u32, y: u32, width: u32, height: u32 }> }",
        MessageKind::Features => "header: b\"URS\" u8 version=2 u8 kind=3; body: bincode 2 standard (varint)\nFeatures { session: String, object: u32, view: u32, model_id: String, model_sha256: String, dim: u32, values: [f32], worker: String, capture_ns: u64, compute_us: u64 }",
        MessageKind::Decision => "header: b\"URS\" u8 version=2 u8 kind=4; body: bincode 2 standard (varint)\nDecision { session: String, cell: String, method: enum(auto, single_view, mvec), clustering: ClusteringSpec, bins: u32, seed: u64, model_sha256: String, features_used: u32, assignments: [{ object: u32, bin: u32, confidence: f64 }] } then, only when the session was decided with the cell's bin memory, a trailer Option<MemoryRef { version: u64, digest: String }> (always Some)",
        MessageKind::SessionError => "header: b\"URS\" u8 version=2 u8 kind=5; body: bincode 2 standard (varint)\nSessionError { session: String, cell: String, stage: String, code: enum(timeout, invalid_input, clustering_failed, arm_failed), reason: String, missing: [{ object: u32, view: u32 }] }",
        MessageKind::ArmCommand => "header: b\"URS\" u8 version=2 u8 kind=6; body: bincode 2 standard (varint)\nArmCommand { session: String, arm: String, seq: u32, object: u32, bin: u32, pick: Pose, place: Pose, joints: [[f64; 6]], motion_ms: u64 }",
        MessageKind::ArmStatus => "header: b\"URS\" u8 version=2 u8 kind=7; body: bincode 2 standard (varint)\nArmStatus { session: String, arm: String, seq: u32, object: u32, state: enum(started, picked, done, rejected, failed, session_complete, emergency_stop, reset), sim_time_ms: u64, detail: String, joints: [f64; 6] }",
        MessageKind::FrameRejected => "header: b\"URS\" u8 version=2 u8 kind=8; body: bincode 2 standard (varint)\nFrameRejected { session: String, object: u32, view: u32, worker: String, reason: String }",
        MessageKind::EStop => "header: b\"URS\" u8 version=2 u8 kind=9; body: bincode 2 standard (varint)\nEStop { arm: String, engaged: bool, reason: String, sent_ns: u64 }",
        MessageKind::ViewRequest => "header: b\"URS\" u8 version=2 u8 kind=10; body: bincode 2 standard (varint)\nViewRequest { session: String, arm: String, object: u32, view: u32, camera: Pose }",
        MessageKind::ViewReply => "header: b\"URS\" u8 version=2 u8 kind=11; body: bincode 2 standard (varint)\nViewReply { session: String, arm: String, object: u32, view: u32, reached: bool, reason: String, joints: [f64; 6], motion_ms: u64 }",
        MessageKind::NodeConfig => "header: b\"URS\" u8 version=2 u8 kind=12; body: bincode 2 standard (varint)\nNodeConfig { cell: String, role: String, id: String, started_ns: u64, version: String, config_json: String }",
        MessageKind::BinMemory => "header: b\"URS\" u8 version=2 u8 kind=13; body: bincode 2 standard (varint)\nBinMemoryState { cell: String, version: u64, digest: String, cause: enum(session { session: String, used_version: u64 }, emptied { bin: Option<u32>, event: String }, restored), model_sha256: String, capacity: u32, seed: u64, bins: [BinSummary { placed: u64, items: u32, sessions: [String], centroid: [f32] }] }",
        MessageKind::BinsEmptied => "header: b\"URS\" u8 version=2 u8 kind=14; body: bincode 2 standard (varint)\nBinsEmptied { cell: String, bin: Option<u32>, event: String, operator: String, created_ns: u64 }",
        MessageKind::Accepted => "header: b\"URS\" u8 version=2 u8 kind=15; body: bincode 2 standard (varint)\nViewAccepted { session: String, object: u32, view: u32, worker: String, rejected: bool }",
    }
}
