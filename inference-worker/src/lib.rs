//! inference-worker: takes the frames assigned to it and publishes one feature vector per frame.
//! The embedding itself (decode, preprocess, the CNN through ONNX Runtime) is `urs-embed`; this
//! crate wires it to the bus.
//!
//! In: `urs/<cell>/session/*/frame/<worker>/<object>/<view>` ([`urs_protocol::Frame`]).
//! Out: `urs/<cell>/session/<s>/features/<object>/<view>` ([`urs_protocol::Features`]), or
//! `urs/<cell>/session/<s>/rejected/<object>/<view>` ([`urs_protocol::FrameRejected`]) for a frame
//! that cannot be used. Presence: the liveliness token `urs/<cell>/worker/<worker>/<capacity>`,
//! which camera-edge watches to dispatch frames and to re-dispatch those of a worker that vanished.
//! Configuration: `urs/<cell>/config/inference-worker/<worker>` ([`urs_protocol::NodeConfig`]), the
//! [`WorkerConfig`] with the model's feature space and sha256 ([`urs_embed::WorkerEmbedding`]).
//! A frame that arrives damaged (a message that does not decode, or an image that does not) is asked
//! for once more from camera-edge's buffer, with a `get` on its own frame key, before it is rejected;
//! the re-fetch runs off the frame path, rate-limited per session ([`REFETCH_PER_SEC`]), and the
//! frame queue is bounded in count and bytes, so garbage cannot stall the worker (see `intake`).
//! A session whose frames come before any manifest of it was heard (the worker started, or its
//! link came back, after the manifest went out) has its manifest asked for from camera-edge with
//! a `get` on `urs/<cell>/session/<s>/manifest`, rate-limited ([`LOOKUPS_PER_SEC`]).

pub mod config;
mod intake;
mod lookup;
mod outbox;
mod refetch;

use std::time::Instant;

