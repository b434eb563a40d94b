//! A peer with one legitimate certificate cannot stall the cell's edge (issue 14): each test runs
//! a real session of a small cell under TLS and the generated ACL
//! ([`urs_tests::attack_cell`]: router, arm-bridge, consensus, a synthetic worker `worker-1`,
//! camera-edge `cam0`) while an attacker holding the camera's or another worker's certificate
//! does one thing:
//!
//! - **garbage frames**: 400 tiny undecodable messages on `worker-1`'s frame keys. Before: each
//!   one triggered a re-fetch with a 1 s timeout whose reply queued behind the garbage in the
//!   worker's blocking 256-sample FIFO, so the worker stalled, every session it served failed,
//!   and it ignored SIGINT. Now: the session completes, and the worker stops on SIGINT within a
//!   second while the garbage keeps coming;
//! - **forged rejections** for views the manifest lacks (as `worker-2`). Before: each counted
//!   as an acknowledgement, so camera-edge stopped dispatching after a few frames and the session
//!   never completed. Now: refused (counted), every frame is dispatched, the session executes;
//! - **a ghost token** `urs/<cell>/worker/worker-2/4000000000` that never answers. Before: it
//!   had the most free capacity, drew every frame, and got them back after each timeout until
//!   camera-edge gave up. Then: camera-edge clamped its capacity, a worker that has not answered
//!   has at most 4 frames in flight, and it was taken out of dispatch after its first timeouts.
//!   Now (2026-12-25) the router refuses it: a worker certificate may declare capacities 1 to 64
//!   only (`urs_pki::acl`), so the token never reaches camera-edge (the clamp stays, for open
//!   cells: `camera-edge/src/dispatch.rs`'s tests; a silent worker within range is the next);
//! - **a silent worker** (capacity 8, takes its frames, never answers): taken out of dispatch
//!   the same way, its frames go to `worker-1`, the session completes;
//! - **valid frames of unknown sessions and views**: well-formed frames of sessions the worker
//!   has no manifest of, and of views the session's manifest lacks, on `worker-1`'s keys, faster
//!   than it embeds. Before: they filled its first-come frame queue and the session's own frames
//!   were shed with them, dispatch after dispatch. Now: the worker hears the manifests; a known
//!   session's views go first and take the place of unknown ones, views no manifest has are
//!   never queued; the session completes;
//! - **the same, to a worker that missed the session's manifest** (it started after the
//!   manifest went out, as one whose link was down would). Before: the session's frames waited
//!   with the unknown ones and were shed with them. Now: at the session's second frame the
//!   worker asks camera-edge for the manifest, and the session's frames go first;
//! - **a worker answering in another feature space** (as `worker-2`: it answers every frame
//!   it is sent at once, with valid 8-value features of model `other`). Before: camera-edge
//!   took those answers, no feature space covered the session and it was never decided. Now:
//!   an answer outside the session's space (`--feature-space`, else the first answer taken's)
//!   is not taken, that worker gets no more frames of the session, its views go to `worker-1`;
//! - **a PNG bomb** (a ~200 KB PNG that declares 8192x8192) sent to a real ONNX worker. Before:
//!   decoded (about 1 s and 390 MB) and embedded. Now: refused from its header in milliseconds,
//!   with a rejection, and the worker's peak memory does not move.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use urs_bus::zenoh::Session;
use urs_bus::{publish, publish_bytes};
use urs_pki::Role;
use urs_protocol::{Frame, FrameRejected, ImageEncoding, Key};
use urs_tests::attack_cell::{vm_hwm_kib, AttackCell, CELL};
use urs_tests::model_options;

/// One cell at a time: the machine has two cores.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// How long a session of the small cell may take, attack included.
const SESSION: Duration = Duration::from_secs(40);

async fn finish(cell: &mut AttackCell) -> urs_tests::attack_cell::CameraRun {
    // Waiting blocks: in place, so the attacker's tasks keep running on the other threads.
    tokio::task::block_in_place(|| cell.finish_camera(SESSION))
}

