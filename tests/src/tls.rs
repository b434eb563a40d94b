//! A TLS router with the generated ACL, for tests that attack a cell as the holder of one
//! legitimate certificate: the site's PKI in a temporary folder, made by `urs_pki` (what
//! `urs pki` runs), and a real `urs node router` process with the router configuration
//! `urs_pki::acl::router_config` generates (what `deploy/zenoh/router-tls.json5` is).
//!
//! ```ignore
//! use urs_pki::Role;
//! use urs_tests::tls::{standard_site, TlsRouter};
//!
//! let site = standard_site(&["sec", "sec2"]);       // or your own urs_pki::Site
//! let tls = TlsRouter::start("forgery", site);      // PKI + ACL + router on a free port
//! // A node process: `urs node camera-edge --zenoh-config <sec.camera.cam0 client config>
//! //   --connect quic/127.0.0.1:<port> --cell sec <extra>`, stderr in <dir>/camera.log, stdout
//! //   in camera.out (`spawn_piped` with `node_args` to read it from `take("camera")`).
//! tls.spawn_node("camera", "camera-edge", "sec", Role::Camera, "cam0", &["--session", "s1"]);
//! // A session of this process as a sec worker (retries until the router answers).
//! let attacker = tls.client("sec", Role::Worker, "worker-1").await;
//! // Or just the pieces: a BusConfig, a client config path, the endpoint.
//! let bus = tls.bus("sec2", Role::Consensus, "consensus");
//! ```
//!
//! - [`standard_site`]: cells with one identity per role and two workers, ids as the nodes'
//!   defaults or the tests' usual flags: camera `cam0`, workers `worker-1` and `worker-2`
//!   (`--id`), consensus `consensus`, arm `arm0` (`--arm`), recorder `rec0`, operator `op0`,
//!   observer `obs0`. The ACL binds a worker's frames and token to its id and an arm-bridge's
//!   keys to its arm, so start those nodes with the same `--id` / `--arm`.
//! - [`TlsRouter::start`] writes `ca.pem`, every certificate of the site (`<cell>.<role>.<id>.pem`
//!   and `-key.pem`), `router.json5`, and starts the router (stderr in `router.log`, with the
//!   ACL's "did not match any configured ACL subject" lines). The folder is removed when the
//!   value drops after a passing test, kept (and its path and the logs' tails printed) after a
//!   failing one. Processes started with [`TlsRouter::spawn`] are killed on drop.
//! - Identities: [`TlsRouter::config`] (a client JSON5 file for one identity of the site),
//!   [`TlsRouter::config_for_cn`] (any common name, issued on demand by the site's CA, e.g. an
//!   `intruder` that no ACL subject knows), [`TlsRouter::rogue_config`] (a certificate with a
//!   legitimate name signed by a CA nobody trusts), [`TlsRouter::nocert_config`] (TLS without a
//!   client certificate). [`TlsRouter::bus`] / [`TlsRouter::bus_for`] wrap a config in a
//!   `urs_bus::BusConfig`; [`TlsRouter::client`] / [`TlsRouter::client_for`] open the session.
//! - Several cells share the router: every cell of the site is in its ACL, and a certificate of
//!   one cell matches no rule of another (docs/security.md).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, SystemTime};

use urs_bus::zenoh::Session;
use urs_bus::BusConfig;
use urs_pki::acl::{self, RouterFiles};
use urs_pki::{common_name, Ca, CellSpec, Leaf, Link, Member, Role, RouterSpec, Site};

use crate::{urs_bin, Proc};

/// How long the test certificates are valid.
const DAYS: u32 = 2;

/// `cells`, each with the ids of [the module doc](self), on a router reachable as `127.0.0.1`
/// and `localhost`.
pub fn standard_site(cells: &[&str]) -> Site {
    let ids = |v: &[&str]| v.iter().map(|s| Member::Id(s.to_string())).collect();
    Site {
        router: RouterSpec {
            id: "router".into(),
            hosts: vec!["127.0.0.1".into(), "localhost".into()],
            port: 7447,
            link: test_link(),
        },
        cells: cells
            .iter()
            .map(|c| CellSpec {
                id: c.to_string(),
                cameras: ids(&["cam0"]),
                workers: ids(&["worker-1", "worker-2"]),
                consensus: ids(&["consensus"]),
                arms: ids(&["arm0"]),
                recorders: ids(&["rec0"]),
                operators: ids(&["op0"]),
                observers: ids(&["obs0"]),
            })
            .collect(),
    }
}