use tracing::{debug, info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{BusError, Clock, Counters, Shutdown};
use urs_embed::{Backend, EmbedError, EmbedInput};
use urs_protocol::keys::select;
use urs_protocol::{Features, Inbound, Key};

pub use config::{EffectiveConfig, WorkerConfig};
pub use lookup::{LOOKUPS_PER_SEC, LOOKUP_RETRY, MIN_FRAMES as LOOKUP_MIN_FRAMES};
pub use refetch::{REFETCH_BURST, REFETCH_PER_SEC};

use intake::{Damaged, DamagedQueue, FrameQueue, Manifests};
use outbox::Outbox;

/// The role this node announces its configuration under.
pub const ROLE: &str = "inference-worker";

/// Damaged frames waiting for the re-fetch task at most (each a key and a reason, or a frame
/// whose image failed); more are shed.
pub const MAX_DAMAGED_QUEUED: usize = 16;

/// Errors of the inference worker.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The model or ONNX Runtime could not be loaded.
    #[error(transparent)]
    Embed(#[from] EmbedError),
    /// The worker id is not a valid key segment.
    #[error("worker id: {0}")]
    Id(#[source] urs_protocol::KeyError),
    /// The blocking inference task panicked or was cancelled.
    #[error("inference task failed: {0}")]
    Task(#[source] tokio::task::JoinError),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// Counter names of the worker (and `publish_retries` / `publish_failures` of the bus).
pub mod counters {
    /// Frames turned into features.
    pub const FEATURES: &str = "features_published";
    /// Frames whose message could not be decoded.
    pub const MALFORMED: &str = "frames_malformed";
    /// Frames whose image could not be decoded or run.
    pub const REJECTED: &str = "frames_rejected";
    /// Samples on the frame key that are not frames of a known layout.
    pub const BAD_KEY: &str = "frames_bad_key";
    /// Damaged frames camera-edge sent again on request.
    pub const REFETCHED: &str = "frames_refetched";
    /// Frames shed because the frame queue was full (in count or bytes).
    pub const FRAMES_SHED: &str = "frames_shed";
    /// Frames of a view their session's manifest does not have: never queued.
    pub const NOT_IN_MANIFEST: &str = "frames_not_in_manifest";
    /// Frames whose key already waited in the queue: the copy adds nothing.
    pub const DUPLICATE: &str = "frames_duplicate";
    /// Manifests heard (each session's first is kept, to rank its frames).
    pub const MANIFESTS: &str = "manifests_heard";
    /// Manifests heard that declare another feature space than this worker's model (and
    /// recipe): a misconfigured cell, whose answers camera-edge does not take.
    pub const OTHER_SPACE: &str = "manifests_of_another_feature_space";
    /// Damaged frames shed because the re-fetch task's queue was full.
    pub const DAMAGED_SHED: &str = "damaged_frames_shed";
    /// Damaged frames not asked for again: their session was over its re-fetch rate.
    pub const REFETCH_LIMITED: &str = "refetches_rate_limited";
    /// Manifests asked for from camera-edge: frames came of a session the worker had heard no
    /// manifest of (it started, or its link came back, after the manifest went out).
    pub const MANIFEST_LOOKUPS: &str = "manifest_lookups";
    /// Manifests asked for and received.
    pub const MANIFESTS_LOOKED_UP: &str = "manifests_looked_up";
    /// Manifests asked for that nobody served in time (a made-up session, or a session over).
    pub const LOOKUPS_UNANSWERED: &str = "manifest_lookups_unanswered";
    /// Sessions dropped from the lookup candidates, which were full.
    pub const LOOKUP_CANDIDATES_SHED: &str = "manifest_lookup_candidates_shed";
}

/// Runs a worker until `shutdown`: announces its configuration and itself, takes its frames,
/// publishes features. Frames are sorted as they arrive ([`intake`]): those that decode queue
/// for the network (at most [`WorkerConfig::queue_frames`] and [`WorkerConfig::queue_bytes`]),
/// damaged ones go to the re-fetch task, so garbage can neither stall the worker nor delay its
/// stop: `shutdown` is honoured between batches and while one runs.
pub async fn run(
    session: Session,
    config: WorkerConfig,
    backend: Backend,
    clock: std::sync::Arc<dyn Clock>,
    counters: Counters,
    mut shutdown: Shutdown,
) -> Result<(), WorkerError> {
    let worker = config.worker_id();
    urs_protocol::keys::validate_id("worker", &worker).map_err(WorkerError::Id)?;
    let (model_id, model_sha256) = (backend.model_id(), backend.model_sha256());
    let effective = WorkerConfig {
        id: Some(worker.clone()),
        ..config.clone()
    };
    let _announced = urs_bus::announce_config(
        &session,
        &config.cell,
        ROLE,
        &worker,
        &EffectiveConfig {
            config: &effective,
            model_id: model_id.clone(),
            model_sha256: model_sha256.clone(),
        },
        &counters,
    )
    .await?;
    // The manifests heard rank the frames: a known session's views first, views no manifest
    // has never (see `intake`). Subscribed before the frames, so a session's manifest is heard
    // before its frames.
    let manifests = Manifests::default();
    let manifests_key = select::manifests(&config.cell);
    let _manifest_subscriber = {
        let (manifests, counters) = (manifests.clone(), counters.clone());
        let (own_id, own_sha) = (model_id.clone(), model_sha256.clone());
        session
            .declare_subscriber(&manifests_key)
            .callback(move |sample| {
                if let Ok((_, Inbound::Manifest(m))) = urs_protocol::decode_keyed(
                    sample.key_expr().as_str(),
                    &sample.payload().to_bytes(),
                ) {
                    counters.incr(counters::MANIFESTS);
                    if let Some(space) = &m.feature_space {
                        let ours = space.model_id == own_id
                            && space.model_sha256.as_ref().is_none_or(|s| *s == own_sha);
                        if !ours {
                            counters.incr(counters::OTHER_SPACE);
                            let n = counters.get(counters::OTHER_SPACE);
                            if n == 1 || n.is_multiple_of(1000) {
                                warn!(
                                    session = m.session,
                                    declared = %space,
                                    model = own_id,
                                    sessions = n,
                                    "a session declares another feature space than this worker's: camera-edge will not take its answers"
                                );
                            }
                        }
                    }
                    manifests.insert(&m);
                }
            })
            .await
            .map_err(BusError::zenoh("subscribe", manifests_key.clone()))?
    };
    // A session whose frames come with no manifest heard: asked for (see `lookup`).
    let lookups = lookup::Lookups::new(clock.clone());
    let (frames, mut queue) = FrameQueue::new(
        config.queue_frames,
        config.queue_bytes,
        manifests.clone(),
        lookups.clone(),
        counters.clone(),
    );
    let (damaged, damaged_rx) = DamagedQueue::new(MAX_DAMAGED_QUEUED, counters.clone());
    let frames_key = select::frames_for_worker(&config.cell, &worker);
    let subscriber = {
        let (frames, damaged, counters) = (frames.clone(), damaged.clone(), counters.clone());
        session
            .declare_subscriber(&frames_key)
            .callback(move |sample| {
                intake::on_sample(
                    sample.key_expr().as_str(),
                    &sample.payload().to_bytes(),
                    &frames,
                    &damaged,
                    &counters,
                )
            })
            .await
            .map_err(BusError::zenoh("subscribe", frames_key.clone()))?
    };
    let out = Outbox {
        session: session.clone(),
        worker: worker.clone(),
        counters: counters.clone(),
        refetch_timeout: std::time::Duration::from_millis(config.refetch_timeout_ms),
    };
    let refetcher = tokio::spawn(refetch::run(
        damaged_rx,
        out.clone(),
        frames.clone(),
        clock.clone(),
        counters.clone(),
    ));
    let looker = tokio::spawn(lookup::run(
        lookups,
        session.clone(),
        config.cell.clone(),
        manifests,
        frames.clone(),
        std::time::Duration::from_millis(config.refetch_timeout_ms.max(100)),
        counters.clone(),
    ));
    let capacity = config
        .capacity
        .clamp(1, urs_protocol::limits::MAX_WORKER_CAPACITY);
    if capacity != config.capacity {
        warn!(
            asked = config.capacity,
            announced = capacity,
            "capacity out of 1..={}: announcing {capacity}",
            urs_protocol::limits::MAX_WORKER_CAPACITY
        );
    }
    let token_key = Key::Worker {
        cell: config.cell.clone(),
        worker: worker.clone(),
        capacity,
    }
    .to_string();
    // The token is declared after the subscriber so no frame can be sent before we listen.
    let token = session
        .liveliness()
        .declare_token(&token_key)
        .await
        .map_err(BusError::zenoh("liveliness token", token_key.clone()))?;
    info!(worker, model = %model_id, "inference worker ready on {frames_key}");

    let mut backend = Some(backend);
    let batch = config.batch.max(1);
    'frames: loop {
        let first = tokio::select! {
            _ = shutdown.wait() => break,
            j = queue.recv() => j,
        };
        let mut jobs = vec![first];
        while jobs.len() < batch {
            match queue.try_recv() {
                Some(j) => jobs.push(j),
                None => break,
            }
        }
        let Some(mut emb) = backend.take() else {
            break;
        };
        let started = Instant::now();
        // Decoding and the network are CPU-bound: off the async runtime.
        let task = tokio::task::spawn_blocking(move || {
            let images: Vec<EmbedInput<'_>> = jobs
                .iter()
                .map(|j| EmbedInput {
                    data: j.frame.data.as_slice(),
                    encoding: j.frame.encoding,
                    roi: j.frame.roi,
                })
                .collect();
            let results = emb.embed(&images);
            (emb, jobs, results)
        });
        let (emb, done, results) = tokio::select! {
            // A stop does not wait for the batch (its thread finishes on its own).
            _ = shutdown.wait() => break 'frames,
            r = task => r.map_err(WorkerError::Task)?,
        };
        let per_frame_us = (started.elapsed().as_micros() as u64) / done.len().max(1) as u64;
        backend = Some(emb);
        for (job, result) in done.into_iter().zip(results) {
            match result {
                Ok(values) => {
                    let features = Features {
                        session: job.frame.session.clone(),
                        object: job.frame.object,
                        view: job.frame.view,
                        model_id: model_id.clone(),
                        model_sha256: model_sha256.clone(),
                        dim: values.len() as u32,
                        values,
                        worker: worker.clone(),
                        capture_ns: job.frame.capture_ns,
                        compute_us: per_frame_us,
                    };
                    let key = Key::Features {
                        cell: job.key.cell().to_string(),
                        session: job.frame.session,
                        worker: Some(features.worker.clone()),
                        object: job.frame.object,
                        view: job.frame.view,
                    };
                    if out.publish(&key, &features).await {
                        counters.incr(counters::FEATURES);
                    }
                }
                // Another copy only helps if it differs from the one that failed: asked for
                // once, by the re-fetch task.
                Err(e) if !job.refetched => {
                    warn!("{}: {e}; asking camera-edge for it again", job.key);
                    let d = Damaged {
                        key: job.key.clone(),
                        reason: urs_protocol::limits::clip_text(e.to_string()),
                        failed_data: Some(job.frame.data),
                    };
                    if !damaged.offer(d) {
                        counters.incr(counters::REJECTED);
                        out.reject(&job.key, e.to_string()).await;
                    }
                }
                Err(e) => {
                    counters.incr(counters::REJECTED);
                    warn!("rejecting {}: {e}", job.key);
                    out.reject(&job.key, e.to_string()).await;
                }
            }
        }
        debug!(now_ns = clock.now_ns(), "batch done");
    }
    drop(token);
    drop(subscriber);
    refetcher.abort();
    looker.abort();
    info!(worker, "inference worker stopped");
    Ok(())
}

/// Loads the model, opens a Zenoh session and runs a worker until `shutdown`: what
/// `urs node inference-worker` does.
pub async fn serve(
    bus: &urs_bus::BusConfig,
    config: WorkerConfig,
    shutdown: Shutdown,
) -> Result<(), WorkerError> {
    // Reading and hashing the model file and loading ONNX Runtime block: off the async runtime.
    let loading = config.clone();
    let backend = tokio::task::spawn_blocking(move || loading.load_backend())
        .await
        .map_err(WorkerError::Task)??;
    let session = urs_bus::open(bus).await?;
    run(
        session,
        config,
        backend,
        std::sync::Arc::new(urs_bus::SystemClock),
        Counters::default(),
        shutdown,
    )
    .await
}
