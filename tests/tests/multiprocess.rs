//! Every node as its own OS process (`urs node ...`), joined over Zenoh TCP on loopback to a
//! router in the test process; and a worker killed with SIGKILL in the middle of a session.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use urs::args::camera::CameraArgs;
use urs::cell::{args_from, ModelOptions, Observer};
use urs_bus::{BusConfig, Clock, Counters, SystemClock};
use urs_protocol::Decision;
use urs_tests::{model_options, sample_dir, urs_bin, worker_options, Proc};

fn spawn(name: &str, args: &[String], logs: &Path) -> Proc {
    let log = std::fs::File::create(logs.join(format!("{name}.log"))).unwrap();
    let child = Command::new(urs_bin())
        .args(args)
        .env("RUST_LOG", "info,zenoh=warn")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    Proc::new(child)
}

fn node(kind: &str, cell: &str, port: u16, extra: &[&str]) -> Vec<String> {
    let mut v = vec![
        "node".to_string(),
        kind.to_string(),
        "--connect".into(),
        format!("tcp/127.0.0.1:{port}"),
        "--cell".into(),
        cell.into(),
    ];
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn worker(cell: &str, port: u16, id: &str, model: &ModelOptions) -> Vec<String> {
    let opts = worker_options(model, id);
    let opts: Vec<&str> = opts.iter().map(String::as_str).collect();
    node("inference-worker", cell, port, &opts)
}

struct Cell {
    cell: String,
    port: u16,
    hub: urs_bus::zenoh::Session,
    logs: tempfile::TempDir,
}

async fn cell(name: &str) -> Cell {
    let (port, hub) = urs_tests::router_hub().await;
    Cell {
        cell: name.into(),
        port,
        hub,
        logs: tempfile::tempdir().unwrap(),
    }
}

/// Runs one session of the sample from this process (camera-edge and an observer); `during`
/// is called with the number of features seen so far, each time one arrives.
async fn session(
    c: &Cell,
    sid: &str,
    mut during: impl FnMut(usize) + Send + 'static,
) -> (Decision, usize) {
    let peer = BusConfig::loopback_peer(c.port);
    let argv = [
        "--cell",
        &c.cell,
        "--session",
        sid,
        "--source",
        &sample_dir().display().to_string(),
        "--require",
        "consensus,arm-bridge,observer",
        "--worker-wait-ms",
        "60000",
    ];
    let args = args_from::<CameraArgs>(&argv)
        .unwrap()
        .into_config()
        .unwrap();
    let clock: Arc<dyn Clock> = Arc::new(SystemClock);
    let prepared = urs_camera_edge::prepare_from_config(&args, &clock).unwrap();
    let watcher = urs_bus::open(&peer).await.unwrap();
    let sub = watcher
        .declare_subscriber(format!("urs/{}/session/{sid}/features/*/*/*", c.cell))
        .await
        .unwrap();
    let counter = tokio::spawn(async move {
        let mut n = 0;
        while sub.recv_async().await.is_ok() {
            n += 1;
            during(n);
        }
    });
    let observer = Observer::start(urs_bus::open(&peer).await.unwrap(), &c.cell, sid, false, 0)
        .await
        .unwrap();
    let camera = urs_bus::open(&peer).await.unwrap();
    let report = tokio::time::timeout(
        Duration::from_secs(180),
        urs_camera_edge::run_session(&camera, &prepared, &args, &Counters::default()),
    )
    .await
    .expect("session timed out")
    .expect("session failed");
    let seen = tokio::time::timeout(Duration::from_secs(60), observer.finish())
        .await
        .unwrap()
        .unwrap();
    counter.abort();
    assert!(seen.error.is_none(), "{:?}", seen.error);
    assert_eq!(seen.done.len(), 28, "every object picked");
    (seen.decision.unwrap().1, report.redispatched as usize)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn nodes_as_processes_sort_the_sample_and_survive_a_killed_worker() {
    let Some(model) = model_options() else { return };
    let c = cell("mp").await;
    let logs = c.logs.path().to_path_buf();
    // Off: the two sessions below are the same batch, and the second must decide as the first
    // (with the memory on it would be decided together with what the first placed).
    let _consensus = spawn(
        "consensus",
        &node("consensus", &c.cell, c.port, &["--bin-memory", "off"]),
        &logs,
    );
    let _arm = spawn(
        "arm-bridge",
        &node(
            "arm-bridge",
            &c.cell,
            c.port,
            &["--journal", &logs.join("arm.journal").display().to_string()],
        ),
        &logs,
    );
    let victim = spawn(
        "worker-a",
        &worker(&c.cell, c.port, "worker-a", &model),
        &logs,
    );
    let _survivor = spawn(
        "worker-b",
        &worker(&c.cell, c.port, "worker-b", &model),
        &logs,
    );

    // An undisturbed session first.
    let (reference, redispatched) = session(&c, "calm", |_| {}).await;
    assert_eq!(redispatched, 0);
    assert_eq!(reference.assignments.len(), 28);

    // The same session again; worker-a dies by SIGKILL once 30 frames are done.
    let victim = Arc::new(std::sync::Mutex::new(Some(victim)));
    let v = victim.clone();
    let (disturbed, redispatched) = session(&c, "storm", move |n| {
        if n == 30 {
            if let Some(mut p) = v.lock().unwrap().take() {
                // SIGKILL: no goodbye to Zenoh, the token vanishes with the TCP link.
                p.child.kill().unwrap();
                let _ = p.child.wait();
                eprintln!("killed worker-a (pid {})", p.child.id());
            }
        }
    })
    .await;
    assert!(victim.lock().unwrap().is_none(), "the worker was killed");
    assert_eq!(
        disturbed.assignments, reference.assignments,
        "same decision as the undisturbed run"
    );
    eprintln!("frames re-dispatched after the kill: {redispatched}");
    drop(c.hub);
}
