//! The Zenoh options every node takes, and the Zenoh configuration they describe. Plain serde
//! structs: the command-line flags (`--connect`, ...) are the `urs` binary's (`urs::args::bus`).

use std::path::PathBuf;

use zenoh::Session;

use crate::BusError;

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Peer-to-peer: connects to the endpoints given and to peers it learns of.
    #[default]
    Peer,
    /// Client of a router.
    Client,
    /// Router (one per site; zenohd does the same job).
    Router,
}

/// The Zenoh options of every urs node (`--connect`, `--listen`, ... on the command line).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct BusConfig {
    /// Zenoh mode (default: peer, or the mode of --zenoh-config).
    pub mode: Option<Mode>,
    /// Endpoints to connect to (e.g. tcp/10.0.0.2:7447); repeatable.
    pub connect: Vec<String>,
    /// Endpoints to listen on (e.g. tcp/0.0.0.0:7447); repeatable.
    pub listen: Vec<String>,
    /// Find peers by UDP multicast scouting (off by default: factory networks often block it).
    pub multicast_scouting: bool,
    /// A Zenoh JSON5 configuration file; the flags above override it.
    pub config_file: Option<PathBuf>,
    /// Link lease, milliseconds: a peer silent this long is declared gone (its liveliness tokens
    /// vanish, so camera-edge re-dispatches a dead worker's frames). Zenoh's own default is 10 s.
    pub lease_ms: u64,
    /// How long opening the session waits for the `--connect` endpoints, milliseconds; -1 waits
    /// until they answer (a node started before its router waits for it, retrying every second).
    pub connect_timeout_ms: i64,
}

/// Default link lease: a silent host is noticed within 3 s (a killed process at once: its TCP link
/// closes). With a 1 s lease a multi-process test failed once on a fully loaded 2-core machine.
pub const DEFAULT_LEASE_MS: u64 = 3000;

impl Default for BusConfig {
    fn default() -> Self {
        Self {
            mode: None,
            connect: Vec::new(),
            listen: Vec::new(),
            multicast_scouting: false,
            config_file: None,
            lease_ms: DEFAULT_LEASE_MS,
            connect_timeout_ms: -1,
        }
    }
}

impl BusConfig {
    /// A peer that listens on a loopback port: the hub of an in-process or single-host cell.
    pub fn loopback_hub(port: u16) -> Self {
        Self {
            listen: vec![format!("tcp/127.0.0.1:{port}")],
            ..Self::default()
        }
    }

    /// A peer that connects to a loopback hub.
    pub fn loopback_peer(port: u16) -> Self {
        Self {
            connect: vec![format!("tcp/127.0.0.1:{port}")],
            ..Self::default()
        }
    }

    /// The Zenoh configuration these options describe.
    pub fn to_zenoh(&self) -> Result<zenoh::Config, BusError> {
        let mut config = match &self.config_file {
            Some(path) => {
                zenoh::Config::from_file(path).map_err(|source| BusError::ConfigFile {
                    path: path.clone(),
                    source,
                })?
            }
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|source| BusError::ConfigSetting {
                    key: key.to_string(),
                    value,
                    source,
                })
        };
        // A configuration file's own mode stands unless --mode says otherwise.
        let mode = match (self.mode, &self.config_file) {
            (Some(m), _) => Some(m),
            (None, None) => Some(Mode::Peer),
            (None, Some(_)) => None,
        };
        if let Some(mode) = mode {
            let name = match mode {
                Mode::Peer => "peer",
                Mode::Client => "client",
                Mode::Router => "router",
            };
            set(&mut config, "mode", format!("{name:?}"))?;
        }
        if !self.connect.is_empty() {
            set(&mut config, "connect/endpoints", json_list(&self.connect))?;
        }
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", json_list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            let t = self.connect_timeout_ms.max(-1);
            set(
                &mut config,
                "connect/timeout_ms",
                format!("{{ router: {t}, peer: {t}, client: {t} }}"),
            )?;
            // Zenoh's client gives up at the first refusal unless told otherwise.
            set(
                &mut config,
                "connect/exit_on_failure",
                format!("{{ router: false, peer: false, client: {} }}", t >= 0),
            )?;
            set(
                &mut config,
                "connect/retry",
                "{ period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2 }".into(),
            )?;
        }
        // Four keep-alives per lease, as Zenoh does by default.
        set(
            &mut config,
            "transport/link/tx/lease",
            self.lease_ms.max(100).to_string(),
        )?;
        set(&mut config, "transport/link/tx/keep_alive", "4".into())?;
        // Samples carry their sender's time, which recordings keep as publish time.
        set(
            &mut config,
            "timestamping/enabled",
            "{ router: true, peer: true, client: true }".into(),
        )?;
        if self.config_file.is_none() || self.multicast_scouting {
            set(
                &mut config,
                "scouting/multicast/enabled",
                self.multicast_scouting.to_string(),
            )?;
        }
        Ok(config)
    }
}

