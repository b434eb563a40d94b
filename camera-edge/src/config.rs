//! camera-edge's configuration: a plain serde value with documented defaults (the `urs` binary's
//! `urs node camera-edge` flags fill it; tests build it directly), published as the node's
//! effective configuration when it starts.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use urs_protocol::{FeatureSpace, Linkage, Method, Pose};
use urs_vision::{Layout, UnknownName};

macro_rules! named_enum {
    ($ty:ident { $($variant:ident => $name:literal),+ $(,)? }) => {
        impl $ty {
            /// The names this option parses from (and displays as).
            pub const NAMES: &'static [&'static str] = &[$($name),+];
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(match self {
                    $($ty::$variant => $name),+
                })
            }
        }

        impl std::str::FromStr for $ty {
            type Err = UnknownName;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                match s {
                    $($name => Ok($ty::$variant),)+
                    _ => Err(UnknownName::new(s, Self::NAMES)),
                }
            }
        }
    };
}

/// Where the views of a session come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Plan {
    /// A folder of images (`source`).
    #[default]
    Folder,
    /// One capture of the table by a fixed overhead `camera`, segmented into its objects
    /// (against `background_image`, else the table's uniform border colour): one view each,
    /// posed through `calibration`.
    Overhead,
    /// A `camera` on the arm, taken to every viewpoint of `viewpoints` for every object.
    ArmMounted,
}

named_enum!(Plan { Folder => "folder", Overhead => "overhead", ArmMounted => "arm-mounted" });

/// Where the manifest's pick poses come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseSource {
    /// The grid of [`GridLayout`] (no image is looked at).
    #[default]
    Grid,
    /// Localisation of each object in its first view, mapped to the table by `calibration`.
    Located,
}

named_enum!(PoseSource { Grid => "grid", Located => "located" });

/// What localisation compares a view with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BackgroundModel {
    /// The per-pixel median of the session's first views (the empty table, when the objects
    /// lie in different places); the border model when fewer than 3 views share a size.
    #[default]
    Median,
    /// The border of each view.
    Border,
}

named_enum!(BackgroundModel { Median => "median", Border => "border" });

/// Where the objects lie on the infeed table, until localisation gives real poses: a grid, row
/// by row, in the arm's base frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GridLayout {
    /// x of the first object, metres (default 0.35).
    pub grid_x_m: f64,
    /// y of the first object, metres (default -0.30).
    pub grid_y_m: f64,
    /// Distance between neighbours, metres (default 0.10).
    pub grid_pitch_m: f64,
    /// Objects per row (default 7).
    pub grid_columns: u32,
}

impl Default for GridLayout {
    fn default() -> Self {
        GridLayout {
            grid_x_m: 0.35,
            grid_y_m: -0.30,
            grid_pitch_m: 0.10,
            grid_columns: 7,
        }
    }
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

/// Options of the pick poses.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PoseConfig {
    /// Where pick poses come from (default: the grid).
    pub pose_source: PoseSource,
    /// Camera-to-table calibration (JSON, see `urs_vision::calibration`), needed by located
    /// poses (default: none).
    pub calibration: Option<PathBuf>,
    /// Height of the table surface in the base frame (the z of located poses), metres
    /// (default 0).
    pub table_z_m: f64,
    /// Background model of localisation (default: median).
    pub locate_background: BackgroundModel,
    /// A picture of the empty table from the camera (overrides `locate_background`; default:
    /// none).
    pub background_image: Option<PathBuf>,
}

