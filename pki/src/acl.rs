//! The router's access-control list (Zenoh 1.x `access_control`) and the TLS configurations of
//! the router and the nodes, generated from a [`Site`].
//!
//! Every rule names the cell's keys (`urs/<cell>/...`), never `urs/*`: a certificate of one cell
//! matches no rule of another, so it can neither read nor write that cell's keys. Zenoh cannot
//! put a certificate's name into a key expression, so where a key carries an identity the
//! identity's own rules are generated from the description, one subject per certificate:
//! - a worker subscribes to, re-fetches and receives only the frames addressed to it
//!   (`.../frame/<worker>/...`), publishes features and rejections only under its own name
//!   (`.../features/<worker>/...`, `.../rejected/<worker>/...`), and declares only its own token
//!   (`urs/<c>/worker/<worker>/<capacity>`, 1 to 64: one key each, not `*`);
//! - an arm-bridge commands, reports and serves only its own arm (`urs/<c>/arm/<arm>/...`) and
//!   follows only its own emergency stop;
//! - consensus, an arm-bridge and a recorder declare presence under their own id only
//!   (`urs/<c>/node/<role>/<id>`, one key).
//!
//! Token keys are bounded so because Zenoh sends a node that subscribes to tokens with history
//! (as camera-edge waits for the nodes and the workers) one declaration per key that holds a
//! token: one consensus certificate that declared 20 000 keys of `node/consensus/*` made a fresh
//! client's `node/*/*` query take 10 s and still miss a quarter of them, and its wait for the
//! nodes run out twice at 60 s (measured 2026-12-25, `tests/tests/token_flood.rs`). Observers
//! still declare any `node/observer/*` (a session's observer is named after the session).
//!
//! What the keys do not carry, the ACL cannot bind: a worker may publish features under its own
//! name for views it was never sent (camera-edge's acceptances, `.../accepted/<o>/<v>`, which
//! only a camera may publish, tell consensus which answer counts); manifests and frames name no
//! camera. Rules are allow-only, default deny; Zenoh
//! allows a message when any subject of the sender allows it.
//!
//! Zenoh checks ingress (what a node sends or declares) and egress (what the router forwards to
//! it) with "the rule's key expression includes the message's": a subscription to `urs/**` is
//! refused to every role, since no rule includes it. Egress rules for queries stay as wide as
//! the queries other roles send (camera-edge asks `urs/<c>/arm/*/status`), so they are per cell,
//! not per identity.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::{common_name, Ca, Leaf, PkiError, Role, Site};

/// One rule of the ACL.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rule {
    /// `<cell>.<role>[.<id>].<what>`.
    pub id: String,
    /// Always `allow` (the default is deny).
    pub permission: &'static str,
    /// `ingress`, `egress`.
    pub flows: Vec<&'static str>,
    /// Zenoh message kinds.
    pub messages: Vec<&'static str>,
    /// Key expressions.
    pub key_exprs: Vec<String>,
}

/// A subject: the certificates with these common names.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Subject {
    /// `<cell>.<role>` or `<cell>.<role>.<id>`.
    pub id: String,
    /// Common names.
    pub cert_common_names: Vec<String>,
}

/// A policy: rules for subjects.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Policy {
    /// Same as its subject.
    pub id: String,
    /// Subject ids.
    pub subjects: Vec<String>,
    /// Rule ids.
    pub rules: Vec<String>,
}

/// Zenoh's `access_control` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AccessControl {
    /// Always true.
    pub enabled: bool,
    /// Always `deny`.
    pub default_permission: &'static str,
    /// Rules.
    pub rules: Vec<Rule>,
    /// Subjects.
    pub subjects: Vec<Subject>,
    /// Policies.
    pub policies: Vec<Policy>,
}

/// A rule before the cell and identity are filled in: `{c}` is the cell, `{id}` the identity.
#[derive(Clone, Copy)]
struct Template {
    what: &'static str,
    flows: &'static [&'static str],
    messages: &'static [&'static str],
    keys: &'static [&'static str],
}

const IN: &[&str] = &["ingress"];
const OUT: &[&str] = &["egress"];

const fn t(
    what: &'static str,
    flows: &'static [&'static str],
    messages: &'static [&'static str],
    keys: &'static [&'static str],
) -> Template {
    Template {
        what,
        flows,
        messages,
        keys,
    }
}

