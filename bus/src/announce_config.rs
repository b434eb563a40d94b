//! A node's effective configuration on the bus: published once when it starts, and served to
//! whoever asks later (a recorder started after the node), so that every recording knows what
//! the cell ran and `urs verify` re-runs with it.

use serde::Serialize;
use urs_core::{Clock, Counters, SystemClock};
use urs_protocol::{encode, Key, NodeConfig};
use zenoh::Session;

use crate::publish::{publish_bytes_with_retry, RetryPolicy};
use crate::BusError;

/// The configuration a node announced; serving it lasts as long as this value.
#[derive(Debug)]
pub struct ConfigAnnouncement {
    /// What was published.
    pub config: NodeConfig,
    _queryable: zenoh::query::Queryable<()>,
}

/// Builds the [`NodeConfig`] of a node from its serde configuration.
pub fn node_config<C: Serialize>(
    cell: &str,
    role: &str,
    id: &str,
    config: &C,
    clock: &dyn Clock,
) -> Result<NodeConfig, BusError> {
    let config_json = serde_json::to_string(config).map_err(|source| BusError::ConfigJson {
        role: role.to_string(),
        source,
    })?;
    Ok(NodeConfig {
        cell: cell.to_string(),
        role: role.to_string(),
        id: id.to_string(),
        started_ns: clock.now_ns(),
        version: env!("CARGO_PKG_VERSION").to_string(),
        config_json,
    })
}

/// Publishes a node's effective configuration on `urs/<cell>/config/<role>/<id>` (with the
/// common retry policy) and answers queries on that key with it until the returned value is
/// dropped.
pub async fn announce_config<C: Serialize>(
    session: &Session,
    cell: &str,
    role: &str,
    id: &str,
    config: &C,
    counters: &Counters,
) -> Result<ConfigAnnouncement, BusError> {
    let node = node_config(cell, role, id, config, &SystemClock)?;
    let key = Key::NodeConfig {
        cell: cell.to_string(),
        role: role.to_string(),
        id: id.to_string(),
    }
    .to_string();
    let bytes = encode(&node)?;
    let served = bytes.clone();
    let reply_key = key.clone();
    let queryable = session
        .declare_queryable(&key)
        .callback(move |query| {
            let bytes = served.clone();
            let key = reply_key.clone();
            // The reply is sent from Zenoh's own thread; nothing here blocks.
            let _ = zenoh::Wait::wait(query.reply(&key, bytes));
        })
        .await
        .map_err(BusError::zenoh("declare queryable", key.clone()))?;
    publish_bytes_with_retry(session, &key, bytes, counters, RetryPolicy::default()).await?;
    Ok(ConfigAnnouncement {
        config: node,
        _queryable: queryable,
    })
}
