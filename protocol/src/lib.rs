//! What every urs process agrees on: the message types, their wire format, the key expressions they
//! travel on, and the size limits that keep a hostile or broken peer from exhausting a node.
//!
//! The wire format is a five-byte header (`URS` magic, format version, message kind) followed by a
//! bincode 2 body. A reader rejects a message of another format version or of the wrong kind with a
//! clear error instead of misreading it.

pub mod codec;
pub mod inbound;
pub mod invalid;
pub mod keys;
pub mod limits;
pub mod messages;

pub use codec::{
    decode, encode, peek_header, schema_text, Header, Message, MessageKind, FORMAT_VERSION,
    MESSAGE_ENCODING, SCHEMA_ENCODING,
};
pub use inbound::{decode_keyed, Inbound, InboundError};
pub use invalid::Invalid;
pub use keys::{Key, KeyError};
pub use messages::*;

/// Everything that can go wrong when reading or checking a message.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ProtocolError {
    /// The buffer is shorter than the header.
    #[error("message truncated: {len} bytes, the header alone needs {needed}")]
    Truncated { len: usize, needed: usize },
    /// The buffer does not start with the urs magic bytes.
    #[error("not a urs message (bad magic bytes {found:02x?})")]
    BadMagic { found: [u8; 3] },
    /// The sender speaks another format version.
    #[error("unsupported message format version {found} (this build reads version {supported})")]
    UnsupportedVersion { found: u8, supported: u8 },
    /// The kind byte names no known message type.
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    /// The message is of another kind than the one expected on this key.
    #[error("expected a {expected} message, got a {found} message")]
    WrongKind {
        expected: MessageKind,
        found: MessageKind,
    },
    /// The message exceeds the size limit of its kind.
    #[error("{kind} message of {len} bytes exceeds the limit of {limit} bytes")]
    TooLarge {
        kind: MessageKind,
        len: usize,
        limit: usize,
    },
    /// The body is not valid bincode for this message type.
    #[error("malformed {kind} body: {reason}")]
    Malformed { kind: MessageKind, reason: String },
    /// Bytes remain after the body.
    #[error("{kind} message has {extra} trailing bytes")]
    TrailingBytes { kind: MessageKind, extra: usize },
    /// The message decoded but breaks a rule of its type (a limit, a consistency check).
    #[error("invalid {kind} message: {reason}")]
    Invalid {
        kind: MessageKind,
        #[source]
        reason: Invalid,
    },
    /// Encoding failed (only for values that break the limits).
    #[error("cannot encode {kind} message: {reason}")]
    Encode { kind: MessageKind, reason: String },
}
