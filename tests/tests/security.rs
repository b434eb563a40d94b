//! Transport security and access control, with real processes: a router (`urs node router`) that
//! runs `deploy/zenoh/router-tls.json5` as shipped (TLS listener, mutual authentication, an ACL by
//! certificate common name, default deny) and nodes that connect with `--zenoh-config` files
//! made from `deploy/zenoh/client-tls.json5`. The certificates are made here (rcgen): a CA, one
//! leaf per role with the role as common name, the router's leaf for 127.0.0.1, and a second CA
//! that nobody trusts.
//!
//! - TLS: a node with a certificate of the cell's CA joins the cell; a node without a
//!   certificate, one whose certificate another CA signed (with a legitimate common name), and
//!   one speaking plain TCP cannot open a session at all.
//! - ACL: a decision (validly encoded, for a session whose manifest the arm-bridge has) sent by
//!   camera, worker, recorder or an unknown common name is dropped by the router and the arm does
//!   not move; the same bytes sent by consensus are executed. Spoofed arm commands, arm status,
//!   session errors and emergency stops from the wrong roles are dropped too; the operator's
//!   emergency stop stops the arm.
//! - The whole cell (camera-edge, a worker, consensus, arm-bridge, a recorder, an observer),
//!   every node with its own certificate under the ACL, sorts the bundled sample; consensus
//!   starts late, so it gets the session from camera-edge's queryable (query and replies pass
//!   the ACL too).
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use urs_bus::zenoh::Session;
use urs_bus::{publish, publish_bytes, BusConfig};
use urs_protocol::{
    decode, ArmState, ArmStatus, Assignment, ClusteringSpec, Decision, EStop, Key, Method,
    ObjectSpec, Pose, SessionManifest,
};
use urs_tests::{model_options, sample_dir, urs_bin, workspace_root, Proc};

/// One router and its processes at a time: the machine has two cores, and the tests measure
/// what gets through, not speed.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Every role of the ACL (the common names of their certificates).
const ROLES: [&str; 7] = [
    "camera",
    "worker",
    "consensus",
    "arm-bridge",
    "recorder",
    "observer",
    "operator",
];

// ---------------------------------------------------------------------------------------------
// Certificates

fn new_ca(name: &str) -> (String, Issuer<'static, KeyPair>) {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let key = KeyPair::generate().unwrap();
    let cert = params.self_signed(&key).unwrap();
    (cert.pem(), Issuer::new(params, key))
}

/// A leaf certificate and its private key (PEM), with `cn` as common name.
fn new_leaf(issuer: &Issuer<'static, KeyPair>, cn: &str, sans: &[&str]) -> (String, String) {
    let sans: Vec<String> = sans.iter().map(|s| s.to_string()).collect();
    let mut params = CertificateParams::new(sans).unwrap();
    params.distinguished_name.push(DnType::CommonName, cn);
    params.use_authority_key_identifier_extension = true;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = vec![
        ExtendedKeyUsagePurpose::ServerAuth,
        ExtendedKeyUsagePurpose::ClientAuth,
    ];
    let key = KeyPair::generate().unwrap();
    let cert = params.signed_by(&key, issuer).unwrap();
    (cert.pem(), key.serialize_pem())
}

/// Writes `ca.pem`, `<role>.pem` and `<role>-key.pem` for every role and the router,
/// `intruder.pem` (the cell's CA, a common name the ACL does not know), and
/// `rogue-arm-bridge.pem` (common name `arm-bridge`, signed by a CA nobody trusts).
fn write_pki(dir: &Path) {
    let (ca_pem, ca) = new_ca("urs test cell CA");
    std::fs::write(dir.join("ca.pem"), ca_pem).unwrap();
    let write = |stem: &str, (cert, key): (String, String)| {
        std::fs::write(dir.join(format!("{stem}.pem")), cert).unwrap();
        std::fs::write(dir.join(format!("{stem}-key.pem")), key).unwrap();
    };
    write(
        "router",
        new_leaf(&ca, "router", &["127.0.0.1", "localhost"]),
    );
    for role in ROLES {
        write(role, new_leaf(&ca, role, &[]));
    }
    write("intruder", new_leaf(&ca, "intruder", &[]));
    let (rogue_ca_pem, rogue) = new_ca("urs test cell CA");
    std::fs::write(dir.join("rogue-ca.pem"), rogue_ca_pem).unwrap();
    write("rogue-arm-bridge", new_leaf(&rogue, "arm-bridge", &[]));
}

