//! camera-edge: turns the views of the objects in front of a camera into a sorting session.
//!
//! Out: `urs/<cell>/session/<s>/manifest` ([`urs_protocol::SessionManifest`]), then every view as a
//! [`urs_protocol::Frame`] on `urs/<cell>/session/<s>/frame/<worker>/<object>/<view>`.
//! In: the liveliness tokens of the workers (`urs/<cell>/worker/<id>/<capacity>`) and, as
//! acknowledgements, the session's features and rejections.
//!
//! Zenoh has no work queue, so camera-edge is the dispatcher: each frame goes to one live worker
//! with free capacity; it stays in camera-edge's buffer until its features (or a rejection) come
//! back, and goes to another worker when its worker's token disappears or the ack times out.
//! Several camera-edges can share the same workers: each bounds its own in-flight frames.

pub mod calibration;
pub mod camera;
pub mod locate;
pub mod plan;
pub mod source;
pub mod viewpoints;

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tracing::{debug, info, warn};
use urs_bus::zenoh::sample::SampleKind;
use urs_bus::zenoh::Session;
use urs_bus::{publish, BusError, Clock, Counters};
use urs_protocol::keys::select;
use urs_protocol::{
    decode, ClusteringSpec, Features, Frame, FrameRejected, Key, LinkageName, Method, ObjectSpec,
    Pose, SessionManifest, ViewRef,
};

pub use calibration::{Calibration, CalibrationError};
pub use locate::{locate, Background, LocateError, LocateParams, Located};
pub use source::{bundled_sample_dir, load_folder, Layout, SourceObject, ViewImage};

/// Errors of camera-edge.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The image source cannot be read.
    #[error("source: {0}")]
    Source(String),
    /// The session cannot be built from the options given.
    #[error("session: {0}")]
    Session(String),
    /// No worker appeared, or the frames could not all be processed in time.
    #[error("dispatch: {0}")]
    Dispatch(String),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// Where the objects lie on the infeed table, until localisation gives real poses: a grid, row
/// by row, in the arm's base frame.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct GridLayout {
    /// x of the first object, metres.
    #[arg(long, default_value_t = 0.35)]
    pub grid_x_m: f64,
    /// y of the first object, metres.
    #[arg(long, default_value_t = -0.30)]
    pub grid_y_m: f64,
    /// Distance between neighbours, metres.
    #[arg(long, default_value_t = 0.10)]
    pub grid_pitch_m: f64,
    /// Objects per row.
    #[arg(long, default_value_t = 7)]
    pub grid_columns: u32,
}

impl GridLayout {
    /// The pick pose of the i-th object.
    pub fn pose(&self, i: u32) -> Pose {
        let cols = self.grid_columns.max(1);
        Pose {
            x_m: self.grid_x_m + self.grid_pitch_m * f64::from(i / cols),
            y_m: self.grid_y_m + self.grid_pitch_m * f64::from(i % cols),
            z_m: 0.0,
            yaw_rad: 0.0,
        }
    }
}

/// Where the manifest's pick poses come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum PoseSource {
    /// The grid of [`GridLayout`] (no image is looked at).
    #[default]
    Grid,
    /// Localisation of each object in its first view, mapped to the table by `--calibration`.
    Located,
}

/// What localisation compares a view with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum BackgroundArg {
    /// The per-pixel median of the session's first views (the empty table, when the objects
    /// lie in different places); the border model when fewer than 3 views share a size.
    #[default]
    Median,
    /// The border of each view.
    Border,
}

/// Options of the pick poses.
#[derive(Debug, Clone, clap::Args)]
pub struct PoseArgs {
    /// Where pick poses come from: the grid, or localisation of each object's first view.
    #[arg(long = "poses", value_enum, default_value_t = PoseSource::Grid)]
    pub pose_source: PoseSource,
    /// Camera-to-table calibration (JSON, see `calibration`), needed by `--poses located`.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Height of the table surface in the base frame (the z of located poses), metres.
    #[arg(long, default_value_t = 0.0)]
    pub table_z_m: f64,
    /// Background model of localisation.
    #[arg(long, value_enum, default_value_t = BackgroundArg::Median)]
    pub locate_background: BackgroundArg,
    /// A picture of the empty table from the camera (overrides `--locate-background`).
    #[arg(long)]
    pub background_image: Option<PathBuf>,
}

impl PoseArgs {
    /// The picture of the empty table of `--background-image`, if given.
    pub fn background(&self) -> Result<Option<image::RgbImage>, CameraError> {
        match &self.background_image {
            Some(p) => {
                Ok(Some(image::open(p).map(|i| i.into_rgb8()).map_err(
                    |e| CameraError::Source(format!("{}: {e}", p.display())),
                )?))
            }
            None => Ok(None),
        }
    }
}

/// Where the views of a session come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum PlanArg {
    /// A folder of images (`--source`).
    #[default]
    Folder,
    /// One capture of the table by a fixed overhead `--camera`, segmented into its objects
    /// (against `--background-image`, else the table's uniform border colour): one view each,
    /// posed through `--calibration`.
    Overhead,
    /// A `--camera` on the arm, taken to every viewpoint of `--viewpoints` for every object.
    ArmMounted,
}

