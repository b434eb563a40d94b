//! The consensus node on a real (in-process, loopback) Zenoh bus: a heavy decision runs beside
//! the event loop, decided sessions are served, and a stop is prompt.

use std::time::{Duration, Instant};

use urs_bus::zenoh::query::{ConsolidationMode, QueryTarget};
use urs_bus::{publish, BusConfig, Counters};
use urs_consensus::{counters, ConsensusConfig};
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, ClusteringSpec, Features, Inbound, Key, Method, ObjectSpec, Pose, SessionManifest,
};

const CELL: &str = "node-test";

fn manifest(session: &str, objects: u32, views: u32, partitions: u32) -> SessionManifest {
    SessionManifest {
        session: session.into(),
        cell: CELL.into(),
        created_ns: 1,
        source: "test".into(),
        bins: 2,
        seed: 1,
        clustering: ClusteringSpec {
            method: if views > 1 {
                Method::Mvec
            } else {
                Method::SingleView
            },
            partitions,
            ..ClusteringSpec::default()
        },
        objects: (0..objects)
            .map(|id| ObjectSpec {
                id,
                views,
                pose: Pose::default(),
                label: None,
            })
            .collect(),
    }
}

async fn publish_session(hub: &urs_bus::zenoh::Session, m: &SessionManifest) {
    let key = Key::Manifest {
        cell: CELL.into(),
        session: m.session.clone(),
    };
    publish(hub, &key, m).await.expect("manifest published");
    for o in &m.objects {
        for view in 0..o.views {
            let x = (o.id % 2) as f32 * 10.0 + (o.id as f32 * 0.37 + view as f32 * 0.11).sin();
            let f = Features {
                session: m.session.clone(),
                object: o.id,
                view,
                model_id: "m".into(),
                model_sha256: "ab".into(),
                dim: 4,
                values: vec![x, x.cos(), (o.id as f32).sin(), view as f32],
                worker: "w0".into(),
                capture_ns: 0,
                compute_us: 0,
            };
            let key = Key::Features {
                cell: CELL.into(),
                session: m.session.clone(),
                object: o.id,
                view,
            };
            publish(hub, &key, &f).await.expect("features published");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_heavy_session_does_not_hold_up_a_light_one_and_a_stop_is_prompt() {
    let port = urs_bus::free_loopback_port().unwrap();
    let hub = urs_bus::open(&BusConfig::loopback_hub(port)).await.unwrap();
    let node = urs_bus::open(&BusConfig::loopback_peer(port))
        .await
        .unwrap();
    let (trigger, shutdown) = urs_bus::shutdown_pair();
    let counters = Counters::default();
    let config = ConsensusConfig {
        cell: CELL.into(),
        requery_ms: 0,
        ..ConsensusConfig::default()
    };
    let task = tokio::spawn(urs_consensus::run(node, config, counters.clone(), shutdown));
    urs_bus::wait_for_roles(
        &hub,
        CELL,
        &["consensus".to_string()],
        Duration::from_secs(20),
    )
    .await
    .unwrap();
    let decisions = hub
        .declare_subscriber(select::decisions(CELL))
        .await
        .unwrap();

    // Many seconds of MVEC, then two sessions of four objects. One publisher's messages arrive in
    // order, so when the first light session is decided the heavy one is complete and deciding.
    publish_session(&hub, &manifest("heavy", 400, 2, 30_000)).await;
    for light in ["light", "light2"] {
        publish_session(&hub, &manifest(light, 4, 1, 1)).await;
        let sample = tokio::time::timeout(Duration::from_secs(20), decisions.recv_async())
            .await
            .expect("a light session is decided while the heavy one runs")
            .unwrap();
        let (_, message) =
            decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes()).unwrap();
        let Inbound::Decision(decision) = message else {
            panic!("a decision: {message:?}");
        };
        assert_eq!(decision.session, light);
    }
    assert_eq!(counters.get(counters::DECIDED), 2);
    assert_eq!(counters.get(counters::FAILED), 0);
    assert_eq!(counters.get(counters::MALFORMED), 0);

    // The decided session is served: manifest and decision, on a get of its keys.
    let replies = hub
        .get(select::session_state(CELL, "light"))
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let mut kinds = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let sample = reply.result().unwrap();
        let (_, message) =
            decode_keyed(sample.key_expr().as_str(), &sample.payload().to_bytes()).unwrap();
        kinds.push(message.kind());
    }
    kinds.sort();
    let mut want = vec![
        urs_protocol::MessageKind::Decision,
        urs_protocol::MessageKind::Manifest,
    ];
    want.sort();
    assert_eq!(kinds, want);

    let asked = Instant::now();
    trigger.trigger();
    tokio::time::timeout(Duration::from_secs(5), task)
        .await
        .expect("consensus stops while the heavy decision runs")
        .unwrap()
        .unwrap();
    assert!(asked.elapsed() < Duration::from_secs(5));
    assert_eq!(
        counters.get(counters::DECIDED),
        2,
        "the heavy one was cancelled"
    );
}
