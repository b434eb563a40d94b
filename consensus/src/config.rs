//! The configuration of the consensus node: a plain serde struct (the command line in the `urs`
//! binary fills it in; recordings carry it as JSON).

use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use urs_decide::{SessionLimits, TableConfig};

/// Options of the consensus node. Every field has the default of the `urs node consensus` flag
/// of the same name.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct ConsensusConfig {
    /// Cell id (default `cell0`).
    pub cell: String,
    /// The node's id (default `consensus`): its presence token `urs/<cell>/node/consensus/<id>`
    /// and its configuration's key. Under TLS it is the id of its certificate
    /// (`<cell>.consensus.<id>`): the router's ACL lets a consensus certificate declare presence
    /// under its own id only, one key, so it cannot fill a new node's token history.
    pub id: String,
    /// A session whose features are not all in this long after its manifest fails, milliseconds
    /// (default 120 000).
    pub session_timeout_ms: u64,
    /// Features of a session whose manifest never comes are dropped after this long,
    /// milliseconds (default 30 000).
    pub orphan_timeout_ms: u64,
    /// Sessions tracked at once; more are refused, so a flood of bogus sessions cannot exhaust
    /// memory (default 256).
    pub max_sessions: usize,
    /// A session missing views with no input for this long has its state asked for again from
    /// camera-edge, milliseconds; 0: never (the startup query is always made) (default 5 000).
    pub requery_ms: u64,
    /// How long a state query waits for its answers, milliseconds (default 2 000).
    pub query_timeout_ms: u64,
    /// How long a decided session's manifest and decision are served to whoever asks (an
    /// arm-bridge that restarted), milliseconds; 0: not served (default 600 000).
    pub serve_decided_ms: u64,
    /// Where the crash-safe record of finished session ids is kept (`decided.log`), so that a
    /// reused id is still refused after a restart; none: the memory is lost on restart
    /// (default none).
    pub state_dir: Option<PathBuf>,
    /// Objects in one session; a manifest with more fails up front (default 4096).
    pub max_objects: usize,
    /// Views of one object (default 64).
    pub max_views: u32,
    /// Views of a whole session: MVEC keeps every pair's distance (default 8192, 268 MB).
    pub max_frames: usize,
    /// MVEC partitions N (default 100 000).
    pub max_partitions: u32,
    /// Work of one MVEC decision, object pairs clustered, N x objects x (objects - 1) / 2
    /// (default 2e9, well under a minute for a few hundred objects, refusing 4096 objects at
    /// N = 1000, ~8 min; the bundled sample is 3.8e5).
    pub max_mvec_pairs: u64,
    /// Memory of one decision, bytes: N x objects x 8 of draws, the views' pairwise distances
    /// and an object-distance matrix (default 1 GiB).
    pub max_decision_bytes: u64,
    /// Bytes of features held for sessions whose manifest has not come, all together; beyond
    /// it the oldest such sessions are dropped, counted (`orphan_sessions_shed`) and logged
    /// (default 64 MiB).
    pub max_orphan_bytes: usize,
    /// Bytes of features held for all open sessions together; a vector beyond it is dropped,
    /// counted (`features_shed`) and logged (default 1 GiB).
    pub max_feature_bytes: usize,
    /// The cell's bin memory: each session is decided together with what the bins already hold,
    /// so a kind keeps its bin all shift long; off: each session on its own, its bins numbered
    /// from scratch (the paper's protocol) (default on).
    pub bin_memory: bool,
    /// Items the bin memory keeps per bin (a seeded reservoir of what was placed there)
    /// (default 64).
    pub bin_memory_size: u32,
    /// Ward height above which a cluster of a session is a kind no bin holds yet (features are
    /// L2-normalised) (default 0.7).
    pub new_kind_distance: f64,
}

impl Default for ConsensusConfig {
    fn default() -> Self {
        let limits = SessionLimits::default();
        Self {
            cell: "cell0".into(),
            id: "consensus".into(),
            session_timeout_ms: 120_000,
            orphan_timeout_ms: 30_000,
            max_sessions: 256,
            requery_ms: 5_000,
            query_timeout_ms: 2_000,
            serve_decided_ms: 600_000,
            state_dir: None,
            max_objects: limits.max_objects,
            max_views: limits.max_views,
            max_frames: limits.max_frames,
            max_partitions: limits.max_partitions,
            max_mvec_pairs: limits.max_mvec_pairs,
            max_decision_bytes: limits.max_decision_bytes,
            max_orphan_bytes: urs_decide::DEFAULT_MAX_ORPHAN_BYTES,
            max_feature_bytes: urs_decide::DEFAULT_MAX_FEATURE_BYTES,
            bin_memory: true,
            bin_memory_size: urs_decide::memory::DEFAULT_MEMORY_SIZE,
            new_kind_distance: urs_decide::shift::MemorySettings::default().new_kind_distance,
        }
    }
}

impl ConsensusConfig {
    /// The session table's limits.
    pub fn table(&self) -> TableConfig {
        TableConfig {
            session_timeout: Duration::from_millis(self.session_timeout_ms),
            orphan_timeout: Duration::from_millis(self.orphan_timeout_ms),
            requery: Some(Duration::from_millis(self.requery_ms)).filter(|d| !d.is_zero()),
            max_sessions: self.max_sessions.max(1),
            limits: self.limits(),
            max_orphan_bytes: self.max_orphan_bytes,
            max_feature_bytes: self.max_feature_bytes,
        }
    }

    /// What one session may ask of this cell.
    pub fn limits(&self) -> SessionLimits {
        SessionLimits {
            max_objects: self.max_objects,
            max_views: self.max_views,
            max_frames: self.max_frames,
            max_partitions: self.max_partitions,
            max_mvec_pairs: self.max_mvec_pairs,
            max_decision_bytes: self.max_decision_bytes,
        }
    }

    /// The bin memory's settings.
    pub fn memory(&self) -> urs_decide::shift::MemorySettings {
        urs_decide::shift::MemorySettings {
            capacity: self.bin_memory_size.max(1),
            seed: 0,
            new_kind_distance: self.new_kind_distance,
        }
    }

    /// How long a state query waits (at least 1 ms).
    pub fn query_timeout(&self) -> Duration {
        Duration::from_millis(self.query_timeout_ms.max(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_json_object_is_the_default() {
        let c: ConsensusConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(c, ConsensusConfig::default());
        let c: ConsensusConfig = serde_json::from_str(r#"{"requery_ms":0}"#).unwrap();
        assert_eq!(c.table().requery, None);
        assert_eq!(
            ConsensusConfig::default().table().requery,
            Some(Duration::from_secs(5))
        );
    }
}
