//! Command-line options of camera-edge (`urs node camera-edge`): the flags of
//! [`urs_camera_edge::CameraConfig`], with the same defaults.

use std::path::PathBuf;
use std::str::FromStr;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use urs_camera_edge::{BackgroundModel, CameraConfig, GridLayout, Plan, PoseConfig, PoseSource};
use urs_protocol::{FeatureSpace, Linkage, Method};
use urs_vision::{Layout, UnknownName};

/// A value among `names`, listed in the help, parsed by its type's `FromStr`.
fn one_of<T>(names: &'static [&'static str]) -> impl TypedValueParser<Value = T>
where
    T: FromStr + Clone + Send + Sync + 'static,
    T::Err: std::error::Error + Send + Sync + 'static,
{
    PossibleValuesParser::new(names).try_map(|s| s.parse::<T>())
}

/// `--method`: the clustering method, by its command-line name.
fn method_parser() -> impl TypedValueParser<Value = Method> {
    const NAMES: &[&str] = &["auto", "single-view", "mvec"];
    PossibleValuesParser::new(NAMES).try_map(|s| match s.as_str() {
        "auto" => Ok(Method::Auto),
        "single-view" => Ok(Method::SingleView),
        "mvec" => Ok(Method::Mvec),
        other => Err(UnknownName::new(other, NAMES)),
    })
}

/// Where the objects lie on the infeed table, until localisation gives real poses: a grid, row
/// by row, in the arm's base frame.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct GridArgs {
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

/// Options of the pick poses.
#[derive(Debug, Clone, clap::Args)]
pub struct PoseArgs {
    /// Where pick poses come from: the grid, or localisation of each object's first view.
    #[arg(long = "poses", default_value = "grid", value_parser = one_of::<PoseSource>(PoseSource::NAMES))]
    pub pose_source: PoseSource,
    /// Camera-to-table calibration (JSON, see `urs_vision::calibration`), needed by
    /// `--poses located`.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Height of the table surface in the base frame (the z of located poses), metres.
    #[arg(long, default_value_t = 0.0)]
    pub table_z_m: f64,
    /// Background model of localisation: the median of the session's first views, or each
    /// view's border.
    #[arg(long, default_value = "median", value_parser = one_of::<BackgroundModel>(BackgroundModel::NAMES))]
    pub locate_background: BackgroundModel,
    /// A picture of the empty table from the camera (overrides `--locate-background`).
    #[arg(long)]
    pub background_image: Option<PathBuf>,
}

