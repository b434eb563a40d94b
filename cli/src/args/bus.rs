//! The Zenoh options every node and bus command takes (`--connect`, `--listen`, ...): the
//! command-line side of [`urs_bus::BusConfig`].

use std::path::PathBuf;

use urs_bus::{BusConfig, Mode, DEFAULT_LEASE_MS};

/// Zenoh session mode, as `--mode` spells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    /// Peer-to-peer: connects to the endpoints given and to peers it learns of.
    Peer,
    /// Client of a router.
    Client,
    /// Router (one per site; zenohd does the same job).
    Router,
}

impl From<ModeArg> for Mode {
    fn from(mode: ModeArg) -> Self {
        match mode {
            ModeArg::Peer => Mode::Peer,
            ModeArg::Client => Mode::Client,
            ModeArg::Router => Mode::Router,
        }
    }
}

/// The Zenoh options of every urs command that joins a cell; [`BusArgs::into_config`] turns
/// them into the bus crate's [`BusConfig`], whose defaults they share.
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct BusArgs {
    /// Zenoh mode (default: peer, or the mode of --zenoh-config).
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
    /// Endpoints to connect to (e.g. tcp/10.0.0.2:7447); repeatable.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoints to listen on (e.g. tcp/0.0.0.0:7447); repeatable.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Find peers by UDP multicast scouting (off by default: factory networks often block it).
    #[arg(long)]
    pub multicast_scouting: bool,
    /// A Zenoh JSON5 configuration file; the flags above override it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub config_file: Option<PathBuf>,
    /// Link lease, milliseconds: a peer silent this long is declared gone (its liveliness tokens
    /// vanish, so camera-edge re-dispatches a dead worker's frames). Zenoh's own default is 10 s.
    #[arg(long, default_value_t = DEFAULT_LEASE_MS)]
    pub lease_ms: u64,
    /// How long opening the session waits for the `--connect` endpoints, milliseconds; -1 waits
    /// until they answer (a node started before its router waits for it, retrying every second).
    #[arg(long, default_value_t = -1, allow_negative_numbers = true)]
    pub connect_timeout_ms: i64,
}

impl BusArgs {
    /// The bus configuration these options describe.
    pub fn into_config(self) -> BusConfig {
        BusConfig {
            mode: self.mode.map(Mode::from),
            connect: self.connect,
            listen: self.listen,
            multicast_scouting: self.multicast_scouting,
            config_file: self.config_file,
            lease_ms: self.lease_ms,
            connect_timeout_ms: self.connect_timeout_ms,
        }
    }
}

impl From<BusArgs> for BusConfig {
    fn from(args: BusArgs) -> Self {
        args.into_config()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::args::parse_args;

    #[test]
    fn no_flag_is_the_default_configuration() {
        let args: BusArgs = parse_args(&[]).unwrap();
        assert_eq!(args.into_config(), BusConfig::default());
    }

    #[test]
    fn every_bus_flag_parses_as_the_command_lines_spell_it() {
        let args: BusArgs = parse_args(&[
            "--mode",
            "client",
            "--connect",
            "tcp/10.0.0.2:7447",
            "--connect",
            "tls/router.site:7447",
            "--listen",
            "tcp/0.0.0.0:7447",
            "--multicast-scouting",
            "--zenoh-config",
            "/etc/urs/zenoh.json5",
            "--lease-ms",
            "1500",
            "--connect-timeout-ms",
            "-1",
        ])
        .unwrap();
        assert_eq!(
            args.into_config(),
            BusConfig {
                mode: Some(Mode::Client),
                connect: vec!["tcp/10.0.0.2:7447".into(), "tls/router.site:7447".into()],
                listen: vec!["tcp/0.0.0.0:7447".into()],
                multicast_scouting: true,
                config_file: Some(PathBuf::from("/etc/urs/zenoh.json5")),
                lease_ms: 1500,
                connect_timeout_ms: -1,
            }
        );
        for (word, mode) in [
            ("peer", Mode::Peer),
            ("client", Mode::Client),
            ("router", Mode::Router),
        ] {
            let args: BusArgs =
                parse_args(&["--mode", word, "--connect-timeout-ms", "250"]).unwrap();
            let config = args.into_config();
            assert_eq!(config.mode, Some(mode));
            assert_eq!(config.connect_timeout_ms, 250);
        }
        assert!(parse_args::<BusArgs>(&["--mode", "broker"]).is_err());
        assert!(parse_args::<BusArgs>(&["--lease-ms", "-5"]).is_err());
    }
}
