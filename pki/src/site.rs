//! The description of the cells on one router: who holds which certificate, on which host.

use std::collections::BTreeSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{validate_name, PkiError, Role};

/// One router and the cells that share it (`deploy/cell.example.json5`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Site {
    /// The router.
    pub router: RouterSpec,
    /// The cells, each isolated from the others by the ACL.
    pub cells: Vec<CellSpec>,
}

/// The router of a site.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterSpec {
    /// Its id (common name `<first cell>.router.<id>`).
    pub id: String,
    /// Every host name and address nodes reach it by: the subject alternative names of its
    /// certificate (clients verify them); the first is the one client configurations use.
    pub hosts: Vec<String>,
    /// Its port.
    #[serde(default = "default_port")]
    pub port: u16,
    /// The secured link the router listens on and nodes connect by (`quic`, the default, or
    /// `tls`); both are TLS 1.3 with the same certificates and the same ACL.
    #[serde(default)]
    pub link: Link,
}

/// A secured Zenoh link: QUIC (UDP) or TLS over TCP, both authenticated by the cell's
/// certificates (mutual TLS), both matched by the ACL on the certificate's common name.
///
/// QUIC is the default: zenoh-link-tls 1.10.2 reads and writes one rustls connection from two
/// tasks without a common lock, a data race that closes links ("handshake not complete") and
/// has crashed nodes under load (an invalid-opcode trap in its transmit thread); zenoh-link-quic
/// keeps a link's send and receive streams apart (docs/security.md). TLS over TCP is there for
/// sites whose network passes no UDP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Link {
    /// `quic/<host>:<port>` (UDP).
    #[default]
    Quic,
    /// `tls/<host>:<port>` (TCP).
    Tls,
}

impl Link {
    /// The endpoint scheme: `quic` or `tls`.
    pub fn as_str(self) -> &'static str {
        match self {
            Link::Quic => "quic",
            Link::Tls => "tls",
        }
    }

    /// The Zenoh endpoint of `host:port` on this link: `quic/<host>:<port>` or `tls/...`.
    pub fn endpoint(self, host: &str, port: u16) -> String {
        format!("{}/{host}:{port}", self.as_str())
    }
}

fn default_port() -> u16 {
    7447
}

/// One cell: the identities of each role. An identity is its id, or `{ id, host }` (the host it
/// runs on, for the deployment's bookkeeping: certificates are per identity, not per host).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellSpec {
    /// The cell id (`urs/<cell>/...`, `--cell`).
    pub id: String,
    /// camera-edge nodes.
    #[serde(default)]
    pub cameras: Vec<Member>,
    /// Inference workers; the id is the worker's `--id` (its frames' and token's key segment).
    #[serde(default)]
    pub workers: Vec<Member>,
    /// Consensus nodes.
    #[serde(default)]
    pub consensus: Vec<Member>,
    /// Arm-bridges; the id is the bridge's `--arm` (its arm's key segment).
    #[serde(default)]
    pub arms: Vec<Member>,
    /// Recorders.
    #[serde(default)]
    pub recorders: Vec<Member>,
    /// Operators (emergency stops, bins emptied).
    #[serde(default)]
    pub operators: Vec<Member>,
    /// Observers (`urs watch`).
    #[serde(default)]
    pub observers: Vec<Member>,
}

/// One identity of a role.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Member {
    /// Just its id.
    Id(String),
    /// Its id and the host it runs on.
    Host {
        /// The id.
        id: String,
        /// The host.
        host: String,
    },
}

impl Member {
    /// The id.
    pub fn id(&self) -> &str {
        match self {
            Member::Id(id) | Member::Host { id, .. } => id,
        }
    }

    /// The host, if the description names it.
    pub fn host(&self) -> Option<&str> {
        match self {
            Member::Id(_) => None,
            Member::Host { host, .. } => Some(host),
        }
    }
}

impl CellSpec {
    /// The identities of `role` in this cell (none for the router: it belongs to the site).
    pub fn members(&self, role: Role) -> &[Member] {
        match role {
            Role::Camera => &self.cameras,
            Role::Worker => &self.workers,
            Role::Consensus => &self.consensus,
            Role::Arm => &self.arms,
            Role::Recorder => &self.recorders,
            Role::Operator => &self.operators,
            Role::Observer => &self.observers,
            Role::Router => &[],
        }
    }
}