/// Options of a camera-edge session.
#[derive(Debug, Clone, clap::Args)]
pub struct CameraArgs {
    /// Where the views come from: a folder of images (`--source`); one capture of the table by
    /// a fixed overhead `--camera`, segmented into its objects; or a `--camera` on the arm, taken
    /// to every viewpoint of `--viewpoints` for every object.
    #[arg(long, default_value = "folder", value_parser = one_of::<Plan>(Plan::NAMES))]
    pub plan: Plan,
    /// The camera of the overhead and arm-mounted plans: a settings file (`.json`, see
    /// `deploy/camera.example.json`) or a device (an Aravis id or IP address, `/dev/videoN`, an
    /// image file or a folder of images). GigE Vision and V4L2 need a `urs` built with
    /// `--features gige` / `--features v4l2` (without: an error at start that says so).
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
    /// Layout of the folder: tool (`<class>/<i><j>.jpg`), objects (`<object>/<image>`), or auto.
    #[arg(long, default_value = "auto", value_parser = one_of::<Layout>(&Layout::NAMES))]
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
    #[arg(long, default_value = "auto", value_parser = method_parser())]
    pub method: Method,
    /// Linkage of single-view clustering (ward, average, complete, single).
    #[arg(long, default_value = "ward")]
    pub linkage: Linkage,
    /// Linkage of the MVEC consensus on 1 - co-association.
    #[arg(long, default_value = "ward")]
    pub consensus_linkage: Linkage,
    /// MVEC partitions N.
    #[arg(long, default_value_t = 1000)]
    pub partitions: u32,
    /// Where objects lie.
    #[command(flatten)]
    pub grid: GridArgs,
    /// Where the pick poses come from.
    #[command(flatten)]
    pub poses: PoseArgs,
    /// Send every view with the square region around its object (15 % margin), found against the
    /// background of `--background-image` or `--locate-background`: workers embed that region
    /// only. A view where no object is found goes whole.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub object_crop: bool,
    /// A frame not acknowledged after this long goes to another worker, milliseconds; each
    /// further dispatch of it waits twice as long, up to 4x.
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
    /// (0: return at once, the session's end unknown: exit 3).
    #[arg(long, default_value_t = 60_000)]
    pub decision_wait_ms: u64,
    /// After the decision, wait this long for the arm-bridge's `session_complete` (or a
    /// failure), counted again from each step the arm reports, milliseconds; past it (the arm
    /// silent that long) the session fails as timed out (exit 3).
    #[arg(long, default_value_t = 600_000)]
    pub execution_wait_ms: u64,
    /// While waiting, ask consensus for the decision and the arm-bridges for the session's end
    /// this often, milliseconds (what went out while the router was down is lost).
    #[arg(long, default_value_t = 2_000)]
    pub query_interval_ms: u64,
    /// Folder of the crash-safe record of open sessions: a restart after a crash settles the
    /// sessions the dead process left open (executed meanwhile, or failed loudly). Default:
    /// `$XDG_STATE_HOME/urs/camera-edge`, else `$HOME/.local/state/urs/camera-edge`
    /// (deploy: `/var/lib/urs/camera-edge`).
    #[arg(long, value_name = "DIR", conflicts_with = "no_state_dir")]
    pub state_dir: Option<PathBuf>,
    /// Keep no record of open sessions (a crash leaves them for the others to time out).
    #[arg(long)]
    pub no_state_dir: bool,
    /// Node roles that must be present before the manifest is published (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "consensus,arm-bridge")]
    pub require: Vec<String>,
    /// Most bytes of frames camera-edge holds for a session, MiB. Every frame stays in its buffer
    /// until a worker's features or rejection acknowledge it, to be re-sent to another worker when
    /// its worker is lost or does not answer; a session whose frames would not fit is refused
    /// before anything is published.
    #[arg(long, default_value_t = 1024)]
    pub max_buffer_mb: u64,
    /// The feature space the session's features must be in, as workers announce it: the model
    /// id with the worker's recipe (`efficientnet_lite2_300+flip+sqrt+l2`; a worker's log says
    /// it at start, `inference worker ready ... model=`). Declared in the manifest: an answer in
    /// another space is not taken, its worker gets no more frames of the session, and consensus
    /// uses no vector of another space. Default: the space of the first answer taken.
    #[arg(long, value_name = "MODEL_ID")]
    pub feature_space: Option<String>,
    /// With `--feature-space`: the sha256 of the model file too (hex, as `models/*.json` give it).
    #[arg(long, value_name = "HEX", requires = "feature_space")]
    pub feature_sha256: Option<String>,
    /// With `--feature-space`: the dimension too.
    #[arg(long, value_name = "N", requires = "feature_space")]
    pub feature_dim: Option<u32>,
    /// Print the connected cameras of the drivers built in (GigE Vision, V4L2: cargo features
    /// `gige`, `v4l2`), one per line, and exit.
    #[arg(long)]
    pub list_cameras: bool,
}

/// The default state folder: `$XDG_STATE_HOME/urs/camera-edge`, else
/// `$HOME/.local/state/urs/camera-edge`, else none.
pub fn default_state_dir() -> Option<PathBuf> {
    let base = std::env::var_os("XDG_STATE_HOME")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("HOME")
                .filter(|v| !v.is_empty())
                .map(|h| PathBuf::from(h).join(".local/state"))
        })?;
    Some(base.join("urs").join("camera-edge"))
}