const CAMERA_FOLLOWS: &[&str] = &[
    "urs/{c}/session/*/features/*/*/*",
    "urs/{c}/session/*/rejected/*/*/*",
    "urs/{c}/session/*/decision",
    "urs/{c}/session/*/error",
    "urs/{c}/arm/*/status",
];
const CAMERA_ASKS: &[&str] = &[
    "urs/{c}/session/*/decision",
    "urs/{c}/session/*/error",
    "urs/{c}/arm/*/status",
    // Viewpoint requests of the arm-mounted plan: only camera-edge may ask an arm to move there.
    "urs/{c}/arm/*/view",
];
const PRESENCE: &[&str] = &["urs/{c}/worker/*/*", "urs/{c}/node/*/*"];
const LIVELINESS_WATCH: &[&str] = &["declare_liveliness_subscriber", "liveliness_query"];
const CONFIG_SERVE: &[&str] = &["put", "declare_queryable", "reply"];

/// camera-edge: publishes manifests and frames (and fails its sessions), follows its sessions'
/// results and outcome and the arms' status, serves a session's state to a (re)starting
/// consensus and damaged frames to workers, asks decisions, errors, arm status and viewpoints.
const CAMERA: &[Template] = &[
    t(
        "publish",
        IN,
        &["put"],
        &[
            "urs/{c}/session/*/manifest",
            "urs/{c}/session/*/frame/*/*/*",
            // The answer it took for each view: the one consensus uses.
            "urs/{c}/session/*/accepted/*/*",
            // A session camera-edge gives up on (its own timeout, a restart mid-session).
            "urs/{c}/session/*/error",
        ],
    ),
    t("follow", IN, &["declare_subscriber"], CAMERA_FOLLOWS),
    t("receive", OUT, &["put"], CAMERA_FOLLOWS),
    t(
        "serve-state",
        IN,
        &["declare_queryable"],
        &["urs/{c}/session/*/**"],
    ),
    t("state-queries", OUT, &["query"], &["urs/{c}/session/*/**"]),
    t(
        "state-replies",
        IN,
        &["reply"],
        &[
            "urs/{c}/session/*/manifest",
            "urs/{c}/session/*/features/*/*/*",
            "urs/{c}/session/*/rejected/*/*/*",
            "urs/{c}/session/*/accepted/*/*",
            "urs/{c}/session/*/frame/*/*/*",
        ],
    ),
    t("presence-watch", IN, LIVELINESS_WATCH, PRESENCE),
    t("presence-receive", OUT, &["liveliness_token"], PRESENCE),
    t(
        "config",
        IN,
        CONFIG_SERVE,
        &["urs/{c}/config/camera-edge/*"],
    ),
    t(
        "config-queries",
        OUT,
        &["query"],
        &["urs/{c}/config/camera-edge/*"],
    ),
    t("ask", IN, &["query"], CAMERA_ASKS),
    t("ask-replies", OUT, &["reply"], CAMERA_ASKS),
];

const OWN_FRAMES: &[&str] = &["urs/{c}/session/*/frame/{id}/*/*"];

/// An inference worker: takes the frames addressed to it and hears the cell's manifests (asks
/// camera-edge for one it missed), asks camera-edge again for a frame that arrived damaged,
/// publishes features and rejections under its own name, announces itself with its token.
const WORKER: &[Template] = &[
    t("frames", IN, &["declare_subscriber"], OWN_FRAMES),
    t("frames-receive", OUT, &["put"], OWN_FRAMES),
    // The manifests rank its frames: a known session's first, views no manifest has never.
    t(
        "manifests",
        IN,
        &["declare_subscriber"],
        &["urs/{c}/session/*/manifest"],
    ),
    t(
        "manifests-receive",
        OUT,
        &["put"],
        &["urs/{c}/session/*/manifest"],
    ),
    // A manifest it missed (it started, or its link came back, after the manifest went out).
    t(
        "manifest-lookups",
        IN,
        &["query"],
        &["urs/{c}/session/*/manifest"],
    ),
    t(
        "manifest-lookup-replies",
        OUT,
        &["reply"],
        &["urs/{c}/session/*/manifest"],
    ),
    t("refetch", IN, &["query"], OWN_FRAMES),
    t("refetch-replies", OUT, &["reply"], OWN_FRAMES),
    t(
        "publish",
        IN,
        &["put"],
        &[
            "urs/{c}/session/*/features/{id}/*/*",
            "urs/{c}/session/*/rejected/{id}/*/*",
        ],
    ),
    t(
        "presence",
        IN,
        &["liveliness_token"],
        &["urs/{c}/worker/{id}/{capacity}"],
    ),
    t(
        "config",
        IN,
        CONFIG_SERVE,
        &["urs/{c}/config/inference-worker/{id}"],
    ),
    t(
        "config-queries",
        OUT,
        &["query"],
        &["urs/{c}/config/inference-worker/*"],
    ),
];

