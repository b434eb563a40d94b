//! Command-line options of the consensus node (`urs node consensus`).

use urs_consensus::ConsensusConfig;

/// Options of the consensus node; the defaults are [`ConsensusConfig::default`]'s.
#[derive(Debug, Clone, clap::Args)]
pub struct ConsensusArgs {
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// The node's id: its presence token `urs/<cell>/node/consensus/<id>`; under TLS the id of
    /// its certificate (`<cell>.consensus.<id>`), the only one the router's ACL lets it announce.
    #[arg(long, default_value = "consensus")]
    pub id: String,
    /// A session whose features are not all in this long after its manifest fails, milliseconds.
    #[arg(long, default_value_t = 120_000)]
    pub session_timeout_ms: u64,
    /// Features of a session whose manifest never comes are dropped after this long, milliseconds.
    #[arg(long, default_value_t = 30_000)]
    pub orphan_timeout_ms: u64,
    /// Sessions tracked at once; more are refused (a flood of bogus sessions cannot exhaust memory).
    #[arg(long, default_value_t = 256)]
    pub max_sessions: usize,
    /// A session missing views with no input for this long has its state asked for again from
    /// camera-edge, milliseconds (0: never; the startup query is always made).
    #[arg(long, default_value_t = 5_000)]
    pub requery_ms: u64,
    /// How long a state query waits for its answers, milliseconds.
    #[arg(long, default_value_t = 2_000)]
    pub query_timeout_ms: u64,
    /// How long a decided session's manifest and decision are served to an arm-bridge that
    /// missed them, milliseconds (0: not served).
    #[arg(long, default_value_t = 600_000)]
    pub serve_decided_ms: u64,
    /// Directory of the crash-safe record of finished session ids (a reused id is still refused
    /// after a restart); none: forgotten on restart.
    #[arg(long)]
    pub state_dir: Option<std::path::PathBuf>,
    /// Objects in one session; a manifest with more fails up front.
    #[arg(long, default_value_t = 4096)]
    pub max_objects: usize,
    /// Views of one object.
    #[arg(long, default_value_t = 64)]
    pub max_views: u32,
    /// Views of a whole session (MVEC keeps every pair's distance).
    #[arg(long, default_value_t = 8192)]
    pub max_frames: usize,
    /// MVEC partitions N.
    #[arg(long, default_value_t = 100_000)]
    pub max_partitions: u32,
    /// Work of one MVEC decision: object pairs clustered, N x objects x (objects - 1) / 2.
    #[arg(long, default_value_t = 2_000_000_000)]
    pub max_mvec_pairs: u64,
    /// Memory of one decision, bytes.
    #[arg(long, default_value_t = 1 << 30)]
    pub max_decision_bytes: u64,
    /// Bytes of features held for sessions whose manifest has not come, all together (the
    /// oldest such sessions are dropped beyond it).
    #[arg(long, default_value_t = 64 << 20)]
    pub max_orphan_bytes: usize,
    /// Bytes of features held for all open sessions together (a vector beyond it is dropped).
    #[arg(long, default_value_t = 1 << 30)]
    pub max_feature_bytes: usize,
    /// The cell's bin memory: `on` decides each session together with what the bins already hold
    /// (a kind keeps its bin all shift long; saved in --state-dir); `off` sorts each session on its
    /// own, its bins numbered from scratch (the paper's protocol).
    #[arg(long, default_value = "on", value_parser = ["on", "off"])]
    pub bin_memory: String,
    /// Items the bin memory keeps per bin (a seeded reservoir of what was placed there).
    #[arg(long, default_value_t = urs_decide::memory::DEFAULT_MEMORY_SIZE)]
    pub bin_memory_size: u32,
    /// Ward height above which a cluster of a session is a kind no bin holds yet: it takes an
    /// empty bin (features are L2-normalised; docs/bin-memory.md).
    #[arg(long, default_value_t = urs_cluster::DEFAULT_NEW_KIND_DISTANCE)]
    pub new_kind_distance: f64,
}

impl ConsensusArgs {
    /// The node's configuration; the cell must be a valid id.
    pub fn into_config(self) -> anyhow::Result<ConsensusConfig> {
        urs_protocol::keys::validate_id("cell", &self.cell)?;
        urs_protocol::keys::validate_id("id", &self.id)?;
        Ok(ConsensusConfig {
            cell: self.cell,
            id: self.id,
            session_timeout_ms: self.session_timeout_ms,
            orphan_timeout_ms: self.orphan_timeout_ms,
            max_sessions: self.max_sessions,
            requery_ms: self.requery_ms,
            query_timeout_ms: self.query_timeout_ms,
            serve_decided_ms: self.serve_decided_ms,
            state_dir: self.state_dir,
            max_objects: self.max_objects,
            max_views: self.max_views,
            max_frames: self.max_frames,
            max_partitions: self.max_partitions,
            max_mvec_pairs: self.max_mvec_pairs,
            max_decision_bytes: self.max_decision_bytes,
            max_orphan_bytes: self.max_orphan_bytes,
            max_feature_bytes: self.max_feature_bytes,
            bin_memory: self.bin_memory == "on",
            bin_memory_size: self.bin_memory_size,
            new_kind_distance: self.new_kind_distance,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flag_defaults_are_the_config_defaults() {
        let args: ConsensusArgs = crate::args::parse_args(&[]).unwrap();
        assert_eq!(args.into_config().unwrap(), ConsensusConfig::default());
        let args: ConsensusArgs =
            crate::args::parse_args(&["--cell", "c1", "--requery-ms", "0"]).unwrap();
        let config = args.into_config().unwrap();
        assert_eq!((config.cell.as_str(), config.requery_ms), ("c1", 0));
        let args: ConsensusArgs = crate::args::parse_args(&["--cell", "a/b"]).unwrap();
        assert!(args.into_config().is_err());
    }
}