/// A JSON list of strings (a `serde_json::Value` always prints).
fn json_list(items: &[String]) -> String {
    serde_json::Value::from(items.to_vec()).to_string()
}

/// Opens a Zenoh session. Needs a multi-thread tokio runtime.
pub async fn open(config: &BusConfig) -> Result<Session, BusError> {
    let zconfig = config.to_zenoh()?;
    zenoh::open(zconfig)
        .await
        .map_err(|source| BusError::Open { source })
}

/// Picks a free TCP port on loopback for a hub (the OS may in theory hand it out again before
/// the hub binds it; good enough for demos and tests on one host).
pub fn free_loopback_port() -> std::io::Result<u16> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(listener.local_addr()?.port())
}

/// A hub and a peer connected to it on a free loopback port, for this crate's tests.
#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) async fn loopback_pair() -> (zenoh::Session, zenoh::Session) {
    let port = free_loopback_port().unwrap();
    let hub = open(&BusConfig::loopback_hub(port)).await.unwrap();
    let peer = open(&BusConfig::loopback_peer(port)).await.unwrap();
    (hub, peer)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::BusError;

    #[test]
    fn config_flags_reach_zenoh() {
        let cfg = BusConfig {
            mode: Some(Mode::Client),
            connect: vec!["tcp/127.0.0.1:7447".into()],
            listen: vec![],
            multicast_scouting: false,
            config_file: None,
            lease_ms: 1500,
            connect_timeout_ms: -1,
        };
        let z = cfg.to_zenoh().unwrap();
        assert_eq!(z.get_json("transport/link/tx/lease").unwrap(), "1500");
        // A client waits for its router instead of exiting at the first refusal.
        assert!(z.get_json("connect/timeout_ms").unwrap().contains("-1"));
        assert!(z
            .get_json("connect/exit_on_failure")
            .unwrap()
            .contains("\"client\":false"));
        assert_eq!(z.get_json("mode").unwrap(), "\"client\"");
        assert!(z
            .get_json("connect/endpoints")
            .unwrap()
            .contains("tcp/127.0.0.1:7447"));
        assert_eq!(z.get_json("scouting/multicast/enabled").unwrap(), "false");
    }

    #[test]
    fn bad_endpoint_is_a_config_error() {
        let cfg = BusConfig {
            connect: vec!["not an endpoint".into()],
            ..BusConfig::default()
        };
        let err = cfg.to_zenoh().unwrap_err();
        assert!(
            matches!(&err, BusError::ConfigSetting { key, .. } if key == "connect/endpoints"),
            "{err:?}"
        );
        // Zenoh's own error is kept as the source.
        let source = std::error::Error::source(&err).expect("zenoh's error as the source");
        assert!(err.to_string().ends_with(&source.to_string()), "{err}");
    }
}