// ---------------------------------------------------------------------------------------------
// Configuration files: the shipped ones, with their paths pointing at the test's certificates

fn shipped(name: &str) -> String {
    let path = workspace_root().join("deploy/zenoh").join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// How a client presents itself.
#[derive(Clone, Copy)]
enum Identity<'a> {
    /// `<stem>.pem` and `<stem>-key.pem`, mutual TLS.
    Cert(&'a str),
    /// TLS (the router's certificate checked against the CA) without a client certificate.
    NoCert,
}

/// The router's configuration: `deploy/zenoh/router-tls.json5` with the test's paths.
fn router_config(dir: &Path) -> PathBuf {
    let text = shipped("router-tls.json5").replace("/etc/urs/tls/", &format!("{}/", dir.display()));
    let path = dir.join("router.json5");
    std::fs::write(&path, text).unwrap();
    path
}

/// A node's configuration: `deploy/zenoh/client-tls.json5` with the test's paths.
fn client_config(dir: &Path, id: Identity) -> PathBuf {
    let mut text = shipped("client-tls.json5");
    let name = match id {
        Identity::Cert(stem) => {
            text = text.replace("ROLE", stem);
            stem.to_string()
        }
        Identity::NoCert => {
            assert!(text.contains("enable_mtls: true"));
            text = text
                .replace("enable_mtls: true", "enable_mtls: false")
                .replace("ROLE", "absent");
            "nocert".to_string()
        }
    };
    let text = text.replace("/etc/urs/tls/", &format!("{}/", dir.display()));
    let path = dir.join(format!("client-{name}.json5"));
    std::fs::write(&path, text).unwrap();
    path
}

// ---------------------------------------------------------------------------------------------
// Processes

/// A router on a free loopback port with its certificates and configurations, and the logs of
/// every process: removed after a passing test, kept (and named) after a failing one.
struct Bed {
    dir: PathBuf,
    cell: String,
    port: u16,
    procs: Vec<(String, Proc)>,
}

impl Drop for Bed {
    fn drop(&mut self) {
        self.procs.clear();
        if std::thread::panicking() {
            eprintln!(
                "certificates, configurations and node logs kept in {}",
                self.dir.display()
            );
            for name in [
                "router",
                "arm-bridge",
                "consensus",
                "camera",
                "worker",
                "recorder",
            ] {
                let text = self.log(name);
                if !text.is_empty() {
                    let lines: Vec<&str> = text.lines().collect();
                    let tail = lines[lines.len().saturating_sub(30)..].join("\n");
                    eprintln!("--- {name}.log\n{tail}");
                }
            }
        } else {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

impl Bed {
    /// Makes the certificates and starts the router.
    fn start(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("urs-security-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        write_pki(&dir);
        let port = urs_bus::free_loopback_port().unwrap();
        let mut bed = Self {
            dir,
            cell: format!("sec{tag}"),
            port,
            procs: Vec::new(),
        };
        let config = router_config(&bed.dir);
        let args = [
            "node".to_string(),
            "router".into(),
            "--zenoh-config".into(),
            config.display().to_string(),
            "--listen".into(),
            bed.endpoint(),
        ];
        bed.spawn("router", &args, false);
        bed
    }

    fn endpoint(&self) -> String {
        format!("tls/127.0.0.1:{}", self.port)
    }

    fn config(&self, id: Identity) -> PathBuf {
        client_config(&self.dir, id)
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }

    fn spawn(&mut self, name: &str, args: &[String], stdout: bool) -> &mut Proc {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.dir.join(format!("{name}.log")))
            .unwrap();
        // The router also says which node matched no ACL subject.
        let filter = if name == "router" {
            "info,zenoh=warn,zenoh::net::routing::interceptor::access_control=info"
        } else {
            "info,zenoh=warn"
        };
        let child = Command::new(urs_bin())
            .args(args)
            .env("RUST_LOG", filter)
            .stdin(Stdio::null())
            .stdout(if stdout {
                Stdio::piped()
            } else {
                Stdio::null()
            })
            .stderr(log)
            .spawn()
            .unwrap();
        self.procs.push((name.to_string(), Proc::new(child)));
        &mut self.procs.last_mut().unwrap().1
    }

    /// `urs node <kind>` for this cell, connected as `id` to `endpoint`.
    fn node(&mut self, name: &str, kind: &str, id: Identity, endpoint: &str, extra: &[&str]) {
        let mut args = vec![
            "node".to_string(),
            kind.to_string(),
            "--zenoh-config".into(),
            self.config(id).display().to_string(),
            "--connect".into(),
            endpoint.to_string(),
            "--cell".into(),
            self.cell.clone(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        self.spawn(name, &args, kind == "camera-edge");
    }

    fn take(&mut self, name: &str) -> Proc {
        let i = self.procs.iter().position(|(n, _)| n == name).unwrap();
        self.procs.remove(i).1
    }

    /// A Zenoh session of this process, connected to the router as `id`.
    async fn client(&self, id: Identity<'_>) -> Session {
        self.try_client(id, &self.endpoint(), -1)
            .await
            .unwrap_or_else(|e| panic!("a client session opens: {e}"))
    }

    /// `timeout_ms` -1 retries until the router answers (it may still be starting).
    async fn try_client(
        &self,
        id: Identity<'_>,
        endpoint: &str,
        timeout_ms: i64,
    ) -> Result<Session, urs_bus::BusError> {
        let bus = BusConfig {
            config_file: Some(self.config(id)),
            connect: vec![endpoint.to_string()],
            connect_timeout_ms: timeout_ms,
            ..BusConfig::default()
        };
        tokio::time::timeout(Duration::from_secs(60), urs_bus::open(&bus))
            .await
            .expect("opening a session took more than 60 s")
    }
}

// ---------------------------------------------------------------------------------------------
// What an observer sees

/// A sample's key and payload.
type Sample = (Key, Vec<u8>);

/// Every sample under `urs/<cell>/**` and every presence token, in arrival order.
#[derive(Clone, Default)]
struct Seen {
    samples: Arc<Mutex<Vec<Sample>>>,
    tokens: Arc<Mutex<BTreeSet<String>>>,
}

impl Seen {
    async fn watch(session: &Session, cell: &str) -> Self {
        let seen = Self::default();
        let sub = session
            .declare_subscriber(format!("urs/{cell}/**"))
            .await
            .unwrap();
        let samples = seen.samples.clone();
        tokio::spawn(async move {
            while let Ok(s) = sub.recv_async().await {
                if let Ok(key) = Key::parse(s.key_expr().as_str()) {
                    let bytes = s.payload().to_bytes().to_vec();
                    samples.lock().unwrap().push((key, bytes));
                }
            }
        });
        let tokens_sub = session
            .liveliness()
            .declare_subscriber(format!("urs/{cell}/**"))
            .history(true)
            .await
            .unwrap();
        let tokens = seen.tokens.clone();
        tokio::spawn(async move {
            while let Ok(s) = tokens_sub.recv_async().await {
                if s.kind() == urs_bus::zenoh::sample::SampleKind::Put {
                    tokens.lock().unwrap().insert(s.key_expr().to_string());
                }
            }
        });
        seen
    }

    fn keys(&self) -> Vec<Key> {
        self.samples
            .lock()
            .unwrap()
            .iter()
            .map(|(k, _)| k.clone())
            .collect()
    }

    fn count(&self, f: impl Fn(&Key) -> bool) -> usize {
        self.keys().iter().filter(|k| f(k)).count()
    }

    fn arm_status(&self) -> Vec<ArmStatus> {
        self.samples
            .lock()
            .unwrap()
            .iter()
            .filter(|(k, _)| matches!(k, Key::ArmStatus { .. }))
            .filter_map(|(_, b)| decode::<ArmStatus>(b).ok())
            .collect()
    }

    fn has_token(&self, key: &str) -> bool {
        self.tokens.lock().unwrap().contains(key)
    }

    /// Polls `f` every 20 ms until it holds; panics after `secs` seconds.
    async fn wait(&self, what: &str, secs: u64, f: impl Fn(&Seen) -> bool) {
        let deadline = Instant::now() + Duration::from_secs(secs);
        while !f(self) {
            assert!(
                Instant::now() < deadline,
                "timed out after {secs} s waiting for {what}; seen keys: {:?}",
                self.keys()
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Messages

fn manifest(cell: &str, session: &str) -> SessionManifest {
    let poses = [(0.4, -0.2), (0.5, 0.1), (0.6, -0.3)];
    SessionManifest {
        session: session.into(),
        cell: cell.into(),
        created_ns: 1,
        source: "security test".into(),
        bins: 2,
        seed: 3,
        clustering: ClusteringSpec::default(),
        objects: poses
            .iter()
            .enumerate()
            .map(|(i, &(x, y))| ObjectSpec {
                id: i as u32,
                views: 1,
                pose: Pose {
                    x_m: x,
                    y_m: y,
                    z_m: 0.0,
                    yaw_rad: 0.0,
                },
                label: None,
            })
            .collect(),
    }
}

fn decision(m: &SessionManifest) -> Decision {
    Decision {
        session: m.session.clone(),
        cell: m.cell.clone(),
        method: Method::SingleView,
        clustering: ClusteringSpec::default(),
        bins: m.bins,
        seed: m.seed,
        model_sha256: "00".into(),
        features_used: m.objects.len() as u32,
        assignments: m
            .objects
            .iter()
            .map(|o| Assignment {
                object: o.id,
                bin: o.id % m.bins,
                confidence: 1.0,
            })
            .collect(),
    }
}

// ---------------------------------------------------------------------------------------------
// Tests

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tls_admits_only_nodes_with_a_certificate_of_the_cell_ca() {
    let _serial = SERIAL.lock().await;
    let mut bed = Bed::start("tls");
    let endpoint = bed.endpoint();
    let observer = bed.client(Identity::Cert("observer")).await;
    let seen = Seen::watch(&observer, &bed.cell).await;

    // A node with its certificate joins the cell: its presence token crosses both TLS links
    // (arm-bridge -> router -> this observer).
    bed.node(
        "arm-bridge",
        "arm-bridge",
        Identity::Cert("arm-bridge"),
        &endpoint,
        &["--arm", "arm-ok"],
    );
    let ok_token = format!("urs/{}/node/arm-bridge/arm-ok", bed.cell);
    seen.wait("the certified arm-bridge's presence", 60, |s| {
        s.has_token(&ok_token)
    })
    .await;

    // Nodes that must not get in, each one a real process told to give up after 3 s.
    let plain = format!("tcp/127.0.0.1:{}", bed.port);
    // Each with what the router's TLS layer (rustls) says of it.
    let refused = [
        (
            "arm-nocert",
            Identity::NoCert,
            endpoint.as_str(),
            "peer sent no certificates",
        ),
        (
            "arm-rogue",
            Identity::Cert("rogue-arm-bridge"),
            endpoint.as_str(),
            "invalid peer certificate: BadSignature",
        ),
        (
            "arm-plain",
            Identity::Cert("arm-bridge"),
            plain.as_str(),
            "received corrupt message of type InvalidContentType",
        ),
    ];
    for (name, id, ep, reason) in refused {
        bed.node(
            name,
            "arm-bridge",
            id,
            ep,
            &["--arm", name, "--connect-timeout-ms", "3000"],
        );
        let status = bed.take(name).wait_exit(Duration::from_secs(60));
        let log = bed.log(name);
        assert!(
            status.is_some_and(|s| !s.success()),
            "{name} should have failed to open its session: {status:?}\n{log}"
        );
        assert!(log.contains("cannot open zenoh session"), "{name}: {log}");
        let why = log
            .lines()
            .find(|l| l.contains("cannot open zenoh session"))
            .unwrap_or_default();
        eprintln!("{name}: exited with {status:?}: {why}");
        let router = bed.log("router");
        assert!(
            router.contains(reason),
            "the router did not refuse {name} with \"{reason}\":\n{router}"
        );
        eprintln!("{name}: the router: {reason}");
    }
    // Sessions of this process, same three cases, and a control that differs only in the
    // certificate: it opens with the same endpoint and the same 5 s.
    for (name, id, ep, _) in refused {
        let r = bed.try_client(id, ep, 5000).await;
        assert!(r.is_err(), "{name}: a session opened");
        eprintln!("{name} (in process): {}", r.err().unwrap());
    }
    let control = bed
        .try_client(Identity::Cert("arm-bridge"), &endpoint, 5000)
        .await;
    assert!(control.is_ok(), "control: {:?}", control.err());

    // None of the refused nodes ever showed up in the cell; the certified one still is.
    for (name, _, _, _) in refused {
        let token = format!("urs/{}/node/arm-bridge/{name}", bed.cell);
        assert!(!seen.has_token(&token), "{name} joined the cell");
    }
    let live = observer
        .liveliness()
        .get(format!("urs/{}/node/*/*", bed.cell))
        .await
        .unwrap();
    let mut alive = Vec::new();
    while let Ok(reply) = live.recv_async().await {
        if let Ok(s) = reply.result() {
            alive.push(s.key_expr().to_string());
        }
    }
    assert!(alive.contains(&ok_token), "alive: {alive:?}");
    assert!(
        alive.iter().all(|k| !k.contains("arm-nocert")
            && !k.contains("arm-rogue")
            && !k.contains("arm-plain")),
        "alive: {alive:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn acl_lets_only_consensus_decide_and_only_the_arm_bridge_move_the_arm() {
    let _serial = SERIAL.lock().await;
    let mut bed = Bed::start("acl");
    let cell = bed.cell.clone();
    let endpoint = bed.endpoint();
    let journal = bed.dir.join("arm.journal");
    bed.node(
        "arm-bridge",
        "arm-bridge",
        Identity::Cert("arm-bridge"),
        &endpoint,
        &["--journal", &journal.display().to_string()],
    );
    let observer = bed.client(Identity::Cert("observer")).await;
    let seen = Seen::watch(&observer, &cell).await;
    urs_bus::wait_for_roles(
        &observer,
        &cell,
        &["arm-bridge".to_string()],
        Duration::from_secs(60),
    )
    .await
    .unwrap();

    let camera = bed.client(Identity::Cert("camera")).await;
    let worker = bed.client(Identity::Cert("worker")).await;
    let recorder = bed.client(Identity::Cert("recorder")).await;
    let intruder = bed.client(Identity::Cert("intruder")).await;
    let consensus = bed.client(Identity::Cert("consensus")).await;

    // The camera may publish the manifest: the arm-bridge now knows session `forged`'s objects
    // and would execute a decision for it.
    let m = manifest(&cell, "forged");
    let manifest_key = Key::Manifest {
        cell: cell.clone(),
        session: m.session.clone(),
    };
    publish(&camera, &manifest_key, &m).await.unwrap();
    seen.wait("the camera's manifest", 30, |s| {
        s.count(|k| *k == manifest_key) == 1
    })
    .await;

    // Everyone but consensus tries to decide, and to speak for the arm.
    let d = decision(&m);
    let decision_key = Key::Decision {
        cell: cell.clone(),
        session: m.session.clone(),
    };
    let arm_key = |leaf: &str| format!("urs/{cell}/arm/arm0/{leaf}");
    let estop = EStop {
        arm: "arm0".into(),
        engaged: true,
        reason: "forged".into(),
        sent_ns: 1,
    };
    for (name, s) in [
        ("worker", &worker),
        ("recorder", &recorder),
        ("intruder", &intruder),
        ("camera", &camera),
    ] {
        publish(s, &decision_key, &d).await.unwrap();
        let error_key = format!("urs/{cell}/session/{}/error", m.session);
        let mut keys = vec![arm_key("command"), arm_key("status")];
        // camera-edge may fail a session (its own timeout, a restart mid-session): the ACL lets a
        // camera certificate publish session errors, which receivers still decode and check.
        if name != "camera" {
            keys.push(error_key);
        }
        for key in keys {
            publish_bytes(s, &key, format!("spoofed by {name}").into_bytes())
                .await
                .unwrap();
        }
        let estop_key = Key::EStop {
            cell: cell.clone(),
            arm: "arm0".into(),
        };
        publish(s, &estop_key, &estop).await.unwrap();
    }
    // Markers: what the worker and the camera may publish, sent after their forgeries on the
    // same links. The router forwards a link's messages in order, so once the observer has the
    // markers, anything the router let through before them would have arrived already.
    let marker_features = format!("urs/{cell}/session/marker/features/0/0");
    publish_bytes(&worker, &marker_features, b"marker".to_vec())
        .await
        .unwrap();
    let marker_manifest = Key::Manifest {
        cell: cell.clone(),
        session: "marker".into(),
    };
    publish(&camera, &marker_manifest, &manifest(&cell, "marker"))
        .await
        .unwrap();
    seen.wait("the markers", 30, |s| {
        s.count(|k| *k == marker_manifest) == 1
            && s.count(|k| matches!(k, Key::Features { session, .. } if session == "marker")) == 1
    })
    .await;
    // The arm-bridge would answer a decision within milliseconds (simulated time); give it
    // two seconds to show that nothing reached it.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let forbidden = |k: &Key| {
        matches!(
            k,
            Key::Decision { .. }
                | Key::SessionError { .. }
                | Key::ArmCommand { .. }
                | Key::ArmStatus { .. }
                | Key::EStop { .. }
        )
    };
    assert_eq!(
        seen.count(forbidden),
        0,
        "the router let a forgery through: {:?}",
        seen.keys()
    );
    let journal_text = std::fs::read_to_string(&journal).unwrap_or_default();
    assert!(
        !journal_text.contains("forged"),
        "the arm-bridge accepted a forged decision: {journal_text}"
    );
    eprintln!(
        "forgeries from worker, recorder, intruder and camera: none got through ({} samples seen)",
        seen.keys().len()
    );
    // Every session of this test but the intruder's was known by its certificate.
    let unmatched: Vec<String> = bed
        .log("router")
        .lines()
        .filter(|l| l.contains("did not match any configured ACL subject"))
        .map(String::from)
        .collect();
    assert_eq!(unmatched.len(), 1, "{unmatched:?}");
    assert!(
        unmatched[0].contains(&intruder.zid().to_string()),
        "the intruder is {}: {unmatched:?}",
        intruder.zid()
    );
    eprintln!("router: {}", unmatched[0]);

    // The same decision, byte for byte, from consensus: the arm executes it.
    let sent = Instant::now();
    publish(&consensus, &decision_key, &d).await.unwrap();
    seen.wait("the arm to complete session `forged`", 60, |s| {
        s.arm_status()
            .iter()
            .any(|st| st.session == "forged" && st.state == ArmState::SessionComplete)
    })
    .await;
    eprintln!(
        "consensus's decision: executed, session complete {} ms after it was sent",
        sent.elapsed().as_millis()
    );
    let status = seen.arm_status();
    let done: BTreeSet<u32> = status
        .iter()
        .filter(|st| st.session == "forged" && st.state == ArmState::Done)
        .map(|st| st.object)
        .collect();
    assert_eq!(done, BTreeSet::from([0, 1, 2]), "every object placed");
    assert_eq!(
        seen.count(|k| *k == decision_key),
        1,
        "one decision got through"
    );
    assert_eq!(
        seen.count(|k| matches!(k, Key::ArmCommand { .. })),
        3,
        "one command per object"
    );
    assert_eq!(
        seen.count(|k| matches!(k, Key::EStop { .. } | Key::SessionError { .. })),
        0
    );
    let journal_text = std::fs::read_to_string(&journal).unwrap_or_default();
    assert!(journal_text.contains("forged"), "journal: {journal_text}");

    // The emergency stop the others could not send, from the operator: the arm stops.
    let operator = bed.client(Identity::Cert("operator")).await;
    let estop_key = Key::EStop {
        cell: cell.clone(),
        arm: "arm0".into(),
    };
    let estop = EStop {
        reason: "operator".into(),
        ..estop
    };
    publish(&operator, &estop_key, &estop).await.unwrap();
    seen.wait("the arm's emergency stop", 30, |s| {
        s.arm_status()
            .iter()
            .any(|st| st.state == ArmState::EmergencyStop)
    })
    .await;
    assert_eq!(
        seen.count(|k| *k == estop_key),
        1,
        "only the operator's e-stop"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_whole_cell_under_tls_and_acl_sorts_the_sample() {
    let Some(model) = model_options() else { return };
    let _serial = SERIAL.lock().await;
    let mut bed = Bed::start("cell");
    let cell = bed.cell.clone();
    let endpoint = bed.endpoint();
    let sid = "s1";
    let journal = bed.dir.join("arm.journal").display().to_string();
    let recording = bed.dir.join("cell.mcap");
    bed.node(
        "arm-bridge",
        "arm-bridge",
        Identity::Cert("arm-bridge"),
        &endpoint,
        &["--journal", &journal],
    );
    let dir = model.model_dir.clone().unwrap().display().to_string();
    let lib = model.ort_lib.clone().unwrap().display().to_string();
    bed.node(
        "worker",
        "inference-worker",
        Identity::Cert("worker"),
        &endpoint,
        &[
            "--id",
            "worker-1",
            "--model-dir",
            &dir,
            "--ort-lib",
            &lib,
            "--batch",
            "1",
            "--capacity",
            "2",
        ],
    );
    let record_args = [
        "record".to_string(),
        "--zenoh-config".into(),
        bed.config(Identity::Cert("recorder")).display().to_string(),
        "--connect".into(),
        endpoint.clone(),
        "--cell".into(),
        cell.clone(),
        "--keys".into(),
        format!("urs/{cell}/**"),
        "-o".into(),
        recording.display().to_string(),
    ];
    bed.spawn("recorder", &record_args, true);

    let observer = bed.client(Identity::Cert("observer")).await;
    let seen = Seen::watch(&observer, &cell).await;
    let follow = urs::cell::Observer::start(observer.clone(), &cell, sid, false, 0)
        .await
        .unwrap();

    // camera-edge does not wait for consensus: consensus starts once 30 feature vectors are
    // out, and gets the manifest and the features so far from camera-edge's queryable.
    let started = Instant::now();
    bed.node(
        "camera",
        "camera-edge",
        Identity::Cert("camera"),
        &endpoint,
        &[
            "--session",
            sid,
            "--source",
            &sample_dir().display().to_string(),
            "--require",
            "arm-bridge,observer,recorder",
            "--worker-wait-ms",
            "120000",
        ],
    );
    let features = |s: &Seen| s.count(|k| matches!(k, Key::Features { .. }));
    seen.wait("30 feature vectors", 300, |s| features(s) >= 30)
        .await;
    bed.node(
        "consensus",
        "consensus",
        Identity::Cert("consensus"),
        &endpoint,
        &[],
    );
    // Its startup query and camera-edge's replies pass the ACL (it logs what came back).
    let deadline = Instant::now() + Duration::from_secs(60);
    let recovered = loop {
        let log = bed.log("consensus");
        if let Some(line) = log.lines().find(|l| l.contains("session state recovered")) {
            break line.to_string();
        }
        assert!(
            Instant::now() < deadline,
            "consensus got nothing from camera-edge's queryable in 60 s:\n{log}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    eprintln!("consensus: {}", recovered.trim());
    let outcome = tokio::time::timeout(Duration::from_secs(300), follow.finish())
        .await
        .expect("the session did not complete in 300 s")
        .unwrap();
    let elapsed = started.elapsed();
    assert!(outcome.error.is_none(), "{:?}", outcome.error);
    let (_, d) = outcome.decision.clone().expect("a decision");
    assert_eq!(d.assignments.len(), 28);
    assert_eq!(outcome.done.len(), 28, "every object placed");
    let views: BTreeSet<(u32, u32)> = seen
        .keys()
        .iter()
        .filter_map(|k| match k {
            Key::Features { object, view, .. } => Some((*object, *view)),
            _ => None,
        })
        .collect();
    assert_eq!(views.len(), 112, "every view featured");

    // camera-edge's report, then the recorder (stopped as by Ctrl-C) and what it wrote.
    let mut cam = bed.take("camera");
    let mut out = String::new();
    if let Some(mut stdout) = cam.child.stdout.take() {
        stdout.read_to_string(&mut out).unwrap();
    }
    let status = cam.wait_exit(Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| s.success()),
        "camera-edge: {status:?}"
    );
    let report: serde_json::Value =
        serde_json::from_str(out.lines().last().unwrap_or_default()).unwrap();
    assert_eq!(report["decided"], true, "{report}");
    let mut rec = bed.take("recorder");
    let rec_out = rec.child.stdout.take().unwrap();
    let status = rec.interrupt(Duration::from_secs(60));
    assert!(status.is_some_and(|s| s.success()), "recorder: {status:?}");
    let line = BufReader::new(rec_out)
        .lines()
        .map_while(Result::ok)
        .last()
        .unwrap_or_default();
    let summary: serde_json::Value = serde_json::from_str(&line).unwrap();
    let per_channel = summary["per_channel"]
        .as_object()
        .cloned()
        .unwrap_or_default();
    let count = |pred: &dyn Fn(&str) -> bool| -> u64 {
        per_channel
            .iter()
            .filter(|(k, _)| pred(k))
            .map(|(_, v)| v.as_u64().unwrap_or(0))
            .sum()
    };
    let prefix = format!("urs/{cell}/session/{sid}/");
    assert_eq!(
        count(&|k| *k == format!("{prefix}decision")),
        1,
        "the recorder got the decision"
    );
    // One channel per key: a view re-dispatched under load would add messages, not channels.
    let channels = |part: &str| {
        per_channel
            .keys()
            .filter(|k| k.starts_with(&format!("{prefix}{part}/")))
            .count()
    };
    assert_eq!(
        channels("features"),
        112,
        "the recorder got every view's features"
    );
    // Frames go to workers/<worker>/<object>/<view>: with one worker, one channel per view.
    assert_eq!(channels("frame"), 112, "the recorder got every frame");
    eprintln!(
        "whole cell under TLS and ACL: 28 objects, 112 views, decided and placed in {:.1} s; camera report {report}; recorder wrote {} messages",
        elapsed.as_secs_f64(),
        summary["messages"]
    );
}