impl CameraArgs {
    /// The node's configuration; the cell (and the session, when given) must be valid ids.
    pub fn into_config(self) -> anyhow::Result<CameraConfig> {
        urs_protocol::keys::validate_id("cell", &self.cell)?;
        if let Some(s) = &self.session {
            urs_protocol::keys::validate_id("session", s)?;
        }
        let feature_space = self.feature_space.map(|model_id| FeatureSpace {
            model_id,
            model_sha256: self.feature_sha256,
            dim: self.feature_dim,
        });
        if let Some(space) = &feature_space {
            space
                .validate()
                .map_err(|e| anyhow::anyhow!("--feature-space {space}: {e}"))?;
        }
        Ok(CameraConfig {
            plan: self.plan,
            camera: self.camera,
            viewpoints: self.viewpoints,
            cell: self.cell,
            session: self.session,
            source: self.source,
            layout: self.layout,
            views: self.views,
            max_side: self.max_side,
            bins: self.bins,
            seed: self.seed,
            method: self.method,
            linkage: self.linkage,
            consensus_linkage: self.consensus_linkage,
            partitions: self.partitions,
            grid: GridLayout {
                grid_x_m: self.grid.grid_x_m,
                grid_y_m: self.grid.grid_y_m,
                grid_pitch_m: self.grid.grid_pitch_m,
                grid_columns: self.grid.grid_columns,
            },
            poses: PoseConfig {
                pose_source: self.poses.pose_source,
                calibration: self.poses.calibration,
                table_z_m: self.poses.table_z_m,
                locate_background: self.poses.locate_background,
                background_image: self.poses.background_image,
            },
            object_crop: self.object_crop,
            ack_timeout_ms: self.ack_timeout_ms,
            max_attempts: self.max_attempts,
            worker_wait_ms: self.worker_wait_ms,
            decision_wait_ms: self.decision_wait_ms,
            execution_wait_ms: self.execution_wait_ms,
            query_interval_ms: self.query_interval_ms,
            state_dir: if self.no_state_dir {
                None
            } else {
                self.state_dir.or_else(default_state_dir)
            },
            require: self.require,
            max_buffer_mb: self.max_buffer_mb,
            feature_space,
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_defaults_are_the_configs_defaults() {
        let args: CameraArgs = crate::args::parse_args(&[]).unwrap();
        let config = args.into_config().unwrap();
        // The state folder is the one default the flags add (a node keeps its record).
        assert_eq!(config.state_dir, default_state_dir());
        assert_eq!(
            CameraConfig {
                state_dir: None,
                ..config
            },
            CameraConfig::default()
        );
        let args: CameraArgs = crate::args::parse_args(&["--no-state-dir"]).unwrap();
        assert_eq!(args.into_config().unwrap(), CameraConfig::default());
    }

    #[test]
    fn the_feature_space_flags_declare_it_and_are_checked() {
        let c: CameraArgs = crate::args::parse_args(&[
            "--feature-space",
            "efficientnet_lite2_300+flip+sqrt+l2",
            "--feature-dim",
            "1280",
        ])
        .unwrap();
        assert_eq!(
            c.into_config().unwrap().feature_space,
            Some(FeatureSpace {
                model_id: "efficientnet_lite2_300+flip+sqrt+l2".into(),
                model_sha256: None,
                dim: Some(1280),
            })
        );
        // A hash or a dimension alone declares nothing: refused.
        assert!(crate::args::parse_args::<CameraArgs>(&["--feature-sha256", "ab"]).is_err());
        let bad: CameraArgs = crate::args::parse_args(&["--feature-space", "a/b"]).unwrap();
        let e = bad.into_config().unwrap_err().to_string();
        assert!(e.contains("--feature-space a/b"), "{e}");
        let zero: CameraArgs =
            crate::args::parse_args(&["--feature-space", "m", "--feature-dim", "0"]).unwrap();
        assert!(zero.into_config().is_err());
    }

    #[test]
    fn every_flag_reaches_the_config() {
        let args: CameraArgs = crate::args::parse_args(&[
            "--plan",
            "arm-mounted",
            "--layout",
            "objects",
            "--method",
            "single-view",
            "--poses",
            "located",
            "--locate-background",
            "border",
            "--linkage",
            "average",
            "--grid-columns",
            "3",
            "--object-crop",
            "false",
            "--require",
            "consensus",
            "--execution-wait-ms",
            "7",
            "--state-dir",
            "/tmp/x",
        ])
        .unwrap();
        let c = args.into_config().unwrap();
        assert_eq!(c.plan, Plan::ArmMounted);
        assert_eq!(c.layout, Layout::Objects);
        assert_eq!(c.method, Method::SingleView);
        assert_eq!(c.poses.pose_source, PoseSource::Located);
        assert_eq!(c.poses.locate_background, BackgroundModel::Border);
        assert_eq!(c.linkage, Linkage::Average);
        assert_eq!(c.grid.grid_columns, 3);
        assert!(!c.object_crop);
        assert_eq!(c.require, ["consensus"]);
        assert_eq!(c.execution_wait_ms, 7);
        assert_eq!(c.state_dir.as_deref(), Some(std::path::Path::new("/tmp/x")));
        assert!(crate::args::parse_args::<CameraArgs>(&["--plan", "sideways"]).is_err());
    }
}