/// Options of a camera-edge session.
#[derive(Debug, Clone, clap::Args)]
pub struct CameraArgs {
    /// Where the views come from.
    #[arg(long, value_enum, default_value_t = PlanArg::Folder)]
    pub plan: PlanArg,
    /// The camera of the overhead and arm-mounted plans: a settings file (`.json`, see
    /// `deploy/camera.example.json`) or a device (an Aravis id or IP address, `/dev/videoN`, an
    /// image file or a folder of images).
    #[arg(long)]
    pub camera: Option<String>,
    /// The viewpoints of the arm-mounted plan (JSON, see `viewpoints::ViewpointPlan`).
    #[arg(long)]
    pub viewpoints: Option<PathBuf>,
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// Session id (default: `s<unix-ms>`).
    #[arg(long)]
    pub session: Option<String>,
    /// Folder of images (default: the bundled sample).
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// Layout of the folder.
    #[arg(long, value_enum, default_value_t = Layout::Auto)]
    pub layout: Layout,
    /// Keep at most this many views per object (1 = single-view session).
    #[arg(long)]
    pub views: Option<usize>,
    /// Shrink views whose longer side exceeds this many pixels (re-encoded as JPEG).
    #[arg(long)]
    pub max_side: Option<u32>,
    /// Number of bins k (default: the number of distinct labels, when the layout gives them).
    #[arg(long)]
    pub bins: Option<u32>,
    /// Seed of the session's random choices (MVEC's view draws).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Clustering method.
    #[arg(long, value_enum, default_value_t = MethodArg::Auto)]
    pub method: MethodArg,
    /// Linkage of single-view clustering (ward, average, complete, single).
    #[arg(long, default_value = "ward")]
    pub linkage: LinkageName,
    /// Linkage of the MVEC consensus on 1 - co-association.
    #[arg(long, default_value = "ward")]
    pub consensus_linkage: LinkageName,
    /// MVEC partitions N.
    #[arg(long, default_value_t = 1000)]
    pub partitions: u32,
    /// Where objects lie.
    #[command(flatten)]
    pub grid: GridLayout,
    /// Where the pick poses come from.
    #[command(flatten)]
    pub poses: PoseArgs,
    /// Send every view with the square region around its object (15 % margin), found against the
    /// background of `--background-image` or `--locate-background`: workers embed that region
    /// only. A view where no object is found goes whole.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub object_crop: bool,
    /// A frame not acknowledged after this long goes to another worker, milliseconds.
    #[arg(long, default_value_t = 10_000)]
    pub ack_timeout_ms: u64,
    /// Dispatches of one frame before the session gives up on it.
    #[arg(long, default_value_t = 5)]
    pub max_attempts: u32,
    /// Give up when no worker is alive for this long, milliseconds.
    #[arg(long, default_value_t = 30_000)]
    pub worker_wait_ms: u64,
    /// After the last acknowledgement, wait this long for the session's decision (or error),
    /// serving the session's state to a consensus that restarts meanwhile, milliseconds
    /// (0: return at once).
    #[arg(long, default_value_t = 60_000)]
    pub decision_wait_ms: u64,
    /// Node roles that must be present before the manifest is published (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "consensus,arm-bridge")]
    pub require: Vec<String>,
    /// Most bytes of frames camera-edge holds for a session, MiB. Every frame stays in its buffer
    /// until a worker's features or rejection acknowledge it, to be re-sent to another worker when
    /// its worker is lost or does not answer; a session whose frames would not fit is refused
    /// before anything is published.
    #[arg(long, default_value_t = 1024)]
    pub max_buffer_mb: u64,
    /// Print the connected cameras (GigE Vision, V4L2), one per line, and exit.
    #[arg(long)]
    pub list_cameras: bool,
}

/// Clustering method, as a command-line value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    /// MVEC with several views per object, single view otherwise.
    Auto,
    /// One view per object.
    SingleView,
    /// Multi-view ensemble clustering.
    Mvec,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Auto => Method::Auto,
            MethodArg::SingleView => Method::SingleView,
            MethodArg::Mvec => Method::Mvec,
        }
    }
}

/// A session ready to publish: its manifest and the encoded frames of every view.
#[derive(Debug, Clone)]
pub struct PreparedSession {
    /// The manifest.
    pub manifest: SessionManifest,
    /// The frames, by (object, view).
    pub frames: BTreeMap<ViewRef, Frame>,
    /// With `--poses located`: what localisation found in each object's first view, by object
    /// (an object it failed on keeps its grid pose and has no entry). Empty otherwise.
    pub located: BTreeMap<u32, Located>,
    /// Views sent with an object region (`--object-crop`).
    pub cropped_views: usize,
}

fn decode_rgb(v: &ViewImage) -> Result<image::RgbImage, String> {
    let format = match v.encoding {
        urs_protocol::ImageEncoding::Jpeg => image::ImageFormat::Jpeg,
        urs_protocol::ImageEncoding::Png => image::ImageFormat::Png,
    };
    image::load_from_memory_with_format(&v.data, format)
        .map(|i| i.into_rgb8())
        .map_err(|e| format!("{}: {e}", v.path.display()))
}

