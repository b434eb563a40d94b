//! Presence: liveliness tokens of the nodes, and waiting for the roles a cell needs.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::Notify;

use tracing::{debug, info};
use urs_protocol::Key;
use zenoh::Session;

use crate::{AbortOnDrop, BusError};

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

/// How long [`wait_for_roles`] leaves its subscriptions alone before it also asks for the tokens
/// with liveliness queries, and how often it asks again (each query waits as long).
const ROLES_QUERY_EVERY: Duration = Duration::from_secs(1);

/// Waits until every role in `roles` has at least one presence token in the cell: by one
/// liveliness subscription with history per role (`urs/<cell>/node/<role>/*`), and, while a role
/// is still missing after [`ROLES_QUERY_EVERY`], by a liveliness query per missing role every
/// [`ROLES_QUERY_EVERY`] beside them. A router behind on its links has been seen to deliver a
/// fresh subscription's history late or never (issue 14's flood test) while the link was up; a
/// query is a second, independent path to the same token table. Watching each role's own keys,
/// not every node's, keeps the tokens of roles not waited for (an observer's, any number of
/// them) out of the history the wait must read.
pub async fn wait_for_roles(
    session: &Session,
    cell: &str,
    roles: &[String],
    timeout: Duration,
) -> Result<(), BusError> {
    let all = urs_protocol::keys::select::nodes(cell);
    // Tokens up per role, as the subscriptions' callbacks count them.
    let seen: Arc<Mutex<BTreeMap<String, usize>>> = Arc::default();
    let changed = Arc::new(Notify::new());
    let missing = |seen: &Mutex<BTreeMap<String, usize>>| -> Vec<String> {
        let Ok(seen) = seen.lock() else {
            return roles.to_vec();
        };
        roles
            .iter()
            .filter(|r| seen.get(*r).copied().unwrap_or(0) == 0)
            .cloned()
            .collect()
    };
    let mut subs = Vec::with_capacity(roles.len());
    for role in roles {
        let key = urs_protocol::keys::select::nodes_of(cell, role);
        let (seen, changed, role) = (seen.clone(), changed.clone(), role.clone());
        let sub = session
            .liveliness()
            .declare_subscriber(&key)
            .history(true)
            .callback(move |sample| {
                if role_of(&sample).as_deref() != Some(role.as_str()) {
                    return;
                }
                if let Ok(mut seen) = seen.lock() {
                    let n = seen.entry(role.clone()).or_default();
                    match sample.kind() {
                        zenoh::sample::SampleKind::Put => *n += 1,
                        zenoh::sample::SampleKind::Delete => *n = n.saturating_sub(1),
                    }
                }
                changed.notify_one();
            })
            .await
            .map_err(|source| BusError::Zenoh {
                op: "liveliness subscribe",
                key,
                source,
            })?;
        subs.push(sub);
    }
    if missing(&seen).is_empty() {
        return Ok(());
    }
    // The queries run on a task of their own, so a slow one never holds up the subscriptions;
    // each round sends the roles its replies named. Aborted when the wait ends.
    let (tx, mut snapshots) = tokio::sync::mpsc::channel::<BTreeSet<String>>(1);
    let _querier = AbortOnDrop(tokio::spawn(query_roles(
        session.clone(),
        cell.to_string(),
        roles.to_vec(),
        tx,
    )));
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        tokio::select! {
            () = changed.notified() => {
                if missing(&seen).is_empty() {
                    return Ok(());
                }
            }
            Some(present) = snapshots.recv() => {
                if roles.iter().all(|r| present.contains(r)) {
                    info!(
                        key = %all,
                        "every role found by a liveliness query before the subscription saw it"
                    );
                    return Ok(());
                }
            }
            () = tokio::time::sleep_until(deadline) => {
                return Err(BusError::NodesMissing {
                    key: all,
                    cell: cell.to_string(),
                    missing: missing(&seen),
                    waited_ms: timeout.as_millis(),
                });
            }
        }
    }
}

/// The role of a node token's sample, `None` for any other key.
fn role_of(sample: &zenoh::sample::Sample) -> Option<String> {
    match Key::parse(sample.key_expr().as_str()) {
        Ok(Key::Node { role, .. }) => Some(role),
        _ => None,
    }
}

/// Asks for each role's node tokens every [`ROLES_QUERY_EVERY`], the first time after one
/// period, and sends the roles each round's replies named; ends when the receiver is gone.
async fn query_roles(
    session: Session,
    cell: String,
    roles: Vec<String>,
    tx: tokio::sync::mpsc::Sender<BTreeSet<String>>,
) {
    loop {
        tokio::time::sleep(ROLES_QUERY_EVERY).await;
        let mut present = BTreeSet::new();
        for role in &roles {
            let key = urs_protocol::keys::select::nodes_of(&cell, role);
            let replies = match session
                .liveliness()
                .get(&key)
                .timeout(ROLES_QUERY_EVERY)
                .await
            {
                Ok(replies) => replies,
                Err(e) => {
                    debug!(key = %key, error = %e, "liveliness query failed");
                    continue;
                }
            };
            while let Ok(reply) = replies.recv_async().await {
                if let Some(r) = reply.result().ok().and_then(role_of) {
                    present.insert(r);
                }
            }
        }
        if tx.send(present).await.is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_query_path_names_the_roles_whose_tokens_are_up() {
        let (hub, peer) = crate::config::loopback_pair().await;
        let _consensus = announce(&peer, "pc", roles::CONSENSUS, "c0").await.unwrap();
        let _other_cell = announce(&peer, "pc2", roles::ARM_BRIDGE, "a0")
            .await
            .unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::channel(1);
        let _task = AbortOnDrop(tokio::spawn(query_roles(
            hub.clone(),
            "pc".to_string(),
            vec![roles::CONSENSUS.to_string(), roles::ARM_BRIDGE.to_string()],
            tx,
        )));
        // The first query goes out after one period; its token may take a few to be routed.
        let mut last = BTreeSet::new();
        for _ in 0..5 {
            last = tokio::time::timeout(Duration::from_secs(5), rx.recv())
                .await
                .unwrap()
                .unwrap();
            if !last.is_empty() {
                break;
            }
        }
        assert_eq!(last, BTreeSet::from([roles::CONSENSUS.to_string()]));
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_wait_ends_when_every_role_is_up_and_names_the_missing_one_otherwise() {
        let (hub, peer) = crate::config::loopback_pair().await;
        let _consensus = announce(&peer, "pw", roles::CONSENSUS, "c0").await.unwrap();
        let both = [roles::CONSENSUS.to_string(), roles::ARM_BRIDGE.to_string()];
        let waiting = tokio::spawn({
            let hub = hub.clone();
            let both = both.clone();
            async move { wait_for_roles(&hub, "pw", &both, Duration::from_secs(20)).await }
        });
        tokio::time::sleep(Duration::from_millis(1500)).await;
        assert!(!waiting.is_finished(), "the arm-bridge is not up yet");
        let _arm = announce(&peer, "pw", roles::ARM_BRIDGE, "a0")
            .await
            .unwrap();
        tokio::time::timeout(Duration::from_secs(10), waiting)
            .await
            .unwrap()
            .unwrap()
            .unwrap();

        let err = wait_for_roles(
            &hub,
            "pw",
            &["recorder".to_string()],
            Duration::from_millis(2500),
        )
        .await
        .unwrap_err();
        assert!(
            matches!(&err, BusError::NodesMissing { missing, .. } if missing == &["recorder".to_string()]),
            "{err}"
        );
    }
}
