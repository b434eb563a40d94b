//! The errors of the bus layer.

use urs_protocol::ProtocolError;

/// Errors of the bus layer.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The Zenoh configuration is invalid.
    #[error("zenoh configuration: {0}")]
    Config(String),
    /// The Zenoh session could not be opened (no router reachable, bad endpoint, ...).
    #[error("cannot open zenoh session: {0}")]
    Open(String),
    /// A message could not be encoded.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// A node's configuration does not serialise to JSON.
    #[error("configuration of {role}: {source}")]
    ConfigJson {
        role: String,
        #[source]
        source: serde_json::Error,
    },
    /// Zenoh refused an operation.
    #[error("zenoh {op} on {key}: {reason}")]
    Zenoh {
        op: &'static str,
        key: String,
        reason: String,
    },
}