/// The pick pose of every object from localisation of its first view (see [`PoseArgs`]). An
/// object that cannot be located keeps its grid pose, with a warning.
pub fn located_poses(
    args: &CameraArgs,
    objects: &[SourceObject],
) -> Result<(Vec<Pose>, BTreeMap<u32, Located>), CameraError> {
    let path =
        args.poses.calibration.as_ref().ok_or_else(|| {
            CameraError::Session("--poses located needs --calibration FILE".into())
        })?;
    let cal = Calibration::load(path).map_err(|e| CameraError::Session(e.to_string()))?;
    info!(
        calibration = %path.display(),
        rms_mm = cal.rms_error_m() * 1e3,
        "calibration loaded"
    );
    let firsts: Vec<Option<image::RgbImage>> = objects
        .iter()
        .map(|o| {
            let v = o.views.first()?;
            decode_rgb(v)
                .map_err(|e| warn!(object = %o.name, "cannot decode its first view: {e}"))
                .ok()
        })
        .collect();
    let reference = args.poses.background()?;
    // Median backgrounds, one per view size present in the session.
    let mut medians: BTreeMap<(u32, u32), image::RgbImage> = BTreeMap::new();
    if reference.is_none() && args.poses.locate_background == BackgroundArg::Median {
        let mut by_size: BTreeMap<(u32, u32), Vec<&image::RgbImage>> = BTreeMap::new();
        for img in firsts.iter().flatten() {
            by_size.entry(img.dimensions()).or_default().push(img);
        }
        for (size, imgs) in by_size {
            if imgs.len() >= 3 {
                if let Ok(m) = locate::median_background(&imgs) {
                    medians.insert(size, m);
                }
            } else {
                warn!(
                    "only {} first views of {}x{}: the border model locates them",
                    imgs.len(),
                    size.0,
                    size.1
                );
            }
        }
    }
    let params = LocateParams::default();
    let mut poses = Vec::with_capacity(objects.len());
    let mut found = BTreeMap::new();
    for (i, (object, img)) in objects.iter().zip(&firsts).enumerate() {
        let id = i as u32;
        let grid = args.grid.pose(id);
        let Some(img) = img else {
            poses.push(grid);
            continue;
        };
        let bg = match (&reference, medians.get(&img.dimensions())) {
            (Some(r), _) => Background::Reference(r),
            (None, Some(m)) => Background::Reference(m),
            (None, None) => Background::Border,
        };
        let view = img.dimensions();
        let pose = locate(img, bg, &params)
            .map_err(|e| e.to_string())
            .and_then(|l| {
                if !l.plausible(view.0, view.1) {
                    return Err(format!("implausible object {:?}", l.bbox_px));
                }
                let p = cal
                    .pick_pose(&l, view, args.poses.table_z_m)
                    .map_err(|e| e.to_string())?;
                Ok((p, l))
            });
        match pose {
            Ok((p, l)) => {
                debug!(object = %object.name, x = p.x_m, y = p.y_m, yaw = p.yaw_rad, "located");
                poses.push(p);
                found.insert(id, l);
            }
            Err(e) => {
                warn!(object = %object.name, "not located, keeping its grid pose: {e}");
                poses.push(grid);
            }
        }
    }
    info!(
        located = found.len(),
        objects = objects.len(),
        "pick poses from localisation"
    );
    Ok((poses, found))
}

/// Sets the region of every frame to its located object (see [`CameraArgs::object_crop`]);
/// returns how many frames got one.
fn crop_to_objects(
    args: &CameraArgs,
    frames: &mut BTreeMap<ViewRef, Frame>,
    median_allowed: bool,
) -> Result<usize, CameraError> {
    let reference = args.poses.background()?;
    let mut decoded: Vec<(ViewRef, image::RgbImage)> = Vec::with_capacity(frames.len());
    for (view, f) in frames.iter() {
        let format = match f.encoding {
            urs_protocol::ImageEncoding::Jpeg => image::ImageFormat::Jpeg,
            urs_protocol::ImageEncoding::Png => image::ImageFormat::Png,
        };
        match image::load_from_memory_with_format(&f.data, format) {
            Ok(img) => decoded.push((*view, img.into_rgb8())),
            Err(e) => warn!(
                object = view.object,
                view = view.view,
                "cannot decode the view to locate its object: {e}"
            ),
        }
    }
    let images: Vec<&image::RgbImage> = decoded.iter().map(|(_, i)| i).collect();
    let regions = locate::object_regions(
        &images,
        reference.as_ref(),
        median_allowed && args.poses.locate_background == BackgroundArg::Median,
    );
    let mut cropped = 0;
    for ((view, _), region) in decoded.iter().zip(regions) {
        let Some(frame) = frames.get_mut(view) else {
            continue;
        };
        match region {
            Some((x, y, width, height)) => {
                let roi = urs_protocol::Roi {
                    x,
                    y,
                    width,
                    height,
                };
                if roi.fits(frame.width, frame.height) {
                    frame.roi = Some(roi);
                    cropped += 1;
                }
            }
            None => debug!(
                object = view.object,
                view = view.view,
                "no object found: the view goes whole"
            ),
        }
    }
    info!(
        cropped,
        views = frames.len(),
        "views cropped to their objects"
    );
    Ok(cropped)
}

/// Builds the manifest and frames of a session from loaded objects.
pub fn prepare_session(
    args: &CameraArgs,
    objects: &[SourceObject],
    source_name: &str,
    clock: &dyn Clock,
) -> Result<PreparedSession, CameraError> {
    prepare_session_with(args, objects, source_name, clock, None)
}

