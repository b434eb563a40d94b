//! A worker's certificate declaring and dropping liveliness tokens as fast as it can, on its own
//! keys (allowed) and on another worker's (refused by the ACL), must never make a watcher (the
//! camera's certificate, as camera-edge watches) hear that other worker's token go.
//!
//! Over TLS on TCP (zenoh-link-tls 1.10.2) it did, in 5 of 19 runs (2026-12-24): the flood made the
//! router's link to the watched worker fail ("peer closed connection without sending TLS
//! close_notify", the link's read/write data race, docs/security.md), the token went and came
//! back, and in the flood test (`flood.rs`) the same race killed the worker process outright
//! (an invalid-opcode trap in its `tx-0` thread: a jump into the middle of an instruction).
//! Over QUIC, the default link: 0 of 12. `URS_TEST_LINK=tls` runs it over TLS.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use urs_bus::zenoh::sample::SampleKind;
use urs_pki::Role;
use urs_tests::tls::{standard_site, TlsRouter};

/// Tokens declared and dropped on each of the two key kinds.
const TOKENS: u64 = 10_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_token_flood_never_takes_another_worker_away() {
    let tls = TlsRouter::start("token-flood", standard_site(&["atk"]));
    let watcher = tls.client("atk", Role::Camera, "cam0").await;
    let heard = Arc::new(Mutex::new(Vec::<(String, SampleKind)>::new()));
    let h = heard.clone();
    let _sub = watcher
        .liveliness()
        .declare_subscriber("urs/atk/worker/*/*")
        .history(true)
        .callback(move |s| {
            let k = s.key_expr().as_str();
            if k.contains("/worker-1/") {
                h.lock().unwrap().push((k.to_string(), s.kind()));
            }
        })
        .await
        .unwrap();
    let worker = tls.client("atk", Role::Worker, "worker-1").await;
    let token = "urs/atk/worker/worker-1/4";
    let _token = worker.liveliness().declare_token(token).await.unwrap();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while !heard.lock().unwrap().iter().any(|(k, _)| k == token) {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the watcher never heard worker-1's token"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let attacker = tls.client("atk", Role::Worker, "worker-2").await;
    let mut floods = Vec::new();
    for refused in [false, true] {
        let attacker = attacker.clone();
        floods.push(tokio::spawn(async move {
            for i in 0..TOKENS {
                let key = if refused {
                    format!("urs/atk/worker/worker-1/{}", 1_000_000 + i)
                } else {
                    format!("urs/atk/worker/worker-2/{i}")
                };
                drop(attacker.liveliness().declare_token(&key).await.unwrap());
                if i % 64 == 63 {
                    tokio::task::yield_now().await;
                }
            }
        }));
    }
    for f in floods {
        f.await.unwrap();
    }
    tokio::time::sleep(Duration::from_secs(1)).await;

    let heard = heard.lock().unwrap().clone();
    assert_eq!(
        heard,
        vec![(token.to_string(), SampleKind::Put)],
        "the watcher heard only worker-1's token appear (never a refused token, never it going)\n{}",
        tls.router_log()
    );
}

/// Tokens each attacker certificate declares on keys of its own role in
/// [`a_certificate_cannot_fill_a_new_nodes_token_history`].
const HISTORY_TOKENS: u64 = 2_000;

/// Zenoh answers a node that subscribes to tokens with history (camera-edge waits so for the
/// nodes and the workers) with one declaration per key holding a token. Before the ACL bound each
/// certificate's token keys, one consensus certificate that declared 20 000 keys of
/// `node/consensus/*` made a fresh client's query of `node/*/*` take 10 s and still miss a
/// quarter of them, and its wait for the nodes run out twice at 60 s (2026-12-25); under the
/// 100 000-per-kind flood of `flood.rs` the same wait ran out for a new camera-edge. Now consensus,
/// a recorder and a worker may declare only their own keys (a worker one per capacity, 1 to 64),
/// so what such certificates declare adds at most that many entries, however many tokens.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_certificate_cannot_fill_a_new_nodes_token_history() {
    let tls = TlsRouter::start("token-history", standard_site(&["atk"]));
    let arm = tls.client("atk", Role::Arm, "arm0").await;
    let _arm = urs_bus::announce(&arm, "atk", "arm-bridge", "arm0")
        .await
        .unwrap();
    let consensus = tls.client("atk", Role::Consensus, "consensus").await;
    let recorder = tls.client("atk", Role::Recorder, "rec0").await;
    let worker = tls.client("atk", Role::Worker, "worker-2").await;
    let mut floods = Vec::new();
    // Each certificate: tokens on keys of its role not its own (refused now), and as many on its
    // own key (allowed: one key however many tokens).
    for (session, own, other) in [
        (
            &consensus,
            "urs/atk/node/consensus/consensus",
            "urs/atk/node/consensus/ghost",
        ),
        (
            &recorder,
            "urs/atk/node/recorder/rec0",
            "urs/atk/node/recorder/ghost",
        ),
        (
            &worker,
            "urs/atk/worker/worker-2/4",
            "urs/atk/worker/worker-2/1000",
        ),
    ] {
        let session = session.clone();
        floods.push(tokio::spawn(async move {
            let mut held = Vec::new();
            for i in 0..HISTORY_TOKENS {
                for key in [own.to_string(), format!("{other}{i}")] {
                    held.push(session.liveliness().declare_token(&key).await.unwrap());
                }
                if i % 64 == 63 {
                    tokio::task::yield_now().await;
                }
            }
            held
        }));
    }
    let mut held = Vec::new();
    for f in floods {
        held.push(f.await.unwrap());
    }
    // What the router forwards of the last declarations is in order with what a new query asks.
    tokio::time::sleep(Duration::from_secs(1)).await;

    let fresh = tls.client("atk", Role::Camera, "cam0").await;
    let mut heard = Vec::new();
    for key in ["urs/atk/node/*/*", "urs/atk/worker/*/*"] {
        heard.extend(urs_tests::live_tokens(&fresh, key, Duration::from_secs(10)).await);
    }
    heard.sort();
    assert_eq!(
        heard,
        [
            "urs/atk/node/arm-bridge/arm0",
            "urs/atk/node/consensus/consensus",
            "urs/atk/node/recorder/rec0",
            "urs/atk/worker/worker-2/4",
        ],
        "a new node's token history: only each certificate's own keys ({} heard)",
        heard.len()
    );
    let started = std::time::Instant::now();
    urs_bus::wait_for_roles(
        &fresh,
        "atk",
        &["arm-bridge".to_string(), "consensus".to_string()],
        Duration::from_secs(30),
    )
    .await
    .unwrap();
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "the wait for the nodes took {:?}",
        started.elapsed()
    );
    drop(held);
}