const CONSENSUS_INPUTS: &[&str] = &[
    "urs/{c}/session/*/manifest",
    "urs/{c}/session/*/features/*/*/*",
    "urs/{c}/session/*/accepted/*/*",
    "urs/{c}/bins/**",
    // The arms' progress: what they did not place leaves the bin memory.
    "urs/{c}/arm/*/status",
];

/// Consensus: the only role that decides; reads manifests, features and acceptances, live or from
/// camera-edge's session state, and the arms' status; serves the sessions it decided.
const CONSENSUS: &[Template] = &[
    t("inputs", IN, &["declare_subscriber"], CONSENSUS_INPUTS),
    t("inputs-receive", OUT, &["put", "reply"], CONSENSUS_INPUTS),
    t("recover", IN, &["query"], &["urs/{c}/session/*/**"]),
    t(
        "publish",
        IN,
        &["put"],
        &["urs/{c}/session/*/decision", "urs/{c}/session/*/error"],
    ),
    t(
        "presence",
        IN,
        &["liveliness_token"],
        &["urs/{c}/node/consensus/{id}"],
    ),
    t("config", IN, CONFIG_SERVE, &["urs/{c}/config/consensus/*"]),
    t(
        "config-queries",
        OUT,
        &["query"],
        &["urs/{c}/config/consensus/*"],
    ),
    t(
        "serve-decided",
        IN,
        &["declare_queryable", "reply"],
        &["urs/{c}/session/*/**"],
    ),
    t(
        "decided-queries",
        OUT,
        &["query"],
        &["urs/{c}/session/*/**"],
    ),
    t(
        "bin-memory",
        IN,
        &["put", "declare_queryable", "reply"],
        &["urs/{c}/bins/memory"],
    ),
    t(
        "bin-memory-queries",
        OUT,
        &["query"],
        &["urs/{c}/bins/memory"],
    ),
];

const ARM_INPUTS: &[&str] = &[
    "urs/{c}/session/*/manifest",
    "urs/{c}/session/*/decision",
    "urs/{c}/session/*/error",
    "urs/{c}/arm/{id}/estop",
    "urs/{c}/bins/**",
];

/// An arm-bridge: the only role that commands its arm and reports its status; reads manifests,
/// decisions and its emergency stop; reports a refused decision as a session error; serves its
/// arm's status and viewpoint requests.
const ARM: &[Template] = &[
    t("inputs", IN, &["declare_subscriber"], ARM_INPUTS),
    t("inputs-receive", OUT, &["put"], ARM_INPUTS),
    t(
        "publish",
        IN,
        &["put"],
        &[
            "urs/{c}/arm/{id}/command",
            "urs/{c}/arm/{id}/status",
            "urs/{c}/session/*/error",
        ],
    ),
    t(
        "presence",
        IN,
        &["liveliness_token"],
        &["urs/{c}/node/arm-bridge/{id}"],
    ),
    t(
        "config",
        IN,
        CONFIG_SERVE,
        &["urs/{c}/config/arm-bridge/{id}"],
    ),
    t(
        "config-queries",
        OUT,
        &["query"],
        &["urs/{c}/config/arm-bridge/*"],
    ),
    t("recover", IN, &["query"], &["urs/{c}/session/*/**"]),
    t(
        "recover-replies",
        OUT,
        &["reply"],
        &[
            "urs/{c}/session/*/manifest",
            "urs/{c}/session/*/decision",
            "urs/{c}/session/*/error",
        ],
    ),
    t(
        "serve",
        IN,
        &["declare_queryable", "reply"],
        &["urs/{c}/arm/{id}/status", "urs/{c}/arm/{id}/view"],
    ),
    t(
        "serve-queries",
        OUT,
        &["query"],
        &["urs/{c}/arm/*/status", "urs/{c}/arm/*/view"],
    ),
];

