//! The errors of the bus layer.

use std::path::PathBuf;

use urs_protocol::ProtocolError;

/// Errors of the bus layer. Zenoh's own error (`zenoh::Error`) is kept as the source.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The Zenoh configuration file cannot be read or parsed.
    #[error("zenoh configuration: {}: {source}", path.display())]
    ConfigFile {
        /// The `--zenoh-config` file.
        path: PathBuf,
        /// Zenoh's error.
        #[source]
        source: zenoh::Error,
    },
    /// Zenoh refuses a configuration setting (a bad endpoint, a value of the wrong type).
    #[error("zenoh configuration: {key} = {value}: {source}")]
    ConfigSetting {
        /// The configuration key (`connect/endpoints`, ...).
        key: String,
        /// The JSON5 value given.
        value: String,
        /// Zenoh's error.
        #[source]
        source: zenoh::Error,
    },
    /// The Zenoh session could not be opened (no router reachable, bad endpoint, ...).
    #[error("cannot open zenoh session: {source}")]
    Open {
        /// Zenoh's error.
        #[source]
        source: zenoh::Error,
    },
    /// A message could not be encoded.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// A node's configuration does not serialise to JSON.
    #[error("configuration of {role}: {source}")]
    ConfigJson {
        /// The node's role.
        role: String,
        /// serde_json's error.
        #[source]
        source: serde_json::Error,
    },
    /// Zenoh refused an operation.
    #[error("zenoh {op} on {key}: {source}")]
    Zenoh {
        /// The operation (`put`, `subscribe`, `declare queryable`, ...).
        op: &'static str,
        /// The key expression it was on.
        key: String,
        /// Zenoh's error.
        #[source]
        source: zenoh::Error,
    },
    /// Nodes a caller waits for did not show up in time.
    #[error(
        "zenoh wait for nodes on {key}: no {} in cell {cell} after {waited_ms} ms",
        missing.join(", ")
    )]
    NodesMissing {
        /// The liveliness key expression watched.
        key: String,
        /// The cell.
        cell: String,
        /// The roles still missing.
        missing: Vec<String>,
        /// How long it waited, milliseconds.
        waited_ms: u128,
    },
}

impl BusError {
    /// A `map_err` adapter for a failed Zenoh operation `op` on `key`:
    /// `.await.map_err(BusError::zenoh("subscribe", &key))?`.
    pub fn zenoh(op: &'static str, key: impl Into<String>) -> impl FnOnce(zenoh::Error) -> Self {
        let key = key.into();
        move |source| Self::Zenoh { op, key, source }
    }
}