impl Site {
    /// Parses a description: TOML when `toml`, JSON5 (and so JSON) otherwise; `origin` names it
    /// in errors. The result is checked ([`Site::check`]).
    pub fn parse(text: &str, toml: bool, origin: &str) -> Result<Self, PkiError> {
        let parse = |reason: String| PkiError::Parse {
            path: origin.to_string(),
            reason,
        };
        let site: Site = if toml {
            ::toml::from_str(text).map_err(|e| parse(e.to_string()))?
        } else {
            json5::from_str(text).map_err(|e| parse(e.to_string()))?
        };
        site.check()?;
        Ok(site)
    }

    /// Reads a description from a file: TOML if its name ends in `.toml`, JSON5 otherwise.
    pub fn load(path: &Path) -> Result<Self, PkiError> {
        let text = std::fs::read_to_string(path).map_err(|source| PkiError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let toml = path.extension().is_some_and(|e| e == "toml");
        Self::parse(&text, toml, &path.display().to_string())
    }

    /// The cell `id`, if the site has it.
    pub fn cell(&self, id: &str) -> Option<&CellSpec> {
        self.cells.iter().find(|c| c.id == id)
    }

    /// Names are valid key segments, cells and identities of a role unique, at least one cell,
    /// and the router has a host.
    pub fn check(&self) -> Result<(), PkiError> {
        validate_name("router id", &self.router.id)?;
        if self.router.hosts.is_empty() {
            return Err(PkiError::Invalid(
                "the router needs at least one host name or address".into(),
            ));
        }
        if self.cells.is_empty() {
            return Err(PkiError::Invalid("no cells".into()));
        }
        let mut cells = BTreeSet::new();
        for cell in &self.cells {
            validate_name("cell", &cell.id)?;
            if !cells.insert(cell.id.as_str()) {
                return Err(PkiError::Invalid(format!("cell {:?} twice", cell.id)));
            }
            for role in Role::ALL {
                let mut ids = BTreeSet::new();
                for m in cell.members(role) {
                    validate_name("id", m.id())?;
                    if !ids.insert(m.id()) {
                        return Err(PkiError::Invalid(format!(
                            "{} {:?} twice in cell {:?}",
                            role,
                            m.id(),
                            cell.id
                        )));
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json5_and_toml_read_the_same_site() {
        let j = r#"{ router: { id: "r", hosts: ["10.0.0.1"] },
            cells: [{ id: "a", workers: ["w1", { id: "w2", host: "gpu2" }] }] }"#;
        let t = r#"
            [router]
            id = "r"
            hosts = ["10.0.0.1"]
            [[cells]]
            id = "a"
            workers = ["w1", { id = "w2", host = "gpu2" }]
        "#;
        let a = Site::parse(j, false, "j").unwrap();
        let b = Site::parse(t, true, "t").unwrap();
        assert_eq!(a, b);
        assert_eq!(a.router.port, 7447);
        assert_eq!(a.cells[0].workers[1].host(), Some("gpu2"));
    }

    #[test]
    fn bad_sites_are_refused() {
        for bad in [
            r#"{ router: { id: "r", hosts: [] }, cells: [{ id: "a" }] }"#,
            r#"{ router: { id: "r", hosts: ["h"] }, cells: [] }"#,
            r#"{ router: { id: "r", hosts: ["h"] }, cells: [{ id: "a" }, { id: "a" }] }"#,
            r#"{ router: { id: "r", hosts: ["h"] }, cells: [{ id: "a", workers: ["w", "w"] }] }"#,
            r#"{ router: { id: "r", hosts: ["h"] }, cells: [{ id: "a/b" }] }"#,
            r#"{ router: { id: "r", hosts: ["h"] }, cells: [{ id: "a", cameras: ["c.1"] }] }"#,
            r#"{ router: { id: "r", hosts: ["h"] }, cells: [{ id: "a", robots: [] }] }"#,
        ] {
            assert!(Site::parse(bad, false, "x").is_err(), "{bad}");
        }
    }
}