const READ_ALL: &[&str] = &["urs/{c}/**"];
const READ: [Template; 2] = [
    t(
        "read",
        IN,
        &[
            "declare_subscriber",
            "declare_liveliness_subscriber",
            "liveliness_query",
        ],
        READ_ALL,
    ),
    t("read-receive", OUT, &["put", "liveliness_token"], READ_ALL),
];

/// A recorder: reads everything of its cell, asks every node's configuration.
const RECORDER: &[Template] = &[
    READ[0],
    READ[1],
    t(
        "presence",
        IN,
        &["liveliness_token"],
        &["urs/{c}/node/recorder/{id}"],
    ),
    t("config", IN, CONFIG_SERVE, &["urs/{c}/config/recorder/*"]),
    t(
        "config-queries",
        OUT,
        &["query"],
        &["urs/{c}/config/recorder/*"],
    ),
    t("config-recover", IN, &["query"], &["urs/{c}/config/*/*"]),
    t("config-replies", OUT, &["reply"], &["urs/{c}/config/*/*"]),
];

/// An operator: reads everything of its cell, sends emergency stops and says when a bin was
/// emptied (`urs/<c>/bins/empty/**`, nothing else under `bins/`).
const OPERATOR: &[Template] = &[
    READ[0],
    READ[1],
    t("estop", IN, &["put"], &["urs/{c}/arm/*/estop"]),
    t("bins-emptied", IN, &["put"], &["urs/{c}/bins/empty/**"]),
    BIN_MEMORY_QUERY[0],
    BIN_MEMORY_QUERY[1],
];

/// Asking consensus what each bin holds (`urs bins`).
const BIN_MEMORY_QUERY: [Template; 2] = [
    t("bin-memory-query", IN, &["query"], &["urs/{c}/bins/memory"]),
    t(
        "bin-memory-replies",
        OUT,
        &["reply"],
        &["urs/{c}/bins/memory"],
    ),
];

/// An observer (`urs watch`, `urs bins`): reads everything of its cell.
const OBSERVER: &[Template] = &[
    READ[0],
    READ[1],
    BIN_MEMORY_QUERY[0],
    BIN_MEMORY_QUERY[1],
    t(
        "presence",
        IN,
        &["liveliness_token"],
        &["urs/{c}/node/observer/*"],
    ),
];

fn templates(role: Role) -> &'static [Template] {
    match role {
        Role::Camera => CAMERA,
        Role::Worker => WORKER,
        Role::Consensus => CONSENSUS,
        Role::Arm => ARM,
        Role::Recorder => RECORDER,
        Role::Operator => OPERATOR,
        Role::Observer => OBSERVER,
        // The router's own session is local: the ACL filters its links only.
        Role::Router => &[],
    }
}

/// A template's keys for `cell` and `id`; a key with `{capacity}` stands for one key per
/// capacity a worker may announce (1 to [`urs_protocol::limits::MAX_WORKER_CAPACITY`]): the
/// certificate can then declare that many token keys and no more, where `*` would let it declare
/// any number, each one more entry in every new node's token history.
fn fill(template: &Template, cell: &str, id: Option<&str>) -> Vec<String> {
    template
        .keys
        .iter()
        .flat_map(|k| {
            let k = k.replace("{c}", cell);
            let k = match id {
                Some(id) => k.replace("{id}", id),
                None => k,
            };
            if k.contains("{capacity}") {
                (1..=urs_protocol::limits::MAX_WORKER_CAPACITY)
                    .map(|n| k.replace("{capacity}", &n.to_string()))
                    .collect()
            } else {
                vec![k]
            }
        })
        .collect()
}

fn per_identity(template: &Template) -> bool {
    template.keys.iter().any(|k| k.contains("{id}"))
}

