//! inference-worker: takes the frames assigned to it, decodes and preprocesses them, runs the CNN
//! through ONNX Runtime and publishes one feature vector per frame.
//!
//! In: `urs/<cell>/session/*/frame/<worker>/<object>/<view>` ([`urs_protocol::Frame`]).
//! Out: `urs/<cell>/session/<s>/features/<object>/<view>` ([`urs_protocol::Features`]), or
//! `urs/<cell>/session/<s>/rejected/<object>/<view>` ([`urs_protocol::FrameRejected`]) for a frame
//! that cannot be used. Presence: the liveliness token `urs/<cell>/worker/<worker>/<capacity>`,
//! which camera-edge watches to dispatch frames and to re-dispatch those of a worker that vanished.
//! A frame that arrives damaged (a message that does not decode, or an image that does not) is asked
//! for once more from camera-edge's buffer, with a `get` on its own frame key, before it is rejected.

pub mod backend;
pub mod embedder;
pub mod model;
pub mod preprocess;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use tracing::{debug, info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{publish, BusError, Clock, Counters, Shutdown};
use urs_protocol::keys::select;
use urs_protocol::{decode, Features, Frame, FrameRejected, Key};

pub use backend::{Backend, BackendKind, Synthetic};
pub use embedder::{ort_environment, EmbedInput, Embedder, Recipe};
pub use model::{
    default_model_dir, find_onnxruntime, onnxruntime_in_venv, ModelSpec, ResolvedModel,
};
pub use preprocess::{Crop, Preprocessor};

/// Errors of the inference worker.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The model manifest or file is missing or wrong.
    #[error("model {path}: {reason}")]
    Model { path: PathBuf, reason: String },
    /// ONNX Runtime failed.
    #[error("onnx runtime: {0}")]
    Runtime(String),
    /// An image could not be decoded or resized.
    #[error("image: {0}")]
    Image(String),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// Options of a worker.
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerArgs {
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// Worker id, unique in the cell (default: worker-<pid>).
    #[arg(long)]
    pub id: Option<String>,
    /// Model id: `<model-dir>/<id>.json` is its manifest.
    #[arg(long, default_value = "efficientnet_lite2_300")]
    pub model: String,
    /// Average the features of each image and of its mirror image (twice the inference).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub flip: bool,
    /// Power-normalise every feature vector (signed square root of each component, before L2).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub sqrt: bool,
    /// Scale every feature vector to unit length.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub l2: bool,
    /// Folder of model manifests (default: $URS_MODEL_DIR or ./models).
    #[arg(long)]
    pub model_dir: Option<PathBuf>,
    /// ONNX Runtime shared library (default: $ORT_DYLIB_PATH or the one in ./.venv).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Largest batch run through the network at once.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Frames this worker accepts in flight (announced to camera-edge).
    #[arg(long, default_value_t = 8)]
    pub capacity: u32,
    /// Backend: the ONNX model, or a synthetic one for benchmarking dispatch.
    #[arg(long, value_enum, default_value_t = BackendKind::Onnx)]
    pub backend: BackendKind,
    /// Synthetic backend: time each frame takes, milliseconds.
    #[arg(long, default_value_t = 20)]
    pub hold_ms: u64,
    /// Synthetic backend: feature dimension.
    #[arg(long, default_value_t = 64)]
    pub synthetic_dim: usize,
    /// How long to wait for camera-edge to send a damaged frame again, milliseconds (0: reject a
    /// damaged frame at once).
    #[arg(long, default_value_t = 1000)]
    pub refetch_timeout_ms: u64,
}

impl WorkerArgs {
    /// The worker id, defaulted from the process id.
    pub fn worker_id(&self) -> String {
        self.id
            .clone()
            .unwrap_or_else(|| format!("worker-{}", std::process::id()))
    }

    /// The backend these options name (loads the model for ONNX).
    pub fn load_backend(&self) -> Result<Backend, WorkerError> {
        match self.backend {
            BackendKind::Onnx => Ok(self.load_embedder()?.into()),
            BackendKind::Synthetic => Ok(Backend::Synthetic(Synthetic {
                hold: std::time::Duration::from_millis(self.hold_ms),
                dim: self
                    .synthetic_dim
                    .clamp(1, urs_protocol::limits::MAX_FEATURE_DIM),
            })),
        }
    }

    /// Loads the model and ONNX Runtime these options name.
    pub fn load_embedder(&self) -> Result<Embedder, WorkerError> {
        let dir = self.model_dir.clone().unwrap_or_else(default_model_dir);
        let model = ResolvedModel::find(&dir, &self.model)?;
        let lib = find_onnxruntime(self.ort_lib.as_deref())?;
        let env = ort_environment(&lib)?;
        Ok(Embedder::new(&env, model, self.threads)?.with_recipe(self.recipe()))
    }