/// [`prepare_session`] with the objects' poses given (a capture plan found them): `--poses` is
/// then not consulted.
pub fn prepare_session_with(
    args: &CameraArgs,
    objects: &[SourceObject],
    source_name: &str,
    clock: &dyn Clock,
    given_poses: Option<Vec<Pose>>,
) -> Result<PreparedSession, CameraError> {
    let created_ns = clock.now_ns();
    let session = args
        .session
        .clone()
        .unwrap_or_else(|| format!("s{}", created_ns / 1_000_000));
    let labels: BTreeSet<&str> = objects.iter().filter_map(|o| o.label.as_deref()).collect();
    let bins = match args.bins {
        Some(k) => k,
        None if !labels.is_empty() => labels.len() as u32,
        None => {
            return Err(CameraError::Session(
                "--bins is needed: the source gives no classes to count".into(),
            ))
        }
    };
    let (poses, located) = match (given_poses, args.poses.pose_source) {
        (Some(p), _) => (p, BTreeMap::new()),
        (None, PoseSource::Grid) => (Vec::new(), BTreeMap::new()),
        (None, PoseSource::Located) => located_poses(args, objects)?,
    };
    let mut specs = Vec::new();
    let mut frames = BTreeMap::new();
    for (i, object) in objects.iter().enumerate() {
        let id = i as u32;
        specs.push(ObjectSpec {
            id,
            views: object.views.len() as u32,
            pose: poses.get(i).copied().unwrap_or_else(|| args.grid.pose(id)),
            label: object.label.clone(),
        });
        for (j, v) in object.views.iter().enumerate() {
            let view = j as u32;
            let v = &match args.max_side {
                Some(side) => source::fit_within(v, side)?,
                None => v.clone(),
            };
            frames.insert(
                ViewRef { object: id, view },
                Frame {
                    session: session.clone(),
                    object: id,
                    view,
                    capture_ns: clock.now_ns(),
                    encoding: v.encoding,
                    width: v.width,
                    height: v.height,
                    data: v.data.clone(),
                    roi: None,
                },
            );
        }
    }
    // Overhead views are object crops already; an arm-mounted camera sees each object from
    // above it, so the median of its views is no table: their own borders model the table.
    let cropped_views = match (args.object_crop, args.plan) {
        (false, _) | (true, PlanArg::Overhead) => 0,
        (true, PlanArg::Folder) => crop_to_objects(args, &mut frames, true)?,
        (true, PlanArg::ArmMounted) => crop_to_objects(args, &mut frames, false)?,
    };
    let manifest = SessionManifest {
        session,
        cell: args.cell.clone(),
        created_ns,
        source: urs_protocol::limits::clip_text(source_name.to_string()),
        bins,
        seed: args.seed,
        clustering: ClusteringSpec {
            method: args.method.into(),
            linkage: args.linkage,
            consensus_linkage: args.consensus_linkage,
            partitions: args.partitions,
        },
        objects: specs,
    };
    let held: u64 = frames.values().map(|f| f.data.len() as u64).sum();
    if held > args.max_buffer_mb.saturating_mul(1 << 20) {
        return Err(CameraError::Session(format!(
            "the session's {} frames hold {:.1} MiB, more than --max-buffer-mb {}",
            frames.len(),
            held as f64 / f64::from(1u32 << 20),
            args.max_buffer_mb
        )));
    }
    // Check now, with a clear message, rather than at the first publish.
    urs_protocol::encode(&manifest).map_err(|e| CameraError::Session(e.to_string()))?;
    Ok(PreparedSession {
        manifest,
        frames,
        located,
        cropped_views,
    })
}

/// Counter names of camera-edge.
pub mod counters {
    /// Frames published (a re-dispatch counts again).
    pub const FRAMES_SENT: &str = "frames_sent";
    /// Frames sent again after their worker vanished or timed out.
    pub const REDISPATCHED: &str = "frames_redispatched";
    /// Frames a worker rejected.
    pub const REJECTED: &str = "frames_rejected_by_worker";
    /// Acks for frames already acknowledged (duplicates from a retry).
    pub const DUPLICATE_ACKS: &str = "duplicate_acks";
    /// Result samples that could not be decoded.
    pub const BAD_ACKS: &str = "bad_acks";
    /// Frames sent again because a worker asked for one it had received damaged.
    pub const RESENT: &str = "frames_resent_on_request";
}

/// What a session's dispatch did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct DispatchReport {
    /// Session id.
    pub session: String,
    /// Frames in the session.
    pub frames: usize,
    /// Frames published, re-dispatches included.
    pub frames_sent: u64,
    /// Re-dispatches.
    pub redispatched: u64,
    /// Views a worker rejected.
    pub rejected: Vec<ViewRef>,
    /// Frames processed per worker.
    pub per_worker: BTreeMap<String, u64>,
    /// From the manifest to the last acknowledgement, milliseconds.
    pub elapsed_ms: u64,
    /// Whether the session's decision was seen (false when it failed, or with
    /// `--decision-wait-ms 0`).
    pub decided: bool,
    /// Queries for the session's state answered (each one a consensus catching up).
    pub state_queries: u64,
    /// Frames a worker asked for again (it had received them damaged), answered from the
    /// session's buffer.
    pub frames_resent: u64,
}