/// The ACL of every cell of `site`: per cell and role one subject (every certificate of the
/// role) with the role's rules; per worker and arm one more subject with the rules that name
/// its own keys.
pub fn access_control(site: &Site) -> Result<AccessControl, PkiError> {
    site.check()?;
    let mut acl = AccessControl {
        enabled: true,
        default_permission: "deny",
        rules: Vec::new(),
        subjects: Vec::new(),
        policies: Vec::new(),
    };
    for cell in &site.cells {
        let c = cell.id.as_str();
        for role in Role::ALL {
            let members = cell.members(role);
            if members.is_empty() {
                continue;
            }
            let prefix = format!("{c}.{role}");
            let mut rule = |id: String, tpl: &Template, ident: Option<&str>| {
                acl.rules.push(Rule {
                    id: id.clone(),
                    permission: "allow",
                    flows: tpl.flows.to_vec(),
                    messages: tpl.messages.to_vec(),
                    key_exprs: fill(tpl, c, ident),
                });
                id
            };
            let shared: Vec<String> = templates(role)
                .iter()
                .filter(|tpl| !per_identity(tpl))
                .map(|tpl| rule(format!("{prefix}.{}", tpl.what), tpl, None))
                .collect();
            let mut own = Vec::new();
            for m in members {
                let rules: Vec<String> = templates(role)
                    .iter()
                    .filter(|tpl| per_identity(tpl))
                    .map(|tpl| {
                        rule(
                            format!("{prefix}.{}.{}", m.id(), tpl.what),
                            tpl,
                            Some(m.id()),
                        )
                    })
                    .collect();
                if !rules.is_empty() {
                    own.push((m.id().to_string(), rules));
                }
            }
            let cns = members
                .iter()
                .map(|m| common_name(c, role, m.id()))
                .collect::<Result<Vec<_>, _>>()?;
            acl.subjects.push(Subject {
                id: prefix.clone(),
                cert_common_names: cns,
            });
            acl.policies.push(Policy {
                id: prefix.clone(),
                subjects: vec![prefix.clone()],
                rules: shared,
            });
            for (id, rules) in own {
                let sid = format!("{prefix}.{id}");
                acl.subjects.push(Subject {
                    id: sid.clone(),
                    cert_common_names: vec![common_name(c, role, &id)?],
                });
                acl.policies.push(Policy {
                    id: sid.clone(),
                    subjects: vec![sid],
                    rules,
                });
            }
        }
    }
    Ok(acl)
}

/// Where the router's files are, and where it listens.
#[derive(Debug, Clone)]
pub struct RouterFiles {
    /// The folder with `ca.pem` and the router's certificate and key (`/etc/urs/pki`).
    pub pki_dir: String,
    /// The listen endpoint (`quic/0.0.0.0:<port>`, or `tls/...`: the site's [`crate::Link`]).
    pub listen: String,
}

impl RouterFiles {
    /// What the shipped `deploy/zenoh/router-tls.json5` uses: `/etc/urs/pki`, every address.
    pub fn deployed(site: &Site) -> Self {
        Self {
            pki_dir: "/etc/urs/pki".into(),
            listen: site.router.link.endpoint("0.0.0.0", site.router.port),
        }
    }
}

/// The common name of the site's router's certificate: `<first cell>.router.<id>`.
pub fn router_common_name(site: &Site) -> Result<String, PkiError> {
    let first = site
        .cells
        .first()
        .ok_or_else(|| PkiError::Invalid("no cells".into()))?;
    common_name(&first.id, Role::Router, &site.router.id)
}

fn json(v: &impl Serialize) -> String {
    // Serialising these plain structs cannot fail; an empty string would fail the parse loudly.
    serde_json::to_string(v).unwrap_or_default()
}

