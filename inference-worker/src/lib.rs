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
//! for once more from camera-edge's buffer, with a `get` on its own frame key, before it is rejected.

pub mod config;
mod outbox;

use std::time::{Duration, Instant};

use tracing::{debug, info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{BusError, Clock, Counters, Shutdown};
use urs_embed::{Backend, EmbedError, EmbedInput};
use urs_protocol::keys::select;
use urs_protocol::{decode_keyed, Features, Frame, Inbound, InboundError, Key};

pub use config::{EffectiveConfig, WorkerConfig};
use outbox::Outbox;

/// The role this node announces its configuration under.
pub const ROLE: &str = "inference-worker";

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
}

struct Job {
    key: Key,
    frame: Frame,
    /// Already asked for again once: a second failure is final.
    refetched: bool,
}

/// Runs a worker until `shutdown`: announces its configuration and itself, takes its frames,
/// publishes features.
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
    let zerr = |op: &'static str, key: String| {
        move |e: urs_bus::zenoh::Error| {
            WorkerError::Bus(BusError::Zenoh {
                op,
                key,
                reason: e.to_string(),
            })
        }
    };
    let frames_key = select::frames_for_worker(&config.cell, &worker);
    let subscriber = session
        .declare_subscriber(&frames_key)
        .await
        .map_err(zerr("subscribe", frames_key.clone()))?;
    let token_key = Key::Worker {
        cell: config.cell.clone(),
        worker: worker.clone(),
        capacity: config.capacity,
    }
    .to_string();
    // The token is declared after the subscriber so no frame can be sent before we listen.
    let token = session
        .liveliness()
        .declare_token(&token_key)
        .await
        .map_err(zerr("liveliness token", token_key.clone()))?;
    info!(worker, model = %model_id, "inference worker ready on {frames_key}");

    let out = Outbox {
        session: &session,
        worker: &worker,
        counters: &counters,
        refetch_timeout: Duration::from_millis(config.refetch_timeout_ms),
    };
    let mut backend = Some(backend);
    let batch = config.batch.max(1);
    loop {
        let first = tokio::select! {
            _ = shutdown.wait() => break,
            s = subscriber.recv_async() => match s {
                Ok(s) => s,
                Err(_) => break,
            },
        };
        let mut samples = vec![first];
        while samples.len() < batch {
            match subscriber.try_recv() {
                Ok(Some(s)) => samples.push(s),
                _ => break,
            }
        }
        let mut jobs = Vec::new();
        for sample in samples {
            let key_text = sample.key_expr().as_str();
            let (key, reason) = match decode_keyed(key_text, &sample.payload().to_bytes()) {
                Ok((key @ Key::Frame { .. }, Inbound::Frame(frame))) => {
                    jobs.push(Job {
                        key,
                        frame,
                        refetched: false,
                    });
                    continue;
                }
                Err(InboundError::Decode { source, .. }) => {
                    (Key::parse(key_text), format!("malformed frame: {source}"))
                }
                Err(e @ InboundError::Mismatch { .. }) => (
                    Key::parse(key_text),
                    format!("frame contents do not match its key: {e}"),
                ),
                _ => {
                    counters.incr(counters::BAD_KEY);
                    warn!("ignoring a sample on {key_text}: not a frame key");
                    continue;
                }
            };
            let Ok(key @ Key::Frame { .. }) = key else {
                counters.incr(counters::BAD_KEY);
                continue;
            };
            counters.incr(counters::MALFORMED);
            warn!("{reason} on {key_text}");
            match out.refetch(&key).await {
                Some(frame) => jobs.push(Job {
                    key,
                    frame,
                    refetched: true,
                }),
                None => out.reject(&key, reason).await,
            }
        }
        // A frame whose image fails is asked for again once; the copy runs in a second pass.
        while !jobs.is_empty() {
            let Some(mut emb) = backend.take() else {
                break;
            };
            let started = Instant::now();
            // Decoding and the network are CPU-bound: off the async runtime.
            let (emb, done, results) = tokio::task::spawn_blocking(move || {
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
            })
            .await
            .map_err(WorkerError::Task)?;
            let per_frame_us = (started.elapsed().as_micros() as u64) / done.len().max(1) as u64;
            backend = Some(emb);
            let mut retry = Vec::new();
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
                            object: job.frame.object,
                            view: job.frame.view,
                        };
                        if out.publish(&key, &features).await {
                            counters.incr(counters::FEATURES);
                        }
                    }
                    Err(e) => {
                        // Another copy only helps if it differs from the one that failed.
                        if !job.refetched {
                            if let Some(frame) = out.refetch(&job.key).await {
                                if frame.data != job.frame.data
                                    || frame.encoding != job.frame.encoding
                                {
                                    retry.push(Job {
                                        key: job.key,
                                        frame,
                                        refetched: true,
                                    });
                                    continue;
                                }
                            }
                        }
                        counters.incr(counters::REJECTED);
                        warn!("rejecting {}: {e}", job.key);
                        out.reject(&job.key, e.to_string()).await;
                    }
                }
            }
            jobs = retry;
        }
        debug!(now_ns = clock.now_ns(), "batch done");
    }
    drop(token);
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