/// Answers a query on the session's keys. A query for one concrete frame key
/// (`urs/<cell>/session/<s>/frame/<worker>/<object>/<view>`) is a worker asking again for a frame it
/// received damaged: it gets the frame from the session's buffer. Any other query (a consensus
/// catching up) gets the session's state; frames are never part of it.
async fn answer_state(
    query: &urs_bus::zenoh::query::Query,
    store: &SessionStore,
    prepared: &PreparedSession,
    counters: &Counters,
    report: &mut DispatchReport,
) {
    let wanted = query.key_expr().as_str();
    if let Ok(Key::Frame { object, view, .. }) = Key::parse(wanted) {
        let Some(frame) = prepared.frames.get(&ViewRef { object, view }) else {
            warn!("a worker asked for frame {object}/{view}, which this session does not have");
            return;
        };
        match urs_protocol::encode(frame) {
            Ok(bytes) => match query.reply(query.key_expr().clone(), bytes).await {
                Ok(()) => {
                    counters.incr(counters::RESENT);
                    report.frames_resent += 1;
                    info!(object, view, "frame sent again on a worker's request");
                }
                Err(e) => warn!("answering a frame query on {wanted}: {e}"),
            },
            Err(e) => warn!("cannot encode frame {object}/{view}: {e}"),
        }
        return;
    }
    report.state_queries += 1;
    store.answer(query).await;
}

/// What camera-edge holds of a session it runs: served to a consensus that (re)starts in the
/// middle of it, so that it can decide without the frames being sent again.
#[derive(Debug, Default)]
struct SessionStore {
    /// (key, encoded message): the manifest, then each view's first feature vector or rejection.
    items: Vec<(String, Vec<u8>)>,
}

impl SessionStore {
    /// Answers one query with every item whose key it selects.
    async fn answer(&self, query: &urs_bus::zenoh::query::Query) {
        let wanted = query.key_expr().clone();
        for (key, bytes) in &self.items {
            let Ok(k) = urs_bus::zenoh::key_expr::KeyExpr::try_from(key.as_str()) else {
                continue;
            };
            if !wanted.intersects(&k) {
                continue;
            }
            if let Err(e) = query.reply(k, bytes.clone()).await {
                warn!("answering a state query on {key}: {e}");
            }
        }
    }
}

#[derive(Debug)]
struct WorkerSlot {
    capacity: u32,
    in_flight: BTreeSet<ViewRef>,
}

#[derive(Debug)]
struct InFlight {
    worker: String,
    sent: Instant,
    attempts: u32,
}

/// The dispatcher's bookkeeping, separate from the I/O so its rules can be tested alone.
#[derive(Debug, Default)]
struct Dispatcher {
    workers: BTreeMap<String, WorkerSlot>,
    pending: VecDeque<ViewRef>,
    in_flight: BTreeMap<ViewRef, InFlight>,
    attempts: BTreeMap<ViewRef, u32>,
    done: BTreeSet<ViewRef>,
}

impl Dispatcher {
    /// The worker with the most free capacity (ties: the lowest id), if any has room.
    fn pick_worker(&self) -> Option<String> {
        self.workers
            .iter()
            .filter(|(_, w)| (w.in_flight.len() as u32) < w.capacity)
            .max_by(|(ia, a), (ib, b)| {
                let fa = a.capacity - a.in_flight.len() as u32;
                let fb = b.capacity - b.in_flight.len() as u32;
                fa.cmp(&fb).then_with(|| ib.cmp(ia))
            })
            .map(|(id, _)| id.clone())
    }

    fn requeue(&mut self, view: ViewRef) {
        if let Some(f) = self.in_flight.remove(&view) {
            if let Some(w) = self.workers.get_mut(&f.worker) {
                w.in_flight.remove(&view);
            }
        }
        if !self.done.contains(&view) && !self.pending.contains(&view) {
            self.pending.push_front(view);
        }
    }

    fn worker_gone(&mut self, id: &str) -> Vec<ViewRef> {
        let lost: Vec<ViewRef> = self
            .workers
            .remove(id)
            .map(|w| w.in_flight.into_iter().collect())
            .unwrap_or_default();
        for v in lost.iter().rev() {
            self.in_flight.remove(v);
            if !self.done.contains(v) {
                self.pending.push_front(*v);
            }
        }
        lost
    }

    /// Marks a view acknowledged; false if it already was.
    fn ack(&mut self, view: ViewRef) -> bool {
        if !self.done.insert(view) {
            return false;
        }
        if let Some(f) = self.in_flight.remove(&view) {
            if let Some(w) = self.workers.get_mut(&f.worker) {
                w.in_flight.remove(&view);
            }
        }
        self.pending.retain(|v| *v != view);
        true
    }
}

