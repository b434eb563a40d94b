//! Presence: liveliness tokens of the nodes, and waiting for the roles a cell needs.

use std::collections::BTreeMap;
use std::time::Duration;

use urs_protocol::Key;
use zenoh::Session;

use crate::BusError;

/// Node roles, as they appear in presence tokens.
pub mod roles {
    /// The consensus node.
    pub const CONSENSUS: &str = "consensus";
    /// The arm-bridge.
    pub const ARM_BRIDGE: &str = "arm-bridge";
    /// A recorder.
    pub const RECORDER: &str = "recorder";
}

/// Declares a node's presence token `urs/<cell>/node/<role>/<id>`. Declare it after the node's
/// subscribers: Zenoh keeps declarations of one session in order, so a peer that sees the token
/// knows the subscriptions are in place. The presence lasts as long as the token.
pub async fn announce(
    session: &Session,
    cell: &str,
    role: &str,
    id: &str,
) -> Result<zenoh::liveliness::LivelinessToken, BusError> {
    let key = Key::Node {
        cell: cell.to_string(),
        role: role.to_string(),
        id: id.to_string(),
    }
    .to_string();
    session
        .liveliness()
        .declare_token(&key)
        .await
        .map_err(BusError::zenoh("liveliness token", key))
}

/// Waits until every role in `roles` has at least one presence token in the cell.
pub async fn wait_for_roles(
    session: &Session,
    cell: &str,
    roles: &[String],
    timeout: Duration,
) -> Result<(), BusError> {
    let key = urs_protocol::keys::select::nodes(cell);
    let zerr = |source: zenoh::Error| BusError::Zenoh {
        op: "liveliness subscribe",
        key: key.clone(),
        source,
    };
    let sub = session
        .liveliness()
        .declare_subscriber(&key)
        .history(true)
        .await
        .map_err(zerr)?;
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let missing = |seen: &BTreeMap<String, usize>| -> Vec<String> {
        roles
            .iter()
            .filter(|r| seen.get(*r).copied().unwrap_or(0) == 0)
            .cloned()
            .collect()
    };
    let deadline = tokio::time::Instant::now() + timeout;
    while !missing(&seen).is_empty() {
        let sample = match tokio::time::timeout_at(deadline, sub.recv_async()).await {
            Ok(Ok(s)) => s,
            Ok(Err(e)) => return Err(zerr(e)),
            Err(_) => {
                return Err(BusError::NodesMissing {
                    key: key.clone(),
                    cell: cell.to_string(),
                    missing: missing(&seen),
                    waited_ms: timeout.as_millis(),
                })
            }
        };
        if let Ok(Key::Node { role, .. }) = Key::parse(sample.key_expr().as_str()) {
            let n = seen.entry(role).or_default();
            match sample.kind() {
                zenoh::sample::SampleKind::Put => *n += 1,
                zenoh::sample::SampleKind::Delete => *n = n.saturating_sub(1),
            }
        }
    }
    Ok(())
}