/// A TLS router with the site's ACL, its PKI and the processes of a test.
pub struct TlsRouter {
    /// The folder of certificates, configurations and logs.
    pub dir: PathBuf,
    /// The site: its cells and identities.
    pub site: Site,
    /// The router's loopback port.
    pub port: u16,
    ca: Ca,
    procs: Mutex<Vec<(String, Proc)>>,
    /// The sessions [`TlsRouter::client_for`] opened, closed on drop while the router still
    /// runs: a QUIC client that closes after its router is gone waits for its idle timeout.
    clients: Mutex<Vec<Session>>,
}

impl Drop for TlsRouter {
    fn drop(&mut self) {
        let clients = self.take_clients();
        if let Ok(rt) = tokio::runtime::Handle::try_current() {
            if !clients.is_empty()
                && rt.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread
            {
                tokio::task::block_in_place(|| rt.block_on(close_all(clients)));
            }
        }
        let names: Vec<String> = self
            .procs
            .lock()
            .map(|p| p.iter().map(|(n, _)| n.clone()).collect())
            .unwrap_or_default();
        if let Ok(mut p) = self.procs.lock() {
            p.clear();
        }
        if std::thread::panicking() {
            eprintln!(
                "certificates, configurations and logs kept in {}",
                self.dir.display()
            );
            for name in names {
                let text = self.log(&name);
                let lines: Vec<&str> = text.lines().collect();
                let tail = lines[lines.len().saturating_sub(30)..].join("\n");
                eprintln!("--- {name}.log\n{tail}");
            }
        } else {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

impl TlsRouter {
    /// Makes the PKI of `site` in a fresh temporary folder named after `tag`, the router's
    /// configuration (the generated ACL, listening on a free loopback port), and starts the
    /// router. Clients retry until it answers.
    pub fn start(tag: &str, site: Site) -> Self {
        let dir = std::env::temp_dir().join(format!("urs-tls-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("a temporary folder");
        let now = SystemTime::now();
        let first = site.cells.first().map_or("cell", |c| c.id.as_str());
        let ca = Ca::generate(first, DAYS, now).expect("a CA");
        ca.write(&dir).expect("the CA is saved");
        acl::issue_site(&ca, &site, &dir, DAYS, now).expect("the site's certificates");
        let port = urs_bus::free_loopback_port().expect("a free loopback port");
        let files = RouterFiles {
            pki_dir: dir.display().to_string(),
            listen: site.router.link.endpoint("127.0.0.1", port),
        };
        let config =
            acl::router_config(&site, &files, "urs_tests::tls").expect("the router config");
        let config_path = dir.join("router.json5");
        std::fs::write(&config_path, config).expect("the router config is written");
        let router = Self {
            dir,
            site,
            port,
            ca,
            procs: Mutex::new(Vec::new()),
            clients: Mutex::new(Vec::new()),
        };
        let mut args = vec![
            "node".into(),
            "router".into(),
            "--zenoh-config".into(),
            config_path.display().to_string(),
        ];
        args.extend(lease_args());
        router.spawn("router", &args);
        router
    }

    /// `quic/127.0.0.1:<port>` (or `tls/...`: [`test_link`]).
    pub fn endpoint(&self) -> String {
        self.site.router.link.endpoint("127.0.0.1", self.port)
    }

    /// The text of `<dir>/<name>.log` (empty if absent).
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }

    /// The router's log.
    pub fn router_log(&self) -> String {
        self.log("router")
    }

    /// The client configuration of `id` in `role` of `cell` (which must be in the site; panics
    /// otherwise): written once as `<dir>/client-<cn>.json5`.
    pub fn config(&self, cell: &str, role: Role, id: &str) -> PathBuf {
        let known = self
            .site
            .cell(cell)
            .is_some_and(|c| c.members(role).iter().any(|m| m.id() == id));
        assert!(known, "{cell}/{role}/{id} is not in the test's site");
        let cn = common_name(cell, role, id).expect("a valid common name");
        self.config_for_cn(&cn)
    }

    /// The client configuration of a certificate with common name `cn` signed by the site's CA,
    /// issued now if the folder lacks it (any name: `intruder`, `sec.worker.unknown`, ...).
    pub fn config_for_cn(&self, cn: &str) -> PathBuf {
        if !Leaf::cert_path(&self.dir, cn).exists() {
            self.ca
                .issue_cn(cn, &[], DAYS, SystemTime::now())
                .and_then(|leaf| leaf.write(&self.dir))
                .expect("a leaf certificate");
        }
        self.write_client(cn, &format!("client-{cn}.json5"), true)
    }

    /// A client configuration with the certificate `<cn>` of a CA the router does not trust, but
    /// whose name is the real CA's (the common name may be a legitimate one too).
    pub fn rogue_config(&self, cn: &str) -> PathBuf {
        let rogue_dir = self.dir.join("rogue");
        if !Leaf::cert_path(&rogue_dir, cn).exists() {
            // The same name as the real CA (a signature check, not a name lookup, refuses it).
            let first = self.site.cells.first().map_or("cell", |c| c.id.as_str());
            let rogue = Ca::generate(first, DAYS, SystemTime::now()).expect("a rogue CA");
            rogue
                .issue_cn(cn, &[], DAYS, SystemTime::now())
                .and_then(|leaf| leaf.write(&rogue_dir))
                .expect("a rogue leaf");
            // The rogue node trusts the real CA (it can verify the router), shows the rogue leaf.
            for ext in [".pem", "-key.pem"] {
                let name = format!("rogue-{cn}{ext}");
                std::fs::copy(rogue_dir.join(format!("{cn}{ext}")), self.dir.join(name))
                    .expect("copy the rogue leaf");
            }
        }
        self.write_client(
            &format!("rogue-{cn}"),
            &format!("client-rogue-{cn}.json5"),
            true,
        )
    }

    /// A client configuration that speaks TLS (and checks the router) but shows no certificate.
    pub fn nocert_config(&self) -> PathBuf {
        self.write_client("absent", "client-nocert.json5", false)
    }

    fn write_client(&self, cn: &str, file: &str, mtls: bool) -> PathBuf {
        let mut text = acl::client_config(&self.dir.display().to_string(), cn, &self.endpoint());
        if !mtls {
            text = text.replace("enable_mtls: true", "enable_mtls: false");
        }
        let path = self.dir.join(file);
        std::fs::write(&path, text).expect("a client config is written");
        path
    }

    /// A [`BusConfig`] for `id` in `role` of `cell`, connecting to this router, retrying until it
    /// answers.
    pub fn bus(&self, cell: &str, role: Role, id: &str) -> BusConfig {
        self.bus_for(self.config(cell, role, id))
    }

    /// A [`BusConfig`] with any client configuration (`config_for_cn`, `rogue_config`, ...).
    pub fn bus_for(&self, config: PathBuf) -> BusConfig {
        let defaults = BusConfig::default();
        BusConfig {
            config_file: Some(config),
            connect: vec![self.endpoint()],
            connect_timeout_ms: -1,
            lease_ms: test_lease_ms().unwrap_or(defaults.lease_ms),
            ..defaults
        }
    }

    /// A Zenoh session of this process as `id` in `role` of `cell`; panics after 60 s.
    pub async fn client(&self, cell: &str, role: Role, id: &str) -> Session {
        self.client_for(self.bus(cell, role, id)).await
    }

    /// A Zenoh session with `bus`; panics if it does not open within 60 s.
    pub async fn client_for(&self, bus: BusConfig) -> Session {
        let session = tokio::time::timeout(Duration::from_secs(60), urs_bus::open(&bus))
            .await
            .expect("opening a session took more than 60 s")
            .unwrap_or_else(|e| panic!("a client session opens: {e}"));
        if let Ok(mut clients) = self.clients.lock() {
            clients.push(session.clone());
        }
        session
    }

    /// Closes the sessions [`TlsRouter::client_for`] opened (also done on drop): a test that
    /// stops the router itself calls it first.
    pub async fn close_clients(&self) {
        close_all(self.take_clients()).await;
    }

    /// The sessions opened so far, forgotten here.
    fn take_clients(&self) -> Vec<Session> {
        self.clients
            .lock()
            .map(|mut c| std::mem::take(&mut *c))
            .unwrap_or_default()
    }

    /// `node <kind> --zenoh-config <id's config> --connect <router> --cell <cell>` and `extra`:
    /// the arguments of `urs` for a node of the site (and `--lease-ms <URS_TEST_LEASE_MS>` when
    /// that is set, to try another link lease).
    pub fn node_args(
        &self,
        kind: &str,
        cell: &str,
        role: Role,
        id: &str,
        extra: &[&str],
    ) -> Vec<String> {
        let mut args = vec![
            "node".to_string(),
            kind.to_string(),
            "--zenoh-config".into(),
            self.config(cell, role, id).display().to_string(),
            "--connect".into(),
            self.endpoint(),
            "--cell".into(),
            cell.to_string(),
        ];
        args.extend(lease_args());
        args.extend(extra.iter().map(|s| s.to_string()));
        args
    }

    /// Starts `urs node <kind>` for `id` in `role` of `cell` (see [`TlsRouter::node_args`]) as
    /// process `name` (stderr in `<dir>/<name>.log`, stdout in `<dir>/<name>.out`).
    pub fn spawn_node(
        &self,
        name: &str,
        kind: &str,
        cell: &str,
        role: Role,
        id: &str,
        extra: &[&str],
    ) {
        let args = self.node_args(kind, cell, role, id, extra);
        self.spawn(name, &args);
    }

    /// Starts `urs <args>` as process `name`: stderr appended to `<dir>/<name>.log` (`RUST_LOG`
    /// `info,zenoh=warn`, or `URS_TEST_NODE_LOG`; the router also logs the ACL's subject matching
    /// and its links' failures, or `URS_TEST_ROUTER_LOG`), stdout to
    /// `<dir>/<name>.out`.
    pub fn spawn(&self, name: &str, args: &[String]) {
        self.spawn_with(name, args, false);
    }

    /// [`TlsRouter::spawn`] with stdout piped (read it from [`TlsRouter::take`]'s child: a
    /// camera-edge's report, a recorder's summary).
    pub fn spawn_piped(&self, name: &str, args: &[String]) {
        self.spawn_with(name, args, true);
    }

    fn spawn_with(&self, name: &str, args: &[String], piped: bool) {
        let open = |ext: &str| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(self.dir.join(format!("{name}.{ext}")))
                .expect("a log file")
        };
        let log = open("log");
        let stdout = if piped {
            Stdio::piped()
        } else {
            Stdio::from(open("out"))
        };
        // The router also logs why a link failed (debug in zenoh: a few lines per link);
        // `URS_TEST_ROUTER_LOG` replaces its filter, `URS_TEST_NODE_LOG` the other processes'.
        let filter = match (
            name,
            std::env::var("URS_TEST_ROUTER_LOG"),
            std::env::var("URS_TEST_NODE_LOG"),
        ) {
            ("router", Ok(f), _) => f,
            ("router", _, _) => concat!(
                "info,zenoh=warn,zenoh::net::routing::interceptor::access_control=info,",
                "zenoh_transport::unicast::universal::link=debug"
            )
            .into(),
            (_, _, Ok(f)) => f,
            _ => "info,zenoh=warn".to_string(),
        };
        // In a Proc at once: killed and reaped when dropped, whatever happens next.
        let proc = Proc::new(
            Command::new(urs_bin())
                .args(args)
                .env("RUST_LOG", &filter)
                .stdin(Stdio::null())
                .stdout(stdout)
                .stderr(log)
                .spawn()
                .unwrap_or_else(|e| panic!("cannot start urs {args:?}: {e}")),
        );
        self.procs
            .lock()
            .expect("the process list")
            .push((name.to_string(), proc));
    }

    /// Takes process `name` out of the router's charge (to wait for it, interrupt it, read its
    /// stdout); panics if there is none.
    pub fn take(&self, name: &str) -> Proc {
        let mut procs = self.procs.lock().expect("the process list");
        let i = procs
            .iter()
            .position(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no process {name}"));
        procs.remove(i).1
    }

    /// The folder (certificates, configurations, logs).
    pub fn path(&self) -> &Path {
        &self.dir
    }
}

/// The secured link of the tests' sites: the product's default (QUIC), or TLS over TCP with
/// `URS_TEST_LINK=tls` (to compare the two: docs/security.md).
pub fn test_link() -> Link {
    match std::env::var("URS_TEST_LINK").as_deref() {
        Ok("tls") => Link::Tls,
        _ => Link::default(),
    }
}

/// Closes `sessions`, each within 2 s.
async fn close_all(sessions: Vec<Session>) {
    for s in sessions {
        let _ = urs_bus::close_within(s, Duration::from_secs(2)).await;
    }
}

/// `URS_TEST_LEASE_MS`: a link lease for the router, the nodes and this process's sessions, in
/// place of the default ([`urs_bus::DEFAULT_LEASE_MS`]), to try another one.
fn test_lease_ms() -> Option<u64> {
    std::env::var("URS_TEST_LEASE_MS").ok()?.parse().ok()
}

/// `--lease-ms <URS_TEST_LEASE_MS>` for a process of the cell, when it is set.
fn lease_args() -> Vec<String> {
    test_lease_ms()
        .map(|lease| vec!["--lease-ms".to_string(), lease.to_string()])
        .unwrap_or_default()
}