/// The configuration of a camera-edge session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CameraConfig {
    /// Where the views come from (default: a folder).
    pub plan: Plan,
    /// The camera of the overhead and arm-mounted plans: a settings file (`.json`, see
    /// `deploy/camera.example.json`) or a device (an Aravis id or IP address, `/dev/videoN`, an
    /// image file or a folder of images). Default: none.
    pub camera: Option<String>,
    /// The viewpoints of the arm-mounted plan (JSON, see `viewpoints::ViewpointPlan`; default:
    /// none).
    pub viewpoints: Option<PathBuf>,
    /// Cell id (default `cell0`).
    pub cell: String,
    /// Session id (default: `s<unix-ms>`).
    pub session: Option<String>,
    /// Folder of images (default: the bundled sample).
    pub source: Option<PathBuf>,
    /// Layout of the folder (default: auto).
    pub layout: Layout,
    /// Keep at most this many views per object (1 = single-view session; default: all).
    pub views: Option<usize>,
    /// Shrink views whose longer side exceeds this many pixels (re-encoded as JPEG; default:
    /// never).
    pub max_side: Option<u32>,
    /// Number of bins k (default: the number of distinct labels, when the layout gives them).
    pub bins: Option<u32>,
    /// Seed of the session's random choices (MVEC's view draws; default 0).
    pub seed: u64,
    /// Clustering method (default: auto).
    pub method: Method,
    /// Linkage of single-view clustering (default: ward).
    pub linkage: Linkage,
    /// Linkage of the MVEC consensus on 1 - co-association (default: ward).
    pub consensus_linkage: Linkage,
    /// MVEC partitions N (default 1000).
    pub partitions: u32,
    /// Where objects lie.
    pub grid: GridLayout,
    /// Where the pick poses come from.
    pub poses: PoseConfig,
    /// Send every view with the square region around its object (15 % margin), found against
    /// the background of `background_image` or `locate_background`: workers embed that region
    /// only. A view where no object is found goes whole. Default: true.
    pub object_crop: bool,
    /// A frame not acknowledged after this long goes to another worker, milliseconds (default
    /// 10000); each further dispatch of it waits twice as long, up to 4x
    /// ([`crate::dispatch::ack_wait`]).
    pub ack_timeout_ms: u64,
    /// Dispatches of one frame before the session gives up on it (default 5).
    pub max_attempts: u32,
    /// Give up when no worker is alive for this long, milliseconds (default 30000).
    pub worker_wait_ms: u64,
    /// After the last acknowledgement, wait this long for the session's decision (or error),
    /// serving the session's state to a consensus that restarts meanwhile, milliseconds (0:
    /// return at once, the session's end unknown: reported failed, timed out; default 60000).
    pub decision_wait_ms: u64,
    /// After the decision, wait this long for the arm-bridge's `session_complete` (or a
    /// failure), counted again from each step the arm reports of the session, still serving the
    /// session's state, milliseconds; past it (the arm silent that long) the session fails as
    /// timed out, and a `SessionError` says so (default 600000).
    pub execution_wait_ms: u64,
    /// While waiting, ask the cell (consensus for the decision, the arm-bridges for the
    /// session's latest status) this often, milliseconds: what went out while the router was
    /// down is lost (default 2000).
    pub query_interval_ms: u64,
    /// The folder of the crash-safe record of open sessions (`<dir>/<cell>/<session>.open`,
    /// fsync'd), settled by the next start after a crash. Default: none (no record; `urs node
    /// camera-edge` defaults to `$XDG_STATE_HOME/urs/camera-edge`).
    pub state_dir: Option<PathBuf>,
    /// Node roles that must be present before the manifest is published (default: consensus,
    /// arm-bridge).
    pub require: Vec<String>,
    /// Most bytes of frames camera-edge holds for a session, MiB (default 1024). Every frame
    /// stays in its buffer until a worker's features or rejection acknowledge it, to be re-sent
    /// to another worker when its worker is lost or does not answer; a session whose frames
    /// would not fit is refused before anything is published.
    pub max_buffer_mb: u64,
    /// The feature space the session's features must be in, declared in its manifest: an
    /// answer in another space (a worker with another model or recipe, or a peer holding a
    /// worker's certificate) is not taken, that worker gets no more frames of the session and
    /// its frames go to the others, and consensus uses no vector of another space. Default:
    /// none, the space of the first answer taken (the parts the declaration leaves out, too).
    pub feature_space: Option<FeatureSpace>,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            plan: Plan::Folder,
            camera: None,
            viewpoints: None,
            cell: "cell0".into(),
            session: None,
            source: None,
            layout: Layout::Auto,
            views: None,
            max_side: None,
            bins: None,
            seed: 0,
            method: Method::Auto,
            linkage: Linkage::Ward,
            consensus_linkage: Linkage::Ward,
            partitions: 1000,
            grid: GridLayout::default(),
            poses: PoseConfig::default(),
            object_crop: true,
            ack_timeout_ms: 10_000,
            max_attempts: 5,
            worker_wait_ms: 30_000,
            decision_wait_ms: 60_000,
            execution_wait_ms: 600_000,
            query_interval_ms: 2_000,
            state_dir: None,
            require: vec!["consensus".into(), "arm-bridge".into()],
            max_buffer_mb: 1024,
            feature_space: None,
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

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

    #[test]
    fn names_round_trip_and_the_config_through_json() {
        for name in Plan::NAMES {
            assert_eq!(name.parse::<Plan>().unwrap().to_string(), *name);
        }
        assert!("sideways".parse::<Plan>().is_err());
        let c = CameraConfig {
            plan: Plan::ArmMounted,
            bins: Some(3),
            ..CameraConfig::default()
        };
        let json = serde_json::to_string(&c).unwrap();
        assert!(json.contains("\"arm-mounted\""), "{json}");
        assert_eq!(serde_json::from_str::<CameraConfig>(&json).unwrap(), c);
        assert_eq!(
            serde_json::from_str::<CameraConfig>("{}").unwrap(),
            CameraConfig::default()
        );
    }
}
