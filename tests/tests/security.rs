//! Transport security and access control, with real processes: a router (`urs node router`) with
//! the configuration `urs pki` generates for a site (TLS listener, mutual authentication, an ACL
//! by certificate common name `<cell>.<role>.<id>`, default deny; what
//! `deploy/zenoh/router-tls.json5` is for the example site) and nodes that connect with the
//! client configurations it generates. The certificates are made by `urs_pki` too
//! (`urs_tests::tls`): the site's CA, one leaf per identity, an `intruder` leaf of the real CA,
//! and a leaf with a legitimate name signed by a CA nobody trusts.
//!
//! - TLS: a node with a certificate of the site's CA joins the cell; a node without a
//!   certificate, one whose certificate another CA signed (with a legitimate common name), and
//!   one speaking plain TCP cannot open a session at all.
//! - ACL: a decision (validly encoded, for a session whose manifest the arm-bridge has) sent by
//!   camera, worker, recorder or an unknown common name is dropped by the router and the arm does
//!   not move; the same bytes sent by consensus are executed. Spoofed arm commands, arm status,
//!   session errors and emergency stops from the wrong roles are dropped too; the operator's
//!   emergency stop stops the arm.
//! - Cells: two cells `sec` and `sec2` on one router. Certificates of `sec` (camera, worker,
//!   recorder, operator) neither receive `sec2`'s frames, features and decision (subscriptions
//!   and queries) nor get their forged frames, features, manifests and decisions into `sec2`;
//!   a worker takes only the frames addressed to its id and declares only its own token; only
//!   `sec2`'s camera reaches `sec2`'s arm with a viewpoint request; only the operator says a bin
//!   was emptied.
//! - The whole cell (camera-edge, a worker, consensus, arm-bridge, a recorder, an observer),
//!   every node with its own certificate under the ACL, sorts the bundled sample; consensus
//!   starts late, so it gets the session from camera-edge's queryable (query and replies pass
//!   the ACL too).
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use urs_bus::zenoh::Session;
use urs_bus::{publish, publish_bytes, BusConfig};
use urs_pki::{Member, Role};
use urs_protocol::{decode, ArmState, ArmStatus, Decision, EStop, Key, SessionManifest};
use urs_tests::messages::{self, table_pose};
use urs_tests::tls::{standard_site, TlsRouter};
use urs_tests::{model_options, sample_dir, Proc};

/// One router and its processes at a time: the machine has two cores, and the tests measure
/// what gets through, not speed.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

// ---------------------------------------------------------------------------------------------
// The test bed: a TLS router with the generated ACL (urs_tests::tls) and one cell under test

