//! A cell's public-key infrastructure and its router's access control, from one description.
//!
//! - [`Ca`]: the certificate authority of a router and the cells on it (EC P-256, PEM). It issues
//!   one leaf per role and identity ([`Ca::issue`]) whose common name is
//!   `<cell>.<role>.<id>` ([`common_name`]): the router's access-control list knows each node
//!   by it, so a certificate is tied to one cell, one role and, for workers and arms, one key
//!   segment (its worker id, its arm id).
//! - [`Site`]: the description of the cells that share one router (their roles and hosts), read
//!   from JSON5 or TOML (`deploy/cell.example.json5`).
//! - [`acl::access_control`]: the router's Zenoh 1.x `access_control` section for a [`Site`],
//!   default deny; [`acl::router_config`] the whole router configuration (TLS with mutual
//!   authentication and that ACL, what `deploy/zenoh/router-tls.json5` is generated from), and
//!   [`acl::client_config`] a node's (`deploy/zenoh/client-tls.json5`).
//!
//! `urs pki` is the command line over this crate; `urs_tests::tls` builds the test cells of the
//! security tests with it, so tests and sites use the same generator.
//!
//! Why one CA per router and not per cell: Zenoh's ACL matches the common name only, not the CA
//! that signed it, so two CAs trusted by one router would let either mint certificates for the
//! other's cell. Isolation between cells comes from the cell in the common name and the ACL.

pub mod acl;
mod ca;
mod site;

pub use ca::{Ca, Leaf, DEFAULT_CA_DAYS, DEFAULT_LEAF_DAYS};
pub use site::{CellSpec, Link, Member, RouterSpec, Site};

use std::fmt;
use std::str::FromStr;

/// What can go wrong making certificates or reading a cell description.
#[derive(Debug, thiserror::Error)]
pub enum PkiError {
    /// A cell, id or host that cannot go into a common name or a key expression.
    #[error("invalid {what} {value:?}: use 1 to 64 characters of A-Z a-z 0-9 _ - (no dots)")]
    BadName { what: &'static str, value: String },
    /// An unknown role.
    #[error("unknown role {0:?}: camera, worker, consensus, arm, recorder, operator, observer or router")]
    BadRole(String),
    /// rcgen refused to make or read a certificate or key.
    #[error("certificate: {0}")]
    Cert(#[from] rcgen::Error),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A cell description that does not parse.
    #[error("{path}: {reason}")]
    Parse { path: String, reason: String },
    /// A cell description that parses but cannot be right (duplicates, no cells, ...).
    #[error("cell description: {0}")]
    Invalid(String),
    /// A validity that does not fit a date.
    #[error("validity of {0} days is out of range")]
    BadValidity(u32),
}

/// The role a certificate is issued for: what the ACL lets its holder do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Role {
    /// camera-edge: manifests and frames.
    Camera,
    /// An inference worker: features and rejections, its own frames.
    Worker,
    /// Consensus: decisions.
    Consensus,
    /// An arm-bridge: its arm's commands and status.
    Arm,
    /// A recorder: reads the cell.
    Recorder,
    /// An operator: reads the cell, emergency stops, bin-emptied events.
    Operator,
    /// `urs watch`: reads the cell.
    Observer,
    /// The router (its certificate carries the names nodes reach it by).
    Router,
}

impl Role {
    /// Every role, in the order of the ACL.
    pub const ALL: [Role; 8] = [
        Role::Camera,
        Role::Worker,
        Role::Consensus,
        Role::Arm,
        Role::Recorder,
        Role::Operator,
        Role::Observer,
        Role::Router,
    ];

    /// The role's name in common names and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Camera => "camera",
            Role::Worker => "worker",
            Role::Consensus => "consensus",
            Role::Arm => "arm",
            Role::Recorder => "recorder",
            Role::Operator => "operator",
            Role::Observer => "observer",
            Role::Router => "router",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Role {
    type Err = PkiError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Role::ALL
            .into_iter()
            .find(|r| r.as_str() == s)
            .ok_or_else(|| PkiError::BadRole(s.to_string()))
    }
}

/// Checks a cell or identity name: a urs key segment without dots, so that `<cell>.<role>.<id>`
/// reads one way only (with dots, cell `a.camera.b` + worker `c` and cell `a` + camera
/// `b.worker.c` would share a common name).
pub fn validate_name(what: &'static str, value: &str) -> Result<(), PkiError> {
    let ok = urs_protocol::keys::validate_id(what, value).is_ok() && !value.contains('.');
    if ok {
        Ok(())
    } else {
        Err(PkiError::BadName {
            what,
            value: value.to_string(),
        })
    }
}

/// The common name of the certificate of `id` in `role` of `cell`: `<cell>.<role>.<id>`.
pub fn common_name(cell: &str, role: Role, id: &str) -> Result<String, PkiError> {
    validate_name("cell", cell)?;
    validate_name("id", id)?;
    Ok(format!("{cell}.{role}.{id}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn common_names_read_one_way() {
        assert_eq!(
            common_name("line1", Role::Worker, "gpu-1").unwrap(),
            "line1.worker.gpu-1"
        );
        for (cell, id) in [("a.camera", "b"), ("a", "b.worker"), ("", "x"), ("a", "*")] {
            assert!(common_name(cell, Role::Camera, id).is_err(), "{cell} {id}");
        }
        assert_eq!("arm".parse::<Role>().unwrap(), Role::Arm);
        assert!("arm-bridge".parse::<Role>().is_err());
    }
}