/// Publishes a session and dispatches its frames to the live workers until every frame is
/// acknowledged. Returns when consensus has all it needs (it decides on its own).
pub async fn run_session(
    session: &Session,
    prepared: &PreparedSession,
    args: &CameraArgs,
    counters: &Counters,
) -> Result<DispatchReport, CameraError> {
    let manifest = &prepared.manifest;
    let cell = manifest.cell.clone();
    let sid = manifest.session.clone();
    let zerr = |op: &'static str, key: String| {
        move |e: urs_bus::zenoh::Error| {
            CameraError::Bus(BusError::Zenoh {
                op,
                key,
                reason: e.to_string(),
            })
        }
    };
    let [features_key, rejected_key] = select::session_results(&cell, &sid);
    let features_sub = session
        .declare_subscriber(&features_key)
        .await
        .map_err(zerr("subscribe", features_key.clone()))?;
    let rejected_sub = session
        .declare_subscriber(&rejected_key)
        .await
        .map_err(zerr("subscribe", rejected_key.clone()))?;
    let state_key = select::session_state(&cell, &sid);
    let state = session
        .declare_queryable(&state_key)
        .await
        .map_err(zerr("queryable", state_key.clone()))?;
    // Subscribed before the first frame: the decision can come right after the last one.
    let [decision_key, error_key] = select::session_outcome(&cell, &sid);
    let decisions = session
        .declare_subscriber(&decision_key)
        .await
        .map_err(zerr("subscribe", decision_key.clone()))?;
    let errors = session
        .declare_subscriber(&error_key)
        .await
        .map_err(zerr("subscribe", error_key.clone()))?;
    let mut store = SessionStore::default();
    store.items.push((
        Key::Manifest {
            cell: cell.clone(),
            session: sid.clone(),
        }
        .to_string(),
        urs_protocol::encode(manifest).map_err(|e| CameraError::Dispatch(e.to_string()))?,
    ));
    let workers_key = select::workers(&cell);
    let workers_sub = session
        .liveliness()
        .declare_subscriber(&workers_key)
        .history(true)
        .await
        .map_err(zerr("liveliness subscribe", workers_key.clone()))?;

    // Publishing before consensus and the arm-bridge listen would lose the manifest.
    urs_bus::wait_for_roles(
        session,
        &cell,
        &args.require,
        Duration::from_millis(args.worker_wait_ms),
    )
    .await?;
    let started = Instant::now();
    publish(
        session,
        &Key::Manifest {
            cell: cell.clone(),
            session: sid.clone(),
        },
        manifest,
    )
    .await?;
    info!(
        session = %sid,
        objects = manifest.objects.len(),
        frames = prepared.frames.len(),
        bins = manifest.bins,
        "manifest published"
    );

    let mut d = Dispatcher {
        pending: prepared.frames.keys().copied().collect(),
        ..Dispatcher::default()
    };
    let mut report = DispatchReport {
        session: sid.clone(),
        frames: prepared.frames.len(),
        ..DispatchReport::default()
    };
    let ack_timeout = Duration::from_millis(args.ack_timeout_ms);
    let worker_wait = Duration::from_millis(args.worker_wait_ms);
    let mut no_worker_since = Some(Instant::now());
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);

    while d.done.len() < prepared.frames.len() {
        // Hand out as much work as the workers have room for.
        while let (Some(view), Some(worker)) = (d.pending.front().copied(), d.pick_worker()) {
            d.pending.pop_front();
            let Some(frame) = prepared.frames.get(&view) else {
                continue;
            };
            let attempts = d.attempts.entry(view).or_insert(0);
            *attempts += 1;
            if *attempts > args.max_attempts {
                return Err(CameraError::Dispatch(format!(
                    "frame {}/{} of session {sid} was dispatched {} times without an answer",
                    view.object, view.view, args.max_attempts
                )));
            }
            if *attempts > 1 {
                counters.incr(counters::REDISPATCHED);
                report.redispatched += 1;
            }
            let attempts = *attempts;
            let key = Key::Frame {
                cell: cell.clone(),
                session: sid.clone(),
                worker: worker.clone(),
                object: view.object,
                view: view.view,
            };
            publish(session, &key, frame).await?;
            counters.incr(counters::FRAMES_SENT);
            report.frames_sent += 1;
            if let Some(w) = d.workers.get_mut(&worker) {
                w.in_flight.insert(view);
            }
            d.in_flight.insert(
                view,
                InFlight {
                    worker,
                    sent: Instant::now(),
                    attempts,
                },
            );
        }

        tokio::select! {
            token = workers_sub.recv_async() => {
                let Ok(token) = token else { break };
                match Key::parse(token.key_expr().as_str()) {
                    Ok(Key::Worker { worker, capacity, .. }) => match token.kind() {
                        SampleKind::Put => {
                            info!(worker, capacity, "worker joined");
                            d.workers.entry(worker).or_insert(WorkerSlot {
                                capacity: capacity.max(1),
                                in_flight: BTreeSet::new(),
                            });
                            no_worker_since = None;
                        }
                        SampleKind::Delete => {
                            let lost = d.worker_gone(&worker);
                            warn!(worker, lost = lost.len(), "worker left; re-dispatching its frames");
                            if d.workers.is_empty() {
                                no_worker_since = Some(Instant::now());
                            }
                        }
                    },
                    _ => debug!("ignoring liveliness token {}", token.key_expr()),
                }
            }
            s = features_sub.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<Features>(&s.payload().to_bytes()) {
                    Ok(f) if f.session == sid => {
                        let view = ViewRef { object: f.object, view: f.view };
                        if d.ack(view) {
                            *report.per_worker.entry(f.worker).or_default() += 1;
                            store.items.push((s.key_expr().to_string(), s.payload().to_bytes().to_vec()));
                        } else {
                            counters.incr(counters::DUPLICATE_ACKS);
                        }
                    }
                    Ok(_) => counters.incr(counters::BAD_ACKS),
                    Err(e) => {
                        counters.incr(counters::BAD_ACKS);
                        warn!("undecodable features on {}: {e}", s.key_expr());
                    }
                }
            }
            s = rejected_sub.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<FrameRejected>(&s.payload().to_bytes()) {
                    Ok(r) if r.session == sid => {
                        let view = ViewRef { object: r.object, view: r.view };
                        if d.ack(view) {
                            store.items.push((s.key_expr().to_string(), s.payload().to_bytes().to_vec()));
                            counters.incr(counters::REJECTED);
                            warn!(object = r.object, view = r.view, worker = r.worker, "frame rejected: {}", r.reason);
                            report.rejected.push(view);
                        } else {
                            counters.incr(counters::DUPLICATE_ACKS);
                        }
                    }
                    Ok(_) => counters.incr(counters::BAD_ACKS),
                    Err(e) => {
                        counters.incr(counters::BAD_ACKS);
                        warn!("undecodable rejection on {}: {e}", s.key_expr());
                    }
                }
            }
            q = state.recv_async() => {
                let Ok(q) = q else { break };
                answer_state(&q, &store, prepared, counters, &mut report).await;
            }
            _ = tick.tick() => {
                let now = Instant::now();
                let late: Vec<ViewRef> = d
                    .in_flight
                    .iter()
                    .filter(|(_, f)| now.duration_since(f.sent) > ack_timeout)
                    .map(|(v, _)| *v)
                    .collect();
                for v in late {
                    if let Some(f) = d.in_flight.get(&v) {
                        warn!(object = v.object, view = v.view, worker = f.worker, attempt = f.attempts, "no answer in time; re-dispatching");
                    }
                    d.requeue(v);
                }
                if let Some(since) = no_worker_since {
                    if now.duration_since(since) > worker_wait {
                        return Err(CameraError::Dispatch(format!(
                            "no inference worker alive in cell {cell} for {} ms ({} of {} frames done)",
                            args.worker_wait_ms,
                            d.done.len(),
                            prepared.frames.len()
                        )));
                    }
                }
            }
        }
    }
    report.elapsed_ms = started.elapsed().as_millis() as u64;
    info!(session = %sid, frames = report.frames, sent = report.frames_sent, "every frame acknowledged");
    if args.decision_wait_ms > 0 {
        let deadline = tokio::time::sleep(Duration::from_millis(args.decision_wait_ms));
        tokio::pin!(deadline);
        loop {
            tokio::select! {
                s = decisions.recv_async() => {
                    if s.is_ok() { report.decided = true; }
                    break;
                }
                s = errors.recv_async() => {
                    if let Ok(s) = s {
                        if let Ok(e) = decode::<urs_protocol::SessionError>(&s.payload().to_bytes()) {
                            warn!(session = %sid, stage = e.stage, "session failed: {}", e.reason);
                        }
                    }
                    break;
                }
                q = state.recv_async() => {
                    let Ok(q) = q else { break };
                    answer_state(&q, &store, prepared, counters, &mut report).await;
                }
                _ = &mut deadline => {
                    warn!(session = %sid, ms = args.decision_wait_ms, "no decision in time");
                    break;
                }
            }
        }
    }
    Ok(report)
}