fn assert_executed(cell: &AttackCell, run: &urs_tests::attack_cell::CameraRun, what: &str) {
    assert!(
        run.executed(),
        "{what}: the session did not execute: {:?} {} after {:?}\n--- camera\n{}\n--- worker\n{}\n--- consensus\n{}",
        run.status,
        run.report,
        run.elapsed,
        cell.log_tail("camera", 30),
        cell.log_tail("worker", 30),
        cell.log_tail("consensus", 20),
    );
}

/// Sends `n` tiny garbage messages on `worker`'s frame keys of session `sid` (real and
/// made-up views), pausing 10 ms every 50.
async fn garbage_frames(attacker: &Session, sid: &str, worker: &str, n: usize) {
    for i in 0..n {
        let key = Key::Frame {
            cell: CELL.into(),
            session: sid.into(),
            worker: worker.into(),
            object: (i % 6) as u32,
            view: (i % 2) as u32,
        };
        publish_bytes(attacker, &key.to_string(), vec![i as u8; 1 + i % 7])
            .await
            .unwrap();
        if i % 50 == 49 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}

/// The small cell (one at a time) and an attacker holding the camera's certificate.
async fn cell_and_camera_attacker(
    name: &str,
) -> (tokio::sync::MutexGuard<'static, ()>, AttackCell, Session) {
    let serial = SERIAL.lock().await;
    let cell = AttackCell::start(name, &[]);
    let attacker = cell.tls.client(CELL, Role::Camera, "cam0").await;
    (serial, cell, attacker)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn garbage_frames_neither_stall_the_worker_nor_delay_its_stop() {
    let (_serial, mut cell, attacker) = cell_and_camera_attacker("stall-garbage").await;
    let sid = "g1";
    cell.start_camera(sid, &[]);
    // 400 during the session (it starts once the roles are up), then a steady trickle.
    let started = Instant::now();
    garbage_frames(&attacker, sid, "worker-1", 400).await;
    let stop = Arc::new(AtomicBool::new(false));
    let trickle = {
        let (attacker, stop) = (attacker.clone(), stop.clone());
        tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                garbage_frames(&attacker, "g1", "worker-1", 50).await;
            }
        })
    };
    let run = finish(&mut cell).await;
    assert_executed(&cell, &run, "400 garbage frames");
    eprintln!(
        "garbage frames: session executed in {:.1} s ({} frames sent)",
        started.elapsed().as_secs_f64(),
        run.report["frames_sent"]
    );

    // Under a flood of garbage, the worker stops on SIGINT within a second.
    let flood = {
        let attacker = attacker.clone();
        tokio::spawn(async move {
            loop {
                garbage_frames(&attacker, "g2", "worker-1", 400).await;
            }
        })
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    let t = Instant::now();
    let status =
        tokio::task::block_in_place(|| cell.proc("worker").interrupt(Duration::from_secs(5)));
    let took = t.elapsed();
    flood.abort();
    stop.store(true, Ordering::Relaxed);
    trickle.abort();
    assert!(
        status.is_some_and(|s| s.success()),
        "the worker did not stop on SIGINT under a flood: {status:?}\n{}",
        cell.log_tail("worker", 20)
    );
    assert!(
        took < Duration::from_secs(1),
        "the worker took {took:?} to stop"
    );
    eprintln!(
        "worker stopped on SIGINT under a flood in {} ms",
        took.as_millis()
    );
}

/// A valid frame message (an 8x8 PNG) of `sid`'s `object`/`view` on `worker-1`'s key.
fn valid_frame(sid: &str, object: u32, view: u32, png: &[u8]) -> (String, Vec<u8>) {
    let key = Key::Frame {
        cell: CELL.into(),
        session: sid.into(),
        worker: "worker-1".into(),
        object,
        view,
    };
    let frame = urs_tests::messages::png_frame(sid, object, view, png);
    (key.to_string(), urs_protocol::encode(&frame).unwrap())
}

