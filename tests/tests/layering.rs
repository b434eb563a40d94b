//! The layering of the workspace, read from `cargo metadata`: pure cores link no transport, node
//! shells never link each other, and the offline tools (`urs verify`, `urs eval`, `urs info`)
//! link pure crates only. A forbidden edge, direct or through another crate, fails this test
//! with the path that brings it in.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::process::Command;

use serde_json::Value;

/// Algorithms and formats: no zenoh, no tokio, no clap.
const PURE: &[&str] = &[
    "urs-core",
    "urs-protocol",
    "urs-cluster",
    "urs-vision",
    "urs-camera",
    "urs-embed",
    "urs-decide",
    "urs-arm",
    "urs-recording",
];

/// The node shells: each wires pure cores to the bus.
const NODES: &[&str] = &[
    "urs-camera-edge",
    "urs-inference-worker",
    "urs-consensus",
    "urs-arm-bridge",
    "urs-recorder",
];

/// (crate, what it must never reach, why).
const FORBIDDEN: &[(&str, &[&str], &str)] = &[
    (
        "urs-camera-edge",
        &["ort", "urs-embed", "urs-decide", "urs-arm"],
        "camera-edge captures and dispatches; it never runs the network, decides or moves the arm",
    ),
    (
        "urs-arm-bridge",
        &["urs-decide", "urs-cluster", "urs-embed", "ort"],
        "arm-bridge executes decisions; it does not make them",
    ),
    (
        "urs-consensus",
        &["urs-embed", "ort", "urs-arm"],
        "consensus decides from features; it neither embeds nor moves",
    ),
    (
        "urs-inference-worker",
        &["urs-arm", "urs-decide", "urs-cluster"],
        "a worker embeds frames and nothing else",
    ),
    (
        "urs-eval",
        &[
            "zenoh",
            "tokio",
            "aravis",
            "linuxvideo",
            "urs-camera",
            "urs-bus",
        ],
        "eval is an offline tool on image folders: no bus, no camera driver",
    ),
];

/// Offline tools: never a node crate.
const OFFLINE: &[&str] = &["urs-replay", "urs-eval"];

struct Graph {
    /// package id -> name
    names: BTreeMap<String, String>,
    /// package id -> ids of its normal (non-dev, non-build) dependencies
    deps: BTreeMap<String, Vec<String>>,
}

fn metadata() -> Graph {
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/../Cargo.toml");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--manifest-path",
            manifest,
        ])
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON");
    let mut names = BTreeMap::new();
    for p in v["packages"].as_array().expect("packages") {
        names.insert(
            p["id"].as_str().expect("id").to_string(),
            p["name"].as_str().expect("name").to_string(),
        );
    }
    let mut deps = BTreeMap::new();
    for node in v["resolve"]["nodes"].as_array().expect("resolve nodes") {
        let id = node["id"].as_str().expect("id").to_string();
        let normal: Vec<String> = node["deps"]
            .as_array()
            .expect("deps")
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .is_some_and(|kinds| kinds.iter().any(|k| k["kind"].is_null()))
            })
            .map(|d| d["pkg"].as_str().expect("pkg").to_string())
            .collect();
        deps.insert(id, normal);
    }
    Graph { names, deps }
}

impl Graph {
    fn id_of(&self, name: &str) -> Option<&String> {
        self.names
            .iter()
            .find(|(_, n)| n.as_str() == name)
            .map(|(id, _)| id)
    }

    /// Every crate `name` reaches through normal dependencies, with the path to it.
    fn reach(&self, name: &str) -> BTreeMap<String, Vec<String>> {
        let mut paths: BTreeMap<String, Vec<String>> = BTreeMap::new();
        let Some(start) = self.id_of(name) else {
            return paths;
        };
        let mut queue = VecDeque::from([(start.clone(), vec![name.to_string()])]);
        let mut seen = BTreeSet::from([start.clone()]);
        while let Some((id, path)) = queue.pop_front() {
            for d in self.deps.get(&id).into_iter().flatten() {
                if seen.insert(d.clone()) {
                    let dep_name = self.names[d].clone();
                    let mut p = path.clone();
                    p.push(dep_name.clone());
                    paths.entry(dep_name).or_insert_with(|| p.clone());
                    queue.push_back((d.clone(), p));
                }
            }
        }
        paths
    }
}

fn violations() -> Vec<String> {
    let g = metadata();
    let mut bad = Vec::new();
    let mut check = |krate: &str, forbidden: &[&str], why: &str| {
        if g.id_of(krate).is_none() {
            bad.push(format!("{krate}: not in the workspace"));
            return;
        }
        let reach = g.reach(krate);
        for f in forbidden {
            if *f == krate {
                continue;
            }
            if let Some(path) = reach.get(*f) {
                bad.push(format!("{krate} -> {f} ({why}): {}", path.join(" -> ")));
            }
        }
    };
    for p in PURE {
        check(
            p,
            &["zenoh", "tokio", "clap"],
            "a pure crate links no transport",
        );
        check(p, NODES, "a pure crate never links a node shell");
    }
    for n in NODES {
        check(n, NODES, "node shells never link each other");
    }
    for (krate, forbidden, why) in FORBIDDEN {
        check(krate, forbidden, why);
    }
    for t in OFFLINE {
        check(t, NODES, "an offline tool links pure crates only");
    }
    bad
}

#[test]
fn the_workspace_keeps_its_layers() {
    let bad = violations();
    assert!(
        bad.is_empty(),
        "forbidden dependencies:\n{}",
        bad.join("\n")
    );
}

/// The walk itself sees edges: the `urs` binary reaches zenoh and every node shell, and a node
/// shell reaches zenoh through the bus, so an empty list of violations means something.
#[test]
fn the_dependency_walk_sees_real_edges() {
    let g = metadata();
    let urs = g.reach("urs");
    for n in NODES.iter().chain(["zenoh", "urs-bus"].iter()) {
        assert!(urs.contains_key(*n), "urs should reach {n}");
    }
    let consensus = g.reach("urs-consensus");
    assert_eq!(
        consensus
            .get("zenoh")
            .map(|p| p.contains(&"urs-bus".to_string())),
        Some(true),
        "consensus reaches zenoh through urs-bus: {:?}",
        consensus.get("zenoh")
    );
    assert!(!g.reach("urs-protocol").contains_key("zenoh"));
}
