//! Command-line options of the recorder node (`urs record`).

use std::path::PathBuf;

use urs_bus::zenoh::key_expr::KeyExpr;
use urs_recorder::RecorderConfig;

/// Options of the recorder; the defaults are [`RecorderConfig::default`]'s.
#[derive(Debug, Clone, clap::Args)]
pub struct RecorderArgs {
    /// Cell the recorder announces itself in.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// The recorder's id: its presence token `urs/<cell>/node/recorder/<id>`; under TLS the id of
    /// its certificate (`<cell>.recorder.<id>`), the only one the router's ACL lets it announce.
    #[arg(long, default_value = "recorder")]
    pub id: String,
    /// Key expression to record.
    #[arg(long, default_value = "urs/**")]
    pub keys: String,
    /// Output file (refused if it exists, unless --overwrite).
    #[arg(long, short = 'o', default_value = "urs.mcap")]
    pub output: PathBuf,
    /// Output folder instead: files `<cell>-<nnnnnn>-<start time>.mcap`, numbered on from those
    /// already there (what a service restarted after a crash needs).
    #[arg(long)]
    pub output_dir: Option<PathBuf>,
    /// Replace an existing --output file.
    #[arg(long)]
    pub overwrite: bool,
    /// Stop (exit non-zero) before the recorder's files take more than this many bytes, the
    /// folder's earlier files included.
    #[arg(long)]
    pub max_total_bytes: Option<u64>,
    /// Close the open chunk at least this often (ms): what a recorder killed with -9 can lose.
    #[arg(long, default_value_t = 200)]
    pub flush_ms: u64,
    /// Messages larger than this many bytes are dropped (and counted as oversized).
    #[arg(long, default_value_t = 32 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// zstd-compress chunks (frames are JPEG: off by default).
    #[arg(long)]
    pub compress: bool,
    /// Samples queued for the writer before new ones are dropped (and counted).
    #[arg(long, default_value_t = 8192)]
    pub queue: usize,
    /// Keys not to record, even when they match --keys (repeatable key expressions).
    #[arg(long = "exclude", value_name = "KEYEXPR")]
    pub exclude: Vec<String>,
    /// Start a new file (`<name>-0001.mcap`, ...) once this many megabytes of payload are written.
    #[arg(long)]
    pub split_size_mb: Option<u64>,
    /// Start a new file once the current one spans this many seconds.
    #[arg(long)]
    pub split_duration_s: Option<u64>,
    /// Do not write the viewable copies (scene, transforms, logs, JSON); frames stay Foxglove images.
    #[arg(long)]
    pub no_viz: bool,
}

impl RecorderArgs {
    /// The recorder's configuration; `--keys` and every `--exclude` must be key expressions.
    pub fn into_config(self) -> anyhow::Result<RecorderConfig> {
        urs_protocol::keys::validate_id("id", &self.id)?;
        for (flag, k) in std::iter::once(("--keys", &self.keys))
            .chain(self.exclude.iter().map(|k| ("--exclude", k)))
        {
            KeyExpr::try_from(k.as_str())
                .map_err(|e| anyhow::anyhow!("{flag} {k:?}: not a key expression: {e}"))?;
        }
        Ok(RecorderConfig {
            cell: self.cell,
            id: self.id,
            keys: self.keys,
            output: self.output,
            output_dir: self.output_dir,
            overwrite: self.overwrite,
            max_total_bytes: self.max_total_bytes,
            flush_ms: self.flush_ms,
            max_message_bytes: self.max_message_bytes,
            compress: self.compress,
            queue: self.queue,
            exclude: self.exclude,
            split_size_mb: self.split_size_mb,
            split_duration_s: self.split_duration_s,
            no_viz: self.no_viz,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_defaults_are_the_configuration_defaults() {
        let args: RecorderArgs = crate::args::parse_args(&[]).unwrap();
        assert_eq!(args.into_config().unwrap(), RecorderConfig::default());
    }

    #[test]
    fn a_bad_exclude_is_refused_before_the_node_starts() {
        let args: RecorderArgs = crate::args::parse_args(&["--exclude", "urs/a//b"]).unwrap();
        assert!(args.into_config().is_err());
    }
}
