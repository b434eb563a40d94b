//! The recorder writes the configuration of every node into the recording: its own, those
//! published while it records, and those of nodes that started before it (asked for at start).
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use urs_bus::{BusConfig, Counters, Mode};
use urs_recorder::{run, RecorderConfig};
use urs_recording::Recording;

#[derive(serde::Serialize)]
struct Fake {
    tool_m: f64,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn configurations_of_earlier_and_later_nodes_are_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.mcap");
    let port = urs_bus::free_loopback_port().unwrap();
    let hub = urs_bus::open(&BusConfig {
        mode: Some(Mode::Router),
        ..BusConfig::loopback_hub(port)
    })
    .await
    .unwrap();
    let counters = Counters::default();
    // A node up before the recorder: its configuration is served, not re-published.
    let _early = urs_bus::announce_config(
        &hub,
        "rc",
        "arm-bridge",
        "arm0",
        &Fake { tool_m: 0.2 },
        &counters,
    )
    .await
    .unwrap();
    let config = RecorderConfig {
        cell: "rc".into(),
        keys: "urs/rc/**".into(),
        output: out.clone(),
        ..RecorderConfig::default()
    };
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let recorder = tokio::spawn(run(
        urs_bus::open(&BusConfig::loopback_peer(port))
            .await
            .unwrap(),
        config.clone(),
        Default::default(),
        std::sync::Arc::new(urs_bus::SystemClock),
        Counters::default(),
        shutdown,
    ));
    urs_bus::wait_for_roles(&hub, "rc", &["recorder".into()], Duration::from_secs(20))
        .await
        .unwrap();
    let _late = urs_bus::announce_config(
        &hub,
        "rc",
        "inference-worker",
        "w0",
        &Fake { tool_m: 0.0 },
        &counters,
    )
    .await
    .unwrap();
    // Another cell's node is not this recording's.
    let _other = urs_bus::announce_config(
        &hub,
        "elsewhere",
        "consensus",
        "c",
        &Fake { tool_m: 0.0 },
        &counters,
    )
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    trigger.trigger();
    let summary = recorder.await.unwrap().unwrap();
    let rec = Recording::open(&summary.path).unwrap();
    // A node that starts while the recorder asks may answer and publish: once or twice, the same.
    let roles: Vec<(String, String)> = rec
        .node_configs()
        .into_iter()
        .map(|c| (c.role, c.config_json))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    assert_eq!(roles.len(), 3, "{roles:?}");
    assert_eq!(roles[0], ("arm-bridge".into(), r#"{"tool_m":0.2}"#.into()));
    assert_eq!(roles[1].0, "inference-worker");
    assert_eq!(roles[2].0, "recorder");
    let own: RecorderConfig = serde_json::from_str(&roles[2].1).unwrap();
    assert_eq!(own, config);
}