/// Loads the source the options name and builds its session.
pub fn prepare_from_args(
    args: &CameraArgs,
    clock: &Arc<dyn Clock>,
) -> Result<PreparedSession, CameraError> {
    let dir = args.source.clone().unwrap_or_else(bundled_sample_dir);
    let objects = load_folder(&dir, args.layout, args.views)?;
    prepare_session(args, &objects, &dir.display().to_string(), clock.as_ref())
}

/// Opens the camera `--camera` names (a settings file, or a device with default settings).
pub fn open_camera(args: &CameraArgs) -> Result<Box<dyn camera::Camera>, CameraError> {
    let spec = args
        .camera
        .as_deref()
        .ok_or_else(|| CameraError::Session("this capture plan needs --camera".into()))?;
    let settings = if spec.ends_with(".json") {
        camera::CameraSettings::load(std::path::Path::new(spec))
    } else {
        let s = camera::CameraSettings {
            device: Some(spec.to_string()),
            ..camera::CameraSettings::default()
        };
        s.validate().map(|()| s)
    }
    .map_err(|e| CameraError::Source(e.to_string()))?;
    let cam = camera::open(&settings).map_err(|e| CameraError::Source(e.to_string()))?;
    let info = cam.info();
    info!(kind = %info.kind, id = info.id, model = info.model, "camera open");
    Ok(cam)
}