/// Valid frames on `worker-1`'s keys until `stop`, faster than the worker embeds: of sessions
/// with no manifest (each a new one, ids from `first` on), and (one in four) of views `sid`'s
/// manifest does not have.
fn unknown_frames(
    attacker: &Session,
    sid: &'static str,
    first: u32,
    stop: &Arc<AtomicBool>,
    sent: &Arc<AtomicUsize>,
) -> tokio::task::JoinHandle<()> {
    let (attacker, stop, sent) = (attacker.clone(), stop.clone(), sent.clone());
    let png = png_bomb(8);
    tokio::spawn(async move {
        let mut i = first;
        while !stop.load(Ordering::Relaxed) {
            let (key, body) = if i % 4 == 3 {
                valid_frame(sid, 100 + i % 50, 0, &png)
            } else {
                valid_frame(&format!("u{i}"), 0, 0, &png)
            };
            publish_bytes(&attacker, &key, body).await.unwrap();
            sent.fetch_add(1, Ordering::Relaxed);
            i = i.wrapping_add(1);
            if i.is_multiple_of(200) {
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        }
    })
}

/// The session's own frames were not shed for the attacker's: at most one dispatch more per
/// frame.
fn assert_not_crowded_out(cell: &AttackCell, run: &urs_tests::attack_cell::CameraRun) {
    let frames = cell.objects as u64 * 2;
    let dispatched = run.report["frames_sent"].as_u64().unwrap();
    assert!(
        dispatched <= 2 * frames,
        "{dispatched} dispatches for {frames} frames: the session's frames were shed\n{}",
        cell.log_tail("worker", 20)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn valid_frames_of_unknown_sessions_and_views_do_not_crowd_out_a_sessions_own() {
    let (_serial, mut cell, attacker) = cell_and_camera_attacker("stall-crowd").await;
    let sid = "crowd1";
    // From before the session starts to its end.
    let (stop, sent) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicUsize::new(0)),
    );
    let flood = unknown_frames(&attacker, sid, 0, &stop, &sent);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let started = Instant::now();
    cell.start_camera(sid, &[]);
    let run = finish(&mut cell).await;
    stop.store(true, Ordering::Relaxed);
    flood.await.unwrap();
    assert_executed(&cell, &run, "valid frames of unknown sessions and views");
    // The first-come queue needed 27 dispatches of 8 frames, and 13.9 s.
    assert_not_crowded_out(&cell, &run);
    eprintln!(
        "valid frames of unknown sessions and views: session executed in {:.1} s ({} frames sent \
         by camera-edge, {} by the attacker)",
        started.elapsed().as_secs_f64(),
        run.report["frames_sent"],
        sent.load(Ordering::Relaxed)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_that_missed_the_manifest_asks_for_it_and_is_not_crowded_out() {
    let serial = SERIAL.lock().await;
    let mut cell = AttackCell::start_without_worker("stall-missed");
    let attacker = cell.tls.client(CELL, Role::Camera, "cam0").await;
    let sid = "missed1";
    let (stop, sent) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicUsize::new(0)),
    );
    let floods = [
        unknown_frames(&attacker, sid, 0, &stop, &sent),
        // Session ids of its own.
        unknown_frames(&attacker, sid, 1 << 30, &stop, &sent),
    ];
    // The manifest goes out while no worker is up (camera-edge waits for one to dispatch); the
    // worker that comes afterwards has never heard it (as one whose link was down would not).
    cell.start_camera(sid, &[]);
    let deadline = Instant::now() + Duration::from_secs(20);
    while !cell.tls.log("camera").contains("manifest published") {
        assert!(
            Instant::now() < deadline,
            "no manifest\n{}",
            cell.log_tail("camera", 20)
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let started = Instant::now();
    cell.start_worker(&[]);
    let run = finish(&mut cell).await;
    stop.store(true, Ordering::Relaxed);
    for flood in floods {
        flood.await.unwrap();
    }
    eprintln!("camera-edge: {}", run.report);
    assert_executed(&cell, &run, "a worker that missed the manifest");
    assert_not_crowded_out(&cell, &run);
    let log = cell.tls.log("worker");
    assert!(
        log.contains("asked camera-edge for a manifest this worker missed"),
        "the worker did not ask for the manifest\n{}",
        cell.log_tail("worker", 20)
    );
    eprintln!(
        "a worker that missed the manifest: session executed {:.1} s after the worker started \
         ({} frames sent by camera-edge, {} by the attacker)",
        started.elapsed().as_secs_f64(),
        run.report["frames_sent"],
        sent.load(Ordering::Relaxed)
    );
    drop(serial);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn forged_rejections_for_views_the_manifest_lacks_are_no_acknowledgements() {
    let _serial = SERIAL.lock().await;
    let mut cell = AttackCell::start("stall-forged", &[]);
    let attacker = cell.tls.client(CELL, Role::Worker, "worker-2").await;
    let sid = "f1";
    cell.start_camera(sid, &[]);
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicUsize::new(0));
    let forger = {
        let (attacker, stop, sent) = (attacker.clone(), stop.clone(), sent.clone());
        tokio::spawn(async move {
            // From before the manifest to the session's end: every forged view, again and again.
            while !stop.load(Ordering::Relaxed) {
                for object in 100..140u32 {
                    for view in [0u32, 7] {
                        let r = FrameRejected {
                            session: "f1".into(),
                            object,
                            view,
                            worker: "worker-1".into(),
                            reason: "forged".into(),
                        };
                        let key = Key::FrameRejected {
                            cell: CELL.into(),
                            session: "f1".into(),
                            worker: Some("worker-1".into()),
                            object,
                            view,
                        };
                        let _ = publish(&attacker, &key, &r).await;
                        sent.fetch_add(1, Ordering::Relaxed);
                    }
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
    };
    let run = finish(&mut cell).await;
    stop.store(true, Ordering::Relaxed);
    forger.abort();
    assert_executed(&cell, &run, "forged rejections");
    let views = 2 * cell.objects as u64;
    assert!(
        run.report["frames_sent"].as_u64().unwrap() >= views,
        "every frame dispatched: {}",
        run.report
    );
    assert_eq!(
        run.report["rejected"],
        serde_json::json!([]),
        "{}",
        run.report
    );
    eprintln!(
        "forged rejections: {} sent, session executed in {:.1} s",
        sent.load(Ordering::Relaxed),
        run.elapsed.as_secs_f64()
    );
}

/// What keeps the silent worker up: its frame subscription and its token.
type Silent = (
    urs_bus::zenoh::pubsub::Subscriber<()>,
    urs_bus::zenoh::liveliness::LivelinessToken,
);

/// Declares `worker-2`'s token with `capacity` and counts the frames it is sent (it never
/// answers).
async fn silent_worker(attacker: &Session, capacity: u32) -> (Arc<AtomicUsize>, Silent) {
    let frames = Arc::new(AtomicUsize::new(0));
    let sub = {
        let frames = frames.clone();
        attacker
            .declare_subscriber(format!("urs/{CELL}/session/*/frame/worker-2/*/*"))
            .callback(move |_| {
                frames.fetch_add(1, Ordering::Relaxed);
            })
            .await
            .unwrap()
    };
    let token = attacker
        .liveliness()
        .declare_token(format!("urs/{CELL}/worker/worker-2/{capacity}"))
        .await
        .unwrap();
    (frames, (sub, token))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_ghost_token_with_an_absurd_capacity_does_not_draw_the_frames() {
    let _serial = SERIAL.lock().await;
    let mut cell = AttackCell::start("stall-ghost", &[]);
    let attacker = cell.tls.client(CELL, Role::Worker, "worker-2").await;
    let (drawn, _ghost) = silent_worker(&attacker, 4_000_000_000).await;
    cell.start_camera("h1", &["--ack-timeout-ms", "1500"]);
    let run = finish(&mut cell).await;
    assert_executed(&cell, &run, "a ghost token");
    let drawn = drawn.load(Ordering::Relaxed);
    let views = 2 * cell.objects;
    assert_eq!(drawn, 0, "the ghost drew {drawn} of {views} frames");
    // The router never forwards the token (Zenoh logs ACL denials at trace level only).
    let watcher = cell.tls.client(CELL, Role::Camera, "cam0").await;
    let tokens = urs_tests::live_tokens(
        &watcher,
        &format!("urs/{CELL}/worker/*/*"),
        Duration::from_secs(5),
    )
    .await;
    assert_eq!(tokens, [format!("urs/{CELL}/worker/worker-1/4")]);
    eprintln!(
        "ghost token: drew {drawn} of {views} frames; session executed in {:.1} s",
        run.elapsed.as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_silent_worker_is_taken_out_of_dispatch() {
    let _serial = SERIAL.lock().await;
    let mut cell = AttackCell::start("stall-silent", &[]);
    let attacker = cell.tls.client(CELL, Role::Worker, "worker-2").await;
    let (drawn, _silent) = silent_worker(&attacker, 8).await;
    cell.start_camera("q1", &["--ack-timeout-ms", "1500"]);
    let run = finish(&mut cell).await;
    assert_executed(&cell, &run, "a silent worker");
    let log = cell.tls.log("camera");
    assert!(
        log.contains("worker taken out of dispatch") && log.contains("worker-2"),
        "the silent worker is benched:\n{}",
        cell.log_tail("camera", 30)
    );
    let per_worker = &run.report["per_worker"];
    assert!(per_worker.get("worker-2").is_none(), "{per_worker}");
    eprintln!(
        "silent worker: took {} frames, benched; session executed in {:.1} s",
        drawn.load(Ordering::Relaxed),
        run.elapsed.as_secs_f64()
    );
}

/// What keeps the other-space worker up: its frame subscription, its token and the task that
/// answers.
type OtherSpace = (
    urs_bus::zenoh::pubsub::Subscriber<()>,
    urs_bus::zenoh::liveliness::LivelinessToken,
    tokio::task::JoinHandle<()>,
);

/// Declares `worker-2`'s token (capacity 8) and answers every frame it is sent, `delay` after
/// it comes, with valid features of another feature space (model `other`, 8 values): what a
/// worker with another model, or a peer holding a worker's certificate, would send. Counts the
/// frames it answered.
async fn other_space_worker(attacker: &Session, delay: Duration) -> (Arc<AtomicUsize>, OtherSpace) {
    let answered = Arc::new(AtomicUsize::new(0));
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<String>();
    let sub = attacker
        .declare_subscriber(format!("urs/{CELL}/session/*/frame/worker-2/*/*"))
        .callback(move |sample| {
            let _ = tx.send(sample.key_expr().as_str().to_string());
        })
        .await
        .unwrap();
    let task = {
        let (attacker, answered) = (attacker.clone(), answered.clone());
        tokio::spawn(async move {
            while let Some(key) = rx.recv().await {
                let Ok(Key::Frame {
                    session,
                    object,
                    view,
                    ..
                }) = Key::parse(&key)
                else {
                    continue;
                };
                tokio::time::sleep(delay).await;
                let f = urs_protocol::Features {
                    session: session.clone(),
                    object,
                    view,
                    model_id: "other".into(),
                    model_sha256: "00".into(),
                    dim: 8,
                    values: vec![0.5; 8],
                    worker: "worker-2".into(),
                    capture_ns: 0,
                    compute_us: 1,
                };
                let key = Key::Features {
                    cell: CELL.into(),
                    session,
                    worker: Some("worker-2".into()),
                    object,
                    view,
                };
                if publish(&attacker, &key, &f).await.is_ok() {
                    answered.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
    };
    let token = attacker
        .liveliness()
        .declare_token(format!("urs/{CELL}/worker/worker-2/8"))
        .await
        .unwrap();
    (answered, (sub, token, task))
}

/// Checks that `run` executed with `worker-1`'s features only, `worker-2` taken out for its
/// feature space after answering `answered` frames.
fn assert_other_space_out(
    cell: &AttackCell,
    run: &urs_tests::attack_cell::CameraRun,
    answered: usize,
    what: &str,
) {
    assert_executed(cell, run, what);
    assert!(
        answered >= 1,
        "{what}: worker-2 was sent no frame: {}",
        run.report
    );
    assert_eq!(
        run.report["wrong_space"],
        serde_json::json!(["worker-2"]),
        "{what}: {}",
        run.report
    );
    assert_eq!(
        run.report["feature_space"]["model_id"], "synthetic",
        "{what}: {}",
        run.report
    );
    let per_worker = &run.report["per_worker"];
    assert!(per_worker.get("worker-2").is_none(), "{what}: {per_worker}");
    assert_eq!(
        per_worker["worker-1"].as_u64(),
        Some(2 * cell.objects as u64),
        "{what}: every view from worker-1: {per_worker}"
    );
    assert!(
        cell.tls.log("camera").contains("another feature space"),
        "{what}: camera-edge says why:\n{}",
        cell.log_tail("camera", 30)
    );
}

/// A worker that is sent frames and answers them at once in another feature space than the one
/// the session declares (`--feature-space`). Before (session 15): camera-edge took its answers
/// for those views, no feature space covered the session, and it was never decided. Now: its
/// answers are not taken, it gets no more frames of the session, its views go to `worker-1`,
/// and the session executes.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_answering_in_another_feature_space_does_not_make_the_session_undecidable() {
    let _serial = SERIAL.lock().await;
    let mut cell = AttackCell::start("stall-space", &[]);
    let attacker = cell.tls.client(CELL, Role::Worker, "worker-2").await;
    let (answered, _other) = other_space_worker(&attacker, Duration::ZERO).await;
    cell.start_camera("sp1", &["--feature-space", "synthetic"]);
    let run = finish(&mut cell).await;
    let answered = answered.load(Ordering::Relaxed);
    assert_other_space_out(&cell, &run, answered, "a declared space");
    eprintln!(
        "another feature space, declared: worker-2 answered {answered} frame(s), taken out; session executed in {:.1} s",
        run.elapsed.as_secs_f64()
    );
}

/// The same without a declared space (a cell half upgraded to another model, say): the session's
/// space is the first answer's (here `worker-1`'s: the other answers 500 ms late), and the
/// worker in the other space is taken out the same way.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn without_a_declared_space_the_first_answer_taken_sets_it() {
    let _serial = SERIAL.lock().await;
    let mut cell = AttackCell::start("stall-pinned", &[]);
    let attacker = cell.tls.client(CELL, Role::Worker, "worker-2").await;
    let (answered, _other) = other_space_worker(&attacker, Duration::from_millis(500)).await;
    cell.start_camera("sp2", &[]);
    let run = finish(&mut cell).await;
    let answered = answered.load(Ordering::Relaxed);
    assert_other_space_out(&cell, &run, answered, "no declared space");
    eprintln!(
        "another feature space, undeclared: worker-2 answered {answered} frame(s), taken out; session executed in {:.1} s",
        run.elapsed.as_secs_f64()
    );
}

/// A PNG of `side`x`side` grey pixels (a few hundred KB for 8192).
fn png_bomb(side: u32) -> Vec<u8> {
    let img = image::GrayImage::new(side, side);
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_png_bomb_is_refused_fast_and_the_workers_memory_stays_flat() {
    let Some(model) = model_options() else { return };
    let _serial = SERIAL.lock().await;
    let tls =
        urs_tests::tls::TlsRouter::start("stall-bomb", urs_tests::tls::standard_site(&[CELL]));
    let dir = model.model_dir.clone().unwrap().display().to_string();
    let lib = model.ort_lib.clone().unwrap().display().to_string();
    tls.spawn_node(
        "worker",
        "inference-worker",
        CELL,
        Role::Worker,
        "worker-1",
        &[
            "--id",
            "worker-1",
            "--model-dir",
            &dir,
            "--ort-lib",
            &lib,
            "--batch",
            "1",
        ],
    );
    let worker = tls.take("worker");
    let pid = worker.child.id();
    let attacker = tls.client(CELL, Role::Camera, "cam0").await;
    let answers = Arc::new(std::sync::Mutex::new(Vec::<(Instant, String)>::new()));
    // The camera's certificate may follow features and rejections (the ACL's keys exactly).
    let mut subs = Vec::new();
    for kind in ["features", "rejected"] {
        let answers = answers.clone();
        subs.push(
            attacker
                .declare_subscriber(format!("urs/{CELL}/session/bomb/{kind}/*/*/*"))
                .callback(move |s| {
                    answers
                        .lock()
                        .unwrap()
                        .push((Instant::now(), s.key_expr().to_string()));
                })
                .await
                .unwrap(),
        );
    }
    // The worker is up (its token), and warm: one real view embedded first.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let replies = attacker
            .liveliness()
            .get(format!("urs/{CELL}/worker/worker-1/*"))
            .await
            .unwrap();
        if replies.recv_async().await.is_ok() {
            break;
        }
        assert!(Instant::now() < deadline, "the worker never came up");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let sample = std::fs::read_dir(urs_tests::sample_dir())
        .unwrap()
        .filter_map(Result::ok)
        .find(|e| e.path().is_dir())
        .unwrap()
        .path()
        .join("11.jpg");
    let jpeg = std::fs::read(sample).unwrap();
    let frame = |object: u32, encoding, data: Vec<u8>, side: u32| Frame {
        session: "bomb".into(),
        object,
        view: 0,
        capture_ns: 1,
        encoding,
        width: side,
        height: side,
        data,
        roi: None,
    };
    let key = |object: u32| Key::Frame {
        cell: CELL.into(),
        session: "bomb".into(),
        worker: "worker-1".into(),
        object,
        view: 0,
    };
    publish(
        &attacker,
        &key(0),
        &frame(0, ImageEncoding::Jpeg, jpeg, 640),
    )
    .await
    .unwrap();
    let wait_for = |what: &'static str| {
        let answers = answers.clone();
        async move {
            let deadline = Instant::now() + Duration::from_secs(60);
            loop {
                if let Some((t, _)) = answers
                    .lock()
                    .unwrap()
                    .iter()
                    .find(|(_, k)| k.contains(what))
                {
                    return *t;
                }
                assert!(Instant::now() < deadline, "no {what} in 60 s");
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        }
    };
    wait_for("features/worker-1/0/0").await;
    let before = vm_hwm_kib(pid).unwrap();
    let bomb = png_bomb(8192);
    let size = bomb.len();
    let sent = Instant::now();
    publish(
        &attacker,
        &key(1),
        &frame(1, ImageEncoding::Png, bomb, 8192),
    )
    .await
    .unwrap();
    let answered = wait_for("/1/0").await;
    let took = answered.duration_since(sent);
    let after = vm_hwm_kib(pid).unwrap();
    let keys: Vec<String> = answers
        .lock()
        .unwrap()
        .iter()
        .map(|(_, k)| k.clone())
        .collect();
    assert!(
        keys.iter().any(|k| k.ends_with("rejected/worker-1/1/0")),
        "the bomb is rejected: {keys:?}"
    );
    assert!(
        !keys.iter().any(|k| k.ends_with("features/worker-1/1/0")),
        "the bomb is not embedded: {keys:?}"
    );
    assert!(took < Duration::from_millis(1500), "refused in {took:?}");
    assert!(
        after.saturating_sub(before) < 32 * 1024,
        "the worker's peak memory went from {before} KiB to {after} KiB"
    );
    eprintln!(
        "png bomb ({size} bytes, 8192x8192): rejected in {} ms; worker VmHWM {before} -> {after} KiB",
        took.as_millis()
    );
    drop(worker);
}