/// How a client presents itself.
#[derive(Clone, Copy)]
enum Identity<'a> {
    /// The certificate of an identity of the bed's cell (`<cell>.<role>.<id>`).
    Cert(Role, &'a str),
    /// A certificate of the site's CA with this common name.
    Cn(&'a str),
    /// A certificate with this common name signed by a CA nobody trusts.
    Rogue(&'a str),
    /// TLS (the router's certificate checked against the CA) without a client certificate.
    NoCert,
}

/// The standard identities of the bed's cell.
const CAMERA: Identity = Identity::Cert(Role::Camera, "cam0");
const WORKER: Identity = Identity::Cert(Role::Worker, "worker-1");
const CONSENSUS: Identity = Identity::Cert(Role::Consensus, "consensus");
const ARM: Identity = Identity::Cert(Role::Arm, "arm0");
const RECORDER: Identity = Identity::Cert(Role::Recorder, "rec0");
const OBSERVER: Identity = Identity::Cert(Role::Observer, "obs0");
const OPERATOR: Identity = Identity::Cert(Role::Operator, "op0");

/// A router with certificates for `cell` (and any other cells of its site), and the processes
/// of a test: logs removed after a passing test, kept (and named) after a failing one.
struct Bed {
    tls: TlsRouter,
    cell: String,
}

impl Bed {
    /// Makes the site's certificates (cells `cells`, the first is the bed's; `extra_arms` more
    /// arm ids in it) and starts the router.
    fn start(tag: &str, cells: &[&str], extra_arms: &[&str]) -> Self {
        let mut site = standard_site(cells);
        site.cells[0]
            .arms
            .extend(extra_arms.iter().map(|a| Member::Id(a.to_string())));
        Self {
            tls: TlsRouter::start(&format!("security-{tag}"), site),
            cell: cells[0].to_string(),
        }
    }

    fn endpoint(&self) -> String {
        self.tls.endpoint()
    }

    fn port(&self) -> u16 {
        self.tls.port
    }

    fn config(&self, id: Identity) -> PathBuf {
        self.config_in(&self.cell, id)
    }

    fn config_in(&self, cell: &str, id: Identity) -> PathBuf {
        match id {
            Identity::Cert(role, name) => self.tls.config(cell, role, name),
            Identity::Cn(cn) => self.tls.config_for_cn(cn),
            Identity::Rogue(cn) => self.tls.rogue_config(cn),
            Identity::NoCert => self.tls.nocert_config(),
        }
    }

    fn log(&self, name: &str) -> String {
        self.tls.log(name)
    }

    fn spawn(&mut self, name: &str, args: &[String], stdout: bool) {
        if stdout {
            self.tls.spawn_piped(name, args);
        } else {
            self.tls.spawn(name, args);
        }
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
        self.tls.take(name)
    }

    /// A Zenoh session of this process, connected to the router as `id` of the bed's cell.
    async fn client(&self, id: Identity<'_>) -> Session {
        self.client_in(&self.cell.clone(), id).await
    }

    /// A Zenoh session of this process, connected to the router as `id` of `cell`.
    async fn client_in(&self, cell: &str, id: Identity<'_>) -> Session {
        self.tls
            .client_for(self.tls.bus_for(self.config_in(cell, id)))
            .await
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
    let poses = [(0.4, -0.2), (0.5, 0.1), (0.6, -0.3)].map(|(x, y)| table_pose(x, y));
    messages::manifest(cell, session, "security test", &poses, 1, 2)
}

fn decision(m: &SessionManifest) -> Decision {
    messages::decision_of(m, m.bins, "00", |o| o % m.bins)
}

// ---------------------------------------------------------------------------------------------
// Tests

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn tls_admits_only_nodes_with_a_certificate_of_the_cell_ca() {
    let _serial = SERIAL.lock().await;
    let mut bed = Bed::start("tls", &["sectls"], &["arm-ok"]);
    let endpoint = bed.endpoint();
    let observer = bed.client(OBSERVER).await;
    let seen = Seen::watch(&observer, &bed.cell).await;

    // A node with its certificate joins the cell: its presence token crosses both TLS links
    // (arm-bridge -> router -> this observer).
    bed.node(
        "arm-bridge",
        "arm-bridge",
        Identity::Cert(Role::Arm, "arm-ok"),
        &endpoint,
        &["--arm", "arm-ok"],
    );
    let ok_token = format!("urs/{}/node/arm-bridge/arm-ok", bed.cell);
    seen.wait("the certified arm-bridge's presence", 60, |s| {
        s.has_token(&ok_token)
    })
    .await;

    // Nodes that must not get in, each one a real process told to give up after 3 s. Over TLS
    // (TCP) a plain tcp/ client reaches the router's TLS layer; over QUIC (UDP) nothing listens
    // on the port's TCP side, so the router has nothing to say of it (the node still fails).
    let tls = endpoint.starts_with("tls/");
    let plain = format!("tcp/127.0.0.1:{}", bed.port());
    // Each with what the router's TLS layer (rustls) says of it.
    let refused = [
        (
            "arm-nocert",
            Identity::NoCert,
            endpoint.as_str(),
            Some("peer sent no certificates"),
        ),
        (
            "arm-rogue",
            Identity::Rogue("sectls.arm.arm-ok"),
            endpoint.as_str(),
            Some("invalid peer certificate: BadSignature"),
        ),
        (
            "arm-plain",
            Identity::Cert(Role::Arm, "arm-ok"),
            plain.as_str(),
            tls.then_some("received corrupt message of type InvalidContentType"),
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
        if let Some(reason) = reason {
            let router = bed.log("router");
            assert!(
                router.contains(reason),
                "the router did not refuse {name} with \"{reason}\":\n{router}"
            );
            eprintln!("{name}: the router: {reason}");
        }
    }
    // Sessions of this process, same three cases, and a control that differs only in the
    // certificate: it opens with the same endpoint and the same 5 s.
    for (name, id, ep, _) in refused {
        let r = bed.try_client(id, ep, 5000).await;
        assert!(r.is_err(), "{name}: a session opened");
        eprintln!("{name} (in process): {}", r.err().unwrap());
    }
    let control = bed.try_client(ARM, &endpoint, 5000).await;
    assert!(control.is_ok(), "control: {:?}", control.err());

    // None of the refused nodes ever showed up in the cell; the certified one still is.
    for (name, _, _, _) in refused {
        let token = format!("urs/{}/node/arm-bridge/{name}", bed.cell);
        assert!(!seen.has_token(&token), "{name} joined the cell");
    }
    // Zenoh's default query timeout, 10 s.
    let alive = urs_tests::live_tokens(
        &observer,
        &format!("urs/{}/node/*/*", bed.cell),
        Duration::from_secs(10),
    )
    .await;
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
    let mut bed = Bed::start("acl", &["secacl"], &[]);
    let cell = bed.cell.clone();
    let endpoint = bed.endpoint();
    let journal = bed.tls.dir.join("arm.journal");
    bed.node(
        "arm-bridge",
        "arm-bridge",
        ARM,
        &endpoint,
        &["--journal", &journal.display().to_string()],
    );
    let observer = bed.client(OBSERVER).await;
    let seen = Seen::watch(&observer, &cell).await;
    urs_bus::wait_for_roles(
        &observer,
        &cell,
        &["arm-bridge".to_string()],
        Duration::from_secs(60),
    )
    .await
    .unwrap();

    let camera = bed.client(CAMERA).await;
    let worker = bed.client(WORKER).await;
    let recorder = bed.client(RECORDER).await;
    let intruder = bed.client(Identity::Cn("intruder")).await;
    let consensus = bed.client(CONSENSUS).await;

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
    let marker_features = format!("urs/{cell}/session/marker/features/worker-1/0/0");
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
    let operator = bed.client(OPERATOR).await;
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
    let mut bed = Bed::start("cell", &["seccell"], &[]);
    let cell = bed.cell.clone();
    let endpoint = bed.endpoint();
    let sid = "s1";
    let journal = bed.tls.dir.join("arm.journal").display().to_string();
    let recording = bed.tls.dir.join("cell.mcap");
    bed.node(
        "arm-bridge",
        "arm-bridge",
        ARM,
        &endpoint,
        &["--journal", &journal],
    );
    let dir = model.model_dir.clone().unwrap().display().to_string();
    let lib = model.ort_lib.clone().unwrap().display().to_string();
    bed.node(
        "worker",
        "inference-worker",
        WORKER,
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
        bed.config(RECORDER).display().to_string(),
        "--connect".into(),
        endpoint.clone(),
        "--cell".into(),
        cell.clone(),
        "--id".into(),
        "rec0".into(),
        "--keys".into(),
        format!("urs/{cell}/**"),
        "-o".into(),
        recording.display().to_string(),
    ];
    bed.spawn("recorder", &record_args, true);

    let observer = bed.client(OBSERVER).await;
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
        CAMERA,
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
    bed.node("consensus", "consensus", CONSENSUS, &endpoint, &[]);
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
    // What the recorder wrote, key by key (the file's channels group keys by kind).
    let rec_file = urs_recording::Recording::open(&recording).unwrap();
    let prefix = format!("urs/{cell}/session/{sid}/");
    let topics = |part: &str| -> BTreeSet<String> {
        rec_file
            .messages
            .iter()
            .filter(|m| m.topic.starts_with(&format!("{prefix}{part}")))
            .map(|m| m.topic.clone())
            .collect()
    };
    assert_eq!(topics("decision").len(), 1, "the recorder got the decision");
    // One key per view: a view re-dispatched under load would add messages, not keys.
    assert_eq!(
        topics("features/").len(),
        112,
        "the recorder got every view's features"
    );
    // Frames go to workers/<worker>/<object>/<view>: with one worker, one key per view.
    assert_eq!(topics("frame/").len(), 112, "the recorder got every frame");
    eprintln!(
        "whole cell under TLS and ACL: 28 objects, 112 views, decided and placed in {:.1} s; camera report {report}; recorder wrote {} messages",
        elapsed.as_secs_f64(),
        summary["messages"]
    );
}

/// A put's key and payload.
type Put = (String, Vec<u8>);

/// Every key published under `urs/<cell>/**` (parsed or not: `bins/` keys are not urs keys yet)
/// and every liveliness token, as one session receives them.
#[derive(Clone, Default)]
struct Raw {
    keys: Arc<Mutex<Vec<String>>>,
    /// Each put's key and payload.
    puts: Arc<Mutex<Vec<Put>>>,
}

impl Raw {
    /// Subscribes `session` to `selector` (puts) and, with `tokens`, to its liveliness tokens.
    async fn watch(session: &Session, selector: &str, tokens: bool) -> Self {
        let raw = Self::default();
        let sub = session
            .declare_subscriber(selector.to_string())
            .await
            .unwrap();
        let (keys, puts) = (raw.keys.clone(), raw.puts.clone());
        tokio::spawn(async move {
            while let Ok(s) = sub.recv_async().await {
                keys.lock().unwrap().push(s.key_expr().to_string());
                let payload = s.payload().to_bytes().to_vec();
                puts.lock()
                    .unwrap()
                    .push((s.key_expr().to_string(), payload));
            }
        });
        if tokens {
            let sub = session
                .liveliness()
                .declare_subscriber(selector.to_string())
                .history(true)
                .await
                .unwrap();
            let keys = raw.keys.clone();
            tokio::spawn(async move {
                while let Ok(s) = sub.recv_async().await {
                    if s.kind() == urs_bus::zenoh::sample::SampleKind::Put {
                        keys.lock().unwrap().push(format!("token:{}", s.key_expr()));
                    }
                }
            });
        }
        raw
    }

    fn keys(&self) -> Vec<String> {
        self.keys.lock().unwrap().clone()
    }

    fn has(&self, key: &str) -> bool {
        self.keys().iter().any(|k| k == key)
    }

    async fn wait(&self, what: &str, key: &str) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while !self.has(key) {
            assert!(
                Instant::now() < deadline,
                "timed out waiting for {what} ({key}); seen: {:?}",
                self.keys()
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

/// The replies each `get` (a session, a selector) receives within `ms` (each reply's key): the
/// queries all go out first and wait together.
async fn ask_all(queries: &[(&Session, &str)], ms: u64) -> Vec<Vec<String>> {
    let mut pending = Vec::new();
    for (session, selector) in queries {
        let replies = session
            .get(*selector)
            .timeout(Duration::from_millis(ms))
            .await
            .unwrap();
        pending.push(replies);
    }
    let mut all = Vec::new();
    for replies in pending {
        let mut keys = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.result() {
                keys.push(s.key_expr().to_string());
            }
        }
        all.push(keys);
    }
    all
}

/// The replies one `get` receives within `ms`.
async fn ask(session: &Session, selector: &str, ms: u64) -> Vec<String> {
    ask_all(&[(session, selector)], ms).await.remove(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn certificates_of_one_cell_neither_read_nor_write_another_cell() {
    let _serial = SERIAL.lock().await;
    let started = Instant::now();
    // Cell `sec` holds the attackers, `sec2` the victims; same ids in both (a worker id alone
    // does not open another cell's frames).
    let bed = Bed::start("cells", &["sec", "sec2"], &[]);
    let (a, v) = ("sec", "sec2");
    let victim_observer = bed.client_in(v, OBSERVER).await;
    let victim_seen = Raw::watch(&victim_observer, &format!("urs/{v}/**"), true).await;
    let own_observer = bed.client_in(a, OBSERVER).await;
    let own_seen = Raw::watch(&own_observer, &format!("urs/{a}/**"), true).await;

    // sec2's camera serves its session's state (as camera-edge does) and its arm serves
    // viewpoint requests; each counts who got through.
    let v_camera = bed.client_in(v, CAMERA).await;
    let v_session = "s2";
    let manifest_key = format!("urs/{v}/session/{v_session}/manifest");
    let state_queries = Arc::new(Mutex::new(0usize));
    let _state = {
        let (n, key) = (state_queries.clone(), manifest_key.clone());
        v_camera
            .declare_queryable(format!("urs/{v}/session/{v_session}/**"))
            .callback(move |q| {
                *n.lock().unwrap() += 1;
                let _ = urs_bus::zenoh::Wait::wait(q.reply(&key, b"state".to_vec()));
            })
            .await
            .unwrap()
    };
    let v_arm = bed.client_in(v, ARM).await;
    let view_key = format!("urs/{v}/arm/arm0/view");
    let view_queries = Arc::new(Mutex::new(0usize));
    let _view = {
        let (n, key) = (view_queries.clone(), view_key.clone());
        v_arm
            .declare_queryable(&view_key)
            .callback(move |q| {
                *n.lock().unwrap() += 1;
                let _ = urs_bus::zenoh::Wait::wait(q.reply(&key, b"at the viewpoint".to_vec()));
            })
            .await
            .unwrap()
    };

    // The attackers: sec's camera, worker-1, recorder and operator. Each subscribes to sec2's
    // frames (for a worker of the same id), features and decision, and to the whole of sec2.
    let attackers = [
        ("camera", bed.client_in(a, CAMERA).await),
        ("worker", bed.client_in(a, WORKER).await),
        ("recorder", bed.client_in(a, RECORDER).await),
        ("operator", bed.client_in(a, OPERATOR).await),
    ];
    let frame_key = format!("urs/{v}/session/{v_session}/frame/worker-1/0/0");
    let features_key = format!("urs/{v}/session/{v_session}/features/worker-1/0/0");
    let decision_key = format!("urs/{v}/session/{v_session}/decision");
    let mut stolen = Vec::new();
    for (name, s) in &attackers {
        for sel in [
            format!("urs/{v}/session/*/frame/worker-1/*/*"),
            format!("urs/{v}/session/*/features/*/*/*"),
            format!("urs/{v}/session/*/decision"),
            format!("urs/{v}/**"),
            "urs/*/session/**".to_string(),
        ] {
            stolen.push((
                name.to_string(),
                sel.clone(),
                Raw::watch(s, &sel, false).await,
            ));
        }
    }
    // Control: what sec's worker-1 may take, its own cell's frames addressed to it.
    let (_, a_worker) = &attackers[1];
    let own_frames = Raw::watch(
        a_worker,
        &format!("urs/{a}/session/*/frame/worker-1/*/*"),
        false,
    )
    .await;
    // And a worker never gets the frames of another worker of its own cell.
    let others_frames = Raw::watch(
        a_worker,
        &format!("urs/{a}/session/*/frame/worker-2/*/*"),
        false,
    )
    .await;
    // Subscriptions travel to the router in order; its own cell's observer declares after them.
    tokio::time::sleep(Duration::from_millis(500)).await;

    // Writes into sec2, from every attacker, then markers each may send in its own cell.
    for (name, s) in &attackers {
        for key in [&manifest_key, &frame_key, &features_key, &decision_key] {
            publish_bytes(s, key, format!("forged by sec {name}").into_bytes())
                .await
                .unwrap();
        }
    }
    let a_camera = &attackers[0].1;
    let own_frame = format!("urs/{a}/session/marker/frame/worker-1/0/0");
    let other_frame = format!("urs/{a}/session/marker/frame/worker-2/0/0");
    publish_bytes(a_camera, &other_frame, b"for worker-2".to_vec())
        .await
        .unwrap();
    publish_bytes(a_camera, &own_frame, b"marker".to_vec())
        .await
        .unwrap();
    let own_features = format!("urs/{a}/session/marker/features/worker-1/0/0");
    publish_bytes(a_worker, &own_features, b"marker".to_vec())
        .await
        .unwrap();
    own_seen
        .wait("the camera's own-cell marker", &own_frame)
        .await;
    own_seen
        .wait("the worker's own-cell marker", &own_features)
        .await;
    own_frames.wait("worker-1's own frame", &own_frame).await;

    // sec2's own certificates publish the same keys: its observer gets them, the attackers not.
    let v_worker = bed.client_in(v, WORKER).await;
    let v_consensus = bed.client_in(v, CONSENSUS).await;
    publish_bytes(&v_camera, &manifest_key, b"real manifest".to_vec())
        .await
        .unwrap();
    publish_bytes(&v_camera, &frame_key, b"real frame".to_vec())
        .await
        .unwrap();
    publish_bytes(&v_worker, &features_key, b"real features".to_vec())
        .await
        .unwrap();
    publish_bytes(&v_consensus, &decision_key, b"real decision".to_vec())
        .await
        .unwrap();
    for key in [&manifest_key, &frame_key, &features_key, &decision_key] {
        victim_seen.wait("sec2's own message", key).await;
    }

    // Queries: sec's certificates ask sec2's session state and its arm's viewpoint; sec2's own
    // consensus asks the state, and of sec2's roles only its camera may ask a viewpoint.
    let state_sel = format!("urs/{v}/session/{v_session}/**");
    let mut queries = Vec::new();
    for (_, s) in &attackers {
        queries.push((s, state_sel.as_str()));
        queries.push((s, view_key.as_str()));
    }
    let answers = ask_all(&queries, 1500).await;
    for (i, got) in answers.iter().enumerate() {
        let (name, _) = &attackers[i / 2];
        assert!(
            got.is_empty(),
            "sec {name} asked {} and got {got:?}",
            queries[i].1
        );
    }
    let got = ask(&v_consensus, &state_sel, 5000).await;
    assert_eq!(
        got,
        std::slice::from_ref(&manifest_key),
        "sec2's consensus reads its state"
    );
    assert_eq!(
        *state_queries.lock().unwrap(),
        1,
        "only sec2's consensus asked the state"
    );
    let v_operator = bed.client_in(v, OPERATOR).await;
    let v_recorder = bed.client_in(v, RECORDER).await;
    let others = [
        ("worker", &v_worker),
        ("consensus", &v_consensus),
        ("operator", &v_operator),
        ("recorder", &v_recorder),
    ];
    let queries: Vec<(&Session, &str)> = others
        .iter()
        .map(|(_, s)| (*s, view_key.as_str()))
        .collect();
    for ((name, _), got) in others.iter().zip(ask_all(&queries, 1500).await) {
        assert!(got.is_empty(), "sec2's {name} moved the arm: {got:?}");
    }
    assert_eq!(
        *view_queries.lock().unwrap(),
        0,
        "a viewpoint request got through"
    );
    let got = ask(&v_camera, &view_key, 5000).await;
    assert_eq!(
        got,
        std::slice::from_ref(&view_key),
        "sec2's camera asks a viewpoint"
    );
    assert_eq!(*view_queries.lock().unwrap(), 1);

    // Presence and bins in the attackers' own cell: worker-1 declares its own token but not a
    // ghost worker's; the operator says a bin was emptied, nothing else under bins/, and no one
    // else says it.
    let _own_token = a_worker
        .liveliness()
        .declare_token(format!("urs/{a}/worker/worker-1/2"))
        .await
        .unwrap();
    let _ghost = a_worker
        .liveliness()
        .declare_token(format!("urs/{a}/worker/ghost/4000000000"))
        .await
        .unwrap();
    let emptied = format!("urs/{a}/bins/empty/1");
    let full = format!("urs/{a}/bins/full/1");
    let a_operator = &attackers[3].1;
    for (_, s) in &attackers[..3] {
        publish_bytes(s, &emptied, b"forged".to_vec())
            .await
            .unwrap();
    }
    publish_bytes(a_operator, &full, b"forged".to_vec())
        .await
        .unwrap();
    let marker_token = format!("token:urs/{a}/worker/worker-1/2");
    own_seen.wait("worker-1's own token", &marker_token).await;
    publish_bytes(a_operator, &emptied, b"bin 1 emptied".to_vec())
        .await
        .unwrap();
    own_seen.wait("the operator's bin emptied", &emptied).await;

    // Anything let through would have arrived by now (same links, in order; a second's margin).
    tokio::time::sleep(Duration::from_secs(1)).await;
    let victim_keys = victim_seen.keys();
    for key in [&manifest_key, &frame_key, &features_key, &decision_key] {
        let n = victim_keys.iter().filter(|k| k == &key).count();
        assert_eq!(
            n, 1,
            "{key}: a forgery from sec got into sec2: {victim_keys:?}"
        );
    }
    // A session's own puts reach its own matching subscribers without the router: the only
    // thing an attacker may see of sec2 is what it sent itself.
    for (name, sel, raw) in &stolen {
        let own = format!("forged by sec {name}").into_bytes();
        let read: Vec<(String, String)> = raw
            .puts
            .lock()
            .unwrap()
            .iter()
            .filter(|(k, p)| k.starts_with(&format!("urs/{v}/")) && *p != own)
            .map(|(k, p)| (k.clone(), String::from_utf8_lossy(p).into_owned()))
            .collect();
        assert!(
            read.is_empty(),
            "sec {name} subscribed to {sel} and read {read:?}"
        );
    }
    assert!(
        others_frames.keys().is_empty(),
        "worker-1 took worker-2's frame: {:?}",
        others_frames.keys()
    );
    let own_keys = own_seen.keys();
    assert!(
        !own_keys.iter().any(|k| k.contains("ghost")),
        "a worker declared a ghost worker: {own_keys:?}"
    );
    assert_eq!(
        own_keys
            .iter()
            .filter(|k| k.contains("/bins/"))
            .collect::<Vec<_>>(),
        [&emptied],
        "only the operator's bin emptied: {own_keys:?}"
    );
    eprintln!(
        "two cells on one router: sec's camera, worker, recorder and operator read nothing of \
         sec2 ({} subscriptions, {} queries) and wrote nothing into it; {} s",
        stolen.len(),
        attackers.len() * 2,
        started.elapsed().as_secs()
    );
}