/// The router's whole configuration (JSON5): TLS with mutual authentication and the ACL of
/// [`access_control`]. `source` names the description in the header comment.
pub fn router_config(site: &Site, files: &RouterFiles, source: &str) -> Result<String, PkiError> {
    let acl = access_control(site)?;
    let cn = router_common_name(site)?;
    let dir = files.pki_dir.trim_end_matches('/');
    let mut s = String::new();
    let cells: Vec<&str> = site.cells.iter().map(|c| c.id.as_str()).collect();
    let _ = writeln!(
        s,
        "// GENERATED by `urs pki acl --cell-file {source}`: edit the description and regenerate, not this file."
    );
    let _ = write!(
        s,
        "// The Zenoh router of cells {cells:?}: TLS 1.3 only (over QUIC by default, or over TCP: the
// site's `link`), with mutual authentication (every node shows a certificate of the site's CA,
// the router its own), and an access-control list, default deny, that
// knows each node by its certificate's common name <cell>.<role>.<id> and gives it only its own
// cell's keys (docs/security.md). Every urs node connects to it as a client (client-tls.json5):
// clients talk only to the router, so everything they send or receive passes this ACL.
// Run it with `urs node router --zenoh-config router-tls.json5` or `zenohd -c router-tls.json5`.
{{
  mode: \"router\",
  // Secured links only: a plain tcp/ or udp/ endpoint would let any host in without a
  // certificate. quic/ is the default (zenoh-link-tls 1.10.2 has a data race under load:
  // docs/security.md); both read the tls section below.
  listen: {{ endpoints: [{listen}] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    link: {{
      // Detect a silent host within 3 s (Zenoh's default lease is 10 s).
      tx: {{ lease: 3000, keep_alive: 4 }},
      tls: {{
        root_ca_certificate: {ca},
        listen_certificate: {cert},
        listen_private_key: {key},
        // Clients must present a certificate signed by root_ca_certificate (TLS 1.3).
        enable_mtls: true,
        // A node whose certificate expires is disconnected then, not at its next reconnection.
        close_link_on_expiration: true,
      }},
    }},
  }},
  // Samples carry their sender's time (recordings keep it as publish time).
  timestamping: {{ enabled: {{ router: true, peer: true, client: true }} }},
  // Ingress: what a node sends or declares; egress: what the router forwards to it.
  access_control: {{
    enabled: true,
    default_permission: \"deny\",
    rules: [
",
        listen = json(&files.listen),
        ca = json(&format!("{dir}/ca.pem")),
        cert = json(&format!("{dir}/{cn}.pem")),
        key = json(&format!("{dir}/{cn}-key.pem")),
    );
    for r in &acl.rules {
        let _ = writeln!(s, "      {},", json(r));
    }
    s.push_str("    ],\n    subjects: [\n");
    for x in &acl.subjects {
        let _ = writeln!(s, "      {},", json(x));
    }
    s.push_str("    ],\n    policies: [\n");
    for p in &acl.policies {
        let _ = writeln!(s, "      {},", json(p));
    }
    s.push_str("    ],\n  },\n}\n");
    Ok(s)
}

/// A node's configuration (JSON5): a Zenoh client that reaches `connect` over TLS and shows the
/// certificate `<pki_dir>/<cn>.pem` (mutual authentication).
pub fn client_config(pki_dir: &str, cn: &str, connect: &str) -> String {
    let dir = pki_dir.trim_end_matches('/');
    format!(
        "// A urs node of a cell behind a TLS router (router-tls.json5; QUIC, or TLS over TCP): a
// Zenoh client that shows the certificate {cn} (mutual authentication; the router's ACL
// knows the node by that name).
// A client, not a peer: it talks only to its router, so everything it sends or receives passes
// the router's access control. Use with `--zenoh-config`; command-line flags override it.
{{
  mode: \"client\",
  // The host here must be one of the subject alternative names of the router's certificate.
  connect: {{ endpoints: [{connect}] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    link: {{
      tx: {{ lease: 3000, keep_alive: 4 }},
      tls: {{
        // The CA that signed the router's certificate (and this node's).
        root_ca_certificate: {ca},
        connect_certificate: {cert},
        connect_private_key: {key},
        enable_mtls: true,
        verify_name_on_connect: true,
      }},
    }},
  }},
  timestamping: {{ enabled: {{ router: true, peer: true, client: true }} }},
}}
",
        connect = json(&connect),
        ca = json(&format!("{dir}/ca.pem")),
        cert = json(&format!("{dir}/{cn}.pem")),
        key = json(&format!("{dir}/{cn}-key.pem")),
    )
}

/// The endpoint nodes of `site` connect to: `quic/<first host>:<port>` (or `tls/...`: the
/// site's [`crate::Link`]).
pub fn router_endpoint(site: &Site) -> String {
    let host = site
        .router
        .hosts
        .first()
        .map_or("localhost", String::as_str);
    site.router.link.endpoint(host, site.router.port)
}

/// Issues into `dir` the router's certificate and one per identity of every cell of `site`
/// (those whose files are not there yet); returns the common names issued.
pub fn issue_site(
    ca: &Ca,
    site: &Site,
    dir: &Path,
    days: u32,
    now: std::time::SystemTime,
) -> Result<Vec<String>, PkiError> {
    site.check()?;
    let mut issued = Vec::new();
    let mut issue = |cell: &str, role: Role, id: &str, sans: &[String]| -> Result<(), PkiError> {
        let cn = common_name(cell, role, id)?;
        if Leaf::cert_path(dir, &cn).exists() {
            return Ok(());
        }
        ca.issue(cell, role, id, sans, days, now)?.write(dir)?;
        issued.push(cn);
        Ok(())
    };
    if let Some(first) = site.cells.first() {
        issue(&first.id, Role::Router, &site.router.id, &site.router.hosts)?;
    }
    for cell in &site.cells {
        for role in Role::ALL {
            for m in cell.members(role) {
                issue(&cell.id, role, m.id(), &[])?;
            }
        }
    }
    Ok(issued)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Link;

    fn site() -> Site {
        Site::parse(
            r#"{ router: { id: "r", hosts: ["10.0.0.1"] }, cells: [
                { id: "a", cameras: ["cam"], workers: ["w1", "w2"], arms: ["arm0"], operators: ["op"] },
                { id: "b", workers: ["w1"] } ] }"#,
            false,
            "t",
        )
        .unwrap()
    }

    #[test]
    fn a_certificate_declares_tokens_on_a_bounded_set_of_keys() {
        let site = Site::parse(
            r#"{ router: { id: "r", hosts: ["10.0.0.1"] }, cells: [
                { id: "a", cameras: ["cam"], workers: ["w1"], consensus: ["main"], arms: ["arm0"],
                  recorders: ["rec0"], operators: ["op"], observers: ["watch"] } ] }"#,
            false,
            "t",
        )
        .unwrap();
        let acl = access_control(&site).unwrap();
        let tokens: Vec<&Rule> = acl
            .rules
            .iter()
            .filter(|r| r.flows == ["ingress"] && r.messages.contains(&"liveliness_token"))
            .collect();
        let ids: Vec<&str> = tokens.iter().map(|r| r.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                "a.worker.w1.presence",
                "a.consensus.main.presence",
                "a.arm.arm0.presence",
                "a.recorder.rec0.presence",
                "a.observer.presence"
            ]
        );
        for r in &tokens {
            let wild = r.key_exprs.iter().any(|k| k.contains('*'));
            assert_eq!(
                wild,
                r.id.contains(".observer."),
                "{}: {:?}",
                r.id,
                r.key_exprs
            );
        }
        let rule = |id: &str| acl.rules.iter().find(|r| r.id == id).unwrap();
        assert_eq!(
            rule("a.consensus.main.presence").key_exprs,
            ["urs/a/node/consensus/main"]
        );
        assert_eq!(rule("a.worker.w1.presence").key_exprs.len(), 64);
    }

    #[test]
    fn every_rule_names_its_cell_and_workers_their_own_frames() {
        let acl = access_control(&site()).unwrap();
        for r in &acl.rules {
            let cell = r.id.split('.').next().unwrap();
            for k in &r.key_exprs {
                assert!(k.starts_with(&format!("urs/{cell}/")), "{} {k}", r.id);
            }
        }
        let rule = |id: &str| acl.rules.iter().find(|r| r.id == id).unwrap();
        assert_eq!(
            rule("a.worker.w2.frames").key_exprs,
            ["urs/a/session/*/frame/w2/*/*"]
        );
        let capacities: Vec<String> = (1..=64).map(|n| format!("urs/b/worker/w1/{n}")).collect();
        assert_eq!(rule("b.worker.w1.presence").key_exprs, capacities);
        assert_eq!(
            rule("a.operator.bins-emptied").key_exprs,
            ["urs/a/bins/empty/**"]
        );
        let subject = |id: &str| acl.subjects.iter().find(|s| s.id == id).unwrap();
        assert_eq!(
            subject("a.worker").cert_common_names,
            ["a.worker.w1", "a.worker.w2"]
        );
        assert_eq!(subject("a.worker.w2").cert_common_names, ["a.worker.w2"]);
        // A worker publishes features and rejections under its own name only, and only a camera
        // says which answer of a view counts.
        assert_eq!(
            rule("a.worker.w2.publish").key_exprs,
            [
                "urs/a/session/*/features/w2/*/*",
                "urs/a/session/*/rejected/w2/*/*"
            ]
        );
        for r in &acl.rules {
            if r.flows == ["ingress"] && r.messages.contains(&"put") {
                let accepted = r.key_exprs.iter().any(|k| k.contains("/accepted/"));
                assert!(!accepted || r.id.contains(".camera."), "{}", r.id);
                let features = r.key_exprs.iter().any(|k| k.contains("/features/"));
                assert!(
                    !features || r.key_exprs.iter().all(|k| !k.contains("/features/*/")),
                    "{}: features under any worker's name",
                    r.id
                );
            }
        }
        // No rule anywhere lets anything but an operator say a bin was emptied, or anything but
        // consensus publish the bin memory, or anything but a camera ask a viewpoint.
        for r in &acl.rules {
            if r.flows == ["ingress"] && r.messages.contains(&"put") {
                let emptied = r.key_exprs.iter().any(|k| k.contains("/bins/empty"));
                assert!(!emptied || r.id.contains(".operator."), "{}", r.id);
                let memory = r.key_exprs.iter().any(|k| k.contains("/bins/m"));
                assert!(!memory || r.id.contains(".consensus."), "{}", r.id);
                let other = r.key_exprs.iter().any(|k| {
                    k.contains("/bins/")
                        && !k.contains("/bins/empty")
                        && !k.ends_with("/bins/memory")
                });
                assert!(!other, "{}", r.id);
            }
            if r.flows == ["ingress"] && r.messages.contains(&"query") {
                let view = r.key_exprs.iter().any(|k| k.ends_with("/view"));
                assert!(!view || r.id.contains(".camera."), "{}", r.id);
            }
        }
        // Every policy's rules and subjects exist.
        for p in &acl.policies {
            for r in &p.rules {
                assert!(acl.rules.iter().any(|x| &x.id == r), "{r}");
            }
            for s in &p.subjects {
                assert!(acl.subjects.iter().any(|x| &x.id == s), "{s}");
            }
        }
    }

    #[test]
    fn the_router_config_is_json5() {
        let s = site();
        let text = router_config(&s, &RouterFiles::deployed(&s), "t").unwrap();
        let v: serde_json::Value = json5::from_str(&text).unwrap();
        assert_eq!(v["access_control"]["default_permission"], "deny");
        assert_eq!(
            v["transport"]["link"]["tls"]["listen_certificate"],
            "/etc/urs/pki/a.router.r.pem"
        );
        let c = client_config("/etc/urs/pki/", "a.camera.cam", &router_endpoint(&s));
        let v: serde_json::Value = json5::from_str(&c).unwrap();
        assert_eq!(v["connect"]["endpoints"][0], "quic/10.0.0.1:7447");
        assert_eq!(
            v["transport"]["link"]["tls"]["connect_private_key"],
            "/etc/urs/pki/a.camera.cam-key.pem"
        );
    }

    #[test]
    fn a_site_chooses_quic_or_tls_over_tcp() {
        let mut s = site();
        assert_eq!(
            s.router.link,
            Link::Quic,
            "QUIC unless the site says otherwise"
        );
        let listen = |s: &Site| {
            let text = router_config(s, &RouterFiles::deployed(s), "t").unwrap();
            let v: serde_json::Value = json5::from_str(&text).unwrap();
            v["listen"]["endpoints"][0].as_str().unwrap().to_string()
        };
        assert_eq!(listen(&s), "quic/0.0.0.0:7447");
        s.router.link = Link::Tls;
        assert_eq!(listen(&s), "tls/0.0.0.0:7447");
        assert_eq!(router_endpoint(&s), "tls/10.0.0.1:7447");
        let parsed = Site::parse(
            r#"{ router: { id: "r", hosts: ["h"], link: "tls" }, cells: [{ id: "a" }] }"#,
            false,
            "t",
        )
        .unwrap();
        assert_eq!(parsed.router.link, Link::Tls);
        assert!(Site::parse(
            r#"{ router: { id: "r", hosts: ["h"], link: "udp" }, cells: [{ id: "a" }] }"#,
            false,
            "t",
        )
        .is_err());
    }
}