/// Builds the session `--plan` says: from the folder, or by capturing with the camera (the
/// arm-mounted plan talks to the arm-bridge over `session`).
pub async fn prepare_live(
    session: &Session,
    args: &CameraArgs,
    clock: &Arc<dyn Clock>,
    counters: &Counters,
) -> Result<PreparedSession, CameraError> {
    let quality = 92;
    match args.plan {
        PlanArg::Folder => prepare_from_args(args, clock),
        PlanArg::Overhead => {
            let mut cam = open_camera(args)?;
            let frame = tokio::task::spawn_blocking(move || cam.capture())
                .await
                .map_err(|e| CameraError::Source(format!("capture thread: {e}")))?
                .map_err(|e| CameraError::Source(e.to_string()))?;
            let capture = frame
                .to_rgb()
                .map_err(|e| CameraError::Source(e.to_string()))?;
            let calibration = match &args.poses.calibration {
                Some(p) => {
                    Some(Calibration::load(p).map_err(|e| CameraError::Session(e.to_string()))?)
                }
                None => None,
            };
            let opts = plan::OverheadOptions {
                table_z_m: args.poses.table_z_m,
                jpeg_quality: quality,
                ..plan::OverheadOptions::default()
            };
            let background = args.poses.background()?;
            let found =
                plan::overhead_objects(&capture, background.as_ref(), calibration.as_ref(), &opts)?;
            info!(
                objects = found.objects.len(),
                skipped_at_edge = found.skipped_at_edge,
                "overhead capture segmented"
            );
            let (objects, poses) = found.into_session_parts();
            let poses: Vec<Pose> = poses
                .iter()
                .enumerate()
                .map(|(i, p)| p.unwrap_or_else(|| args.grid.pose(i as u32)))
                .collect();
            let name = format!(
                "overhead capture ({})",
                args.camera.as_deref().unwrap_or("")
            );
            prepare_session_with(args, &objects, &name, clock.as_ref(), Some(poses))
        }
        PlanArg::ArmMounted => {
            let path = args.viewpoints.as_ref().ok_or_else(|| {
                CameraError::Session("--plan arm-mounted needs --viewpoints FILE".into())
            })?;
            let vp = viewpoints::ViewpointPlan::load(path)?;
            let cam = open_camera(args)?;
            let created = clock.now_ns();
            let sid = args
                .session
                .clone()
                .unwrap_or_else(|| format!("s{}", created / 1_000_000));
            let mut args = args.clone();
            args.session = Some(sid.clone());
            let captured =
                viewpoints::capture_views(session, &args.cell, &sid, &vp, cam, quality, counters)
                    .await?;
            let name = format!(
                "arm-mounted camera ({}) on {}",
                args.camera.as_deref().unwrap_or(""),
                vp.arm
            );
            prepare_session_with(
                &args,
                &captured.objects,
                &name,
                clock.as_ref(),
                Some(captured.poses),
            )
        }
    }
}

/// Opens a Zenoh session, builds the session `--plan` says and runs it to the last
/// acknowledgement (the binary and `urs node camera-edge`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    args: &CameraArgs,
) -> Result<DispatchReport, CameraError> {
    let clock: Arc<dyn Clock> = Arc::new(urs_bus::SystemClock);
    let session = urs_bus::open(bus).await?;
    let counters = Counters::default();
    let prepared = prepare_live(&session, args, &clock, &counters).await?;
    let report = run_session(&session, &prepared, args, &counters).await;
    // Close cleanly so the last frames leave before the process exits.
    if let Err(e) = session.close().await {
        warn!("closing the zenoh session: {e}");
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(object: u32, view: u32) -> ViewRef {
        ViewRef { object, view }
    }

    fn dispatcher_with(workers: &[(&str, u32)]) -> Dispatcher {
        let mut d = Dispatcher::default();
        for (id, cap) in workers {
            d.workers.insert(
                id.to_string(),
                WorkerSlot {
                    capacity: *cap,
                    in_flight: BTreeSet::new(),
                },
            );
        }
        d
    }

    fn assign(d: &mut Dispatcher, view: ViewRef) -> String {
        let w = d.pick_worker().unwrap();
        d.workers.get_mut(&w).unwrap().in_flight.insert(view);
        d.in_flight.insert(
            view,
            InFlight {
                worker: w.clone(),
                sent: Instant::now(),
                attempts: 1,
            },
        );
        w
    }

    #[test]
    fn work_is_spread_and_bounded_by_capacity() {
        let mut d = dispatcher_with(&[("a", 2), ("b", 2)]);
        let got: Vec<String> = (0..4).map(|i| assign(&mut d, v(i, 0))).collect();
        assert_eq!(got, ["a", "b", "a", "b"]);
        assert!(d.pick_worker().is_none(), "both are full");
        assert!(d.ack(v(1, 0)));
        assert_eq!(d.pick_worker().as_deref(), Some("b"));
        assert!(!d.ack(v(1, 0)), "second ack is a duplicate");
    }

    #[test]
    fn frames_of_a_lost_worker_go_back_first() {
        let mut d = dispatcher_with(&[("a", 4), ("b", 4)]);
        for i in 0..4 {
            assign(&mut d, v(i, 0));
        }
        d.pending.push_back(v(9, 0));
        let lost = d.worker_gone("a");
        assert_eq!(lost, vec![v(0, 0), v(2, 0)]);
        assert_eq!(
            d.pending.iter().copied().collect::<Vec<_>>(),
            vec![v(0, 0), v(2, 0), v(9, 0)]
        );
        assert_eq!(d.pick_worker().as_deref(), Some("b"));
    }

    #[test]
    fn an_acked_frame_is_never_requeued() {
        let mut d = dispatcher_with(&[("a", 1)]);
        assign(&mut d, v(0, 0));
        assert!(d.ack(v(0, 0)));
        d.requeue(v(0, 0));
        assert!(d.pending.is_empty());
        d.worker_gone("a");
        assert!(d.pending.is_empty());
    }

    #[test]
    fn grid_poses_fill_rows() {
        let g = GridLayout {
            grid_x_m: 0.3,
            grid_y_m: -0.2,
            grid_pitch_m: 0.1,
            grid_columns: 3,
        };
        let p = g.pose(4);
        assert!((p.x_m - 0.4).abs() < 1e-12 && (p.y_m - (-0.1)).abs() < 1e-12);
    }
}