    /// The recipe these options name.
    pub fn recipe(&self) -> Recipe {
        Recipe {
            flip: self.flip,
            sqrt: self.sqrt,
            l2: self.l2,
        }
    }
}

/// Counter names of the worker.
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

/// Runs a worker until `shutdown`: announces itself, takes its frames, publishes features.
pub async fn run(
    session: Session,
    args: WorkerArgs,
    backend: Backend,
    clock: std::sync::Arc<dyn Clock>,
    counters: Counters,
    mut shutdown: Shutdown,
) -> Result<(), WorkerError> {
    let worker = args.worker_id();
    urs_protocol::keys::validate_id("worker", &worker)
        .map_err(|e| WorkerError::Runtime(e.to_string()))?;
    let zerr = |op: &'static str, key: String| {
        move |e: urs_bus::zenoh::Error| {
            WorkerError::Bus(BusError::Zenoh {
                op,
                key,
                reason: e.to_string(),
            })
        }
    };
    let frames_key = select::frames_for_worker(&args.cell, &worker);
    let subscriber = session
        .declare_subscriber(&frames_key)
        .await
        .map_err(zerr("subscribe", frames_key.clone()))?;
    let token_key = Key::Worker {
        cell: args.cell.clone(),
        worker: worker.clone(),
        capacity: args.capacity,
    }
    .to_string();
    // The token is declared after the subscriber so no frame can be sent before we listen.
    let token = session
        .liveliness()
        .declare_token(&token_key)
        .await
        .map_err(zerr("liveliness token", token_key.clone()))?;
    info!(worker, model = %backend.model_id(), "inference worker ready on {frames_key}");
    let (model_id, model_sha256) = (backend.model_id(), backend.model_sha256());

    let mut backend = Some(backend);
    let batch = args.batch.max(1);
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
        let refetch_timeout = Duration::from_millis(args.refetch_timeout_ms);
        let mut jobs = Vec::new();
        for sample in samples {
            let key_text = sample.key_expr().as_str().to_string();
            let key = match Key::parse(&key_text) {
                Ok(k @ Key::Frame { .. }) => k,
                _ => {
                    counters.incr(counters::BAD_KEY);
                    warn!("ignoring a sample on {key_text}: not a frame key");
                    continue;
                }
            };
            let reason = match decode::<Frame>(&sample.payload().to_bytes()) {
                Ok(frame) if frame_matches_key(&frame, &key) => {
                    jobs.push(Job {
                        key,
                        frame,
                        refetched: false,
                    });
                    continue;
                }
                Ok(_) => "frame contents do not match its key".to_string(),
                Err(e) => format!("malformed frame: {e}"),
            };
            counters.incr(counters::MALFORMED);
            warn!("{reason} on {key_text}");
            match refetch(&session, &key, refetch_timeout, &counters).await {
                Some(frame) => jobs.push(Job {
                    key,
                    frame,
                    refetched: true,
                }),
                None => reject(&session, &key, &worker, reason).await,
            }
        }
        // A frame whose image fails is asked for again once; the copy runs in a second pass.
        while !jobs.is_empty() {
            let Some(mut emb) = backend.take() else {
                break;
            };
            let started = Instant::now();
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
            .map_err(|e| WorkerError::Runtime(format!("inference task failed: {e}")))?;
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
                        match publish(&session, &key, &features).await {
                            Ok(()) => counters.incr(counters::FEATURES),
                            Err(e) => warn!("cannot publish {key}: {e}"),
                        }
                    }
                    Err(e) => {
                        if !job.refetched {
                            // Another copy only helps if it differs from the one that failed.
                            if let Some(frame) =
                                refetch(&session, &job.key, refetch_timeout, &counters).await
                            {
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
                        reject(&session, &job.key, &worker, e.to_string()).await;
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

/// Asks camera-edge once for `key`'s frame again (it keeps the frames of a running session); `None`
/// when refetching is off, nobody answers in `timeout`, or the answer is no usable frame.
async fn refetch(
    session: &Session,
    key: &Key,
    timeout: Duration,
    counters: &Counters,
) -> Option<Frame> {
    if timeout.is_zero() {
        return None;
    }
    let selector = key.to_string();
    let replies = match session.get(&selector).timeout(timeout).await {
        Ok(r) => r,
        Err(e) => {
            warn!("asking again for {selector}: {e}");
            return None;
        }
    };
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else {
            continue;
        };
        match decode::<Frame>(&sample.payload().to_bytes()) {
            Ok(frame) if frame_matches_key(&frame, key) => {
                counters.incr(counters::REFETCHED);
                info!("{selector}: got the frame again from camera-edge");
                return Some(frame);
            }
            Ok(_) => warn!("{selector}: the frame sent again does not match its key"),
            Err(e) => warn!("{selector}: the frame sent again is malformed too: {e}"),
        }
    }
    warn!("{selector}: nobody sent the frame again");
    None
}

fn frame_matches_key(frame: &Frame, key: &Key) -> bool {
    matches!(key, Key::Frame { session, object, view, .. }
        if *session == frame.session && *object == frame.object && *view == frame.view)
}

/// Tells camera-edge and consensus that a frame cannot be used, so it is neither retried forever
/// nor waited for.
async fn reject(session: &Session, frame_key: &Key, worker: &str, reason: String) {
    let Key::Frame {
        cell,
        session: sid,
        object,
        view,
        ..
    } = frame_key
    else {
        return;
    };
    let reason = urs_protocol::limits::clip_text(reason);
    let msg = FrameRejected {
        session: sid.clone(),
        object: *object,
        view: *view,
        worker: worker.to_string(),
        reason,
    };
    let key = Key::FrameRejected {
        cell: cell.clone(),
        session: sid.clone(),
        object: *object,
        view: *view,
    };
    if let Err(e) = publish(session, &key, &msg).await {
        warn!("cannot publish {key}: {e}");
    }
}

/// Loads the model, opens a Zenoh session and runs a worker until `shutdown`: what the
/// `urs-inference-worker` binary and `urs node inference-worker` do.
pub async fn serve(
    bus: &urs_bus::BusConfig,
    args: WorkerArgs,
    shutdown: Shutdown,
) -> Result<(), WorkerError> {
    let backend = args.load_backend()?;
    let session = urs_bus::open(bus).await?;
    run(
        session,
        args,
        backend,
        std::sync::Arc::new(urs_bus::SystemClock),
        Counters::default(),
        shutdown,
    )
    .await
}
