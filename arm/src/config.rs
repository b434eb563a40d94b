//! The arm-bridge's configuration as a plain value: what `urs node arm-bridge` parses from its
//! flags, what the node publishes when it starts, and what `urs verify` re-plans a recording with.
//! The bins file is read once, by [`ArmConfig::resolve`], into [`ArmConfig::bins`]: the published
//! configuration carries the bin poses themselves, so a recording re-plans without the file.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use urs_protocol::Pose;

use crate::kinematics::UrKinematics;
use crate::motion::Planner;
use crate::trajectory::Limits;
use crate::workspace::Workspace;

/// The controller's secondary interface (URScript) port.
pub const UR_SCRIPT_PORT: u16 = 30002;
/// The controller's RTDE port.
pub const UR_RTDE_PORT: u16 = 30004;

/// Why a configuration cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A joint speed or acceleration limit is not positive.
    #[error("joint speed and acceleration must be positive (got {speed} rad/s, {accel} rad/s²)")]
    Limits {
        /// The joint speed limit given.
        speed: f64,
        /// The joint acceleration limit given.
        accel: f64,
    },
    /// The tool or approach length is not finite (or the approach is negative).
    #[error("tool and approach lengths must be finite, the approach not negative (got tool {tool_m} m, approach {approach_m} m)")]
    Lengths {
        /// The tool length given.
        tool_m: f64,
        /// The approach height given.
        approach_m: f64,
    },
    /// The bins file cannot be read.
    #[error("bins file {path}")]
    BinsRead {
        /// The file.
        path: PathBuf,
        /// What reading it said.
        #[source]
        source: std::io::Error,
    },
    /// The bins file is not a JSON list of poses.
    #[error("bins file {path}")]
    BinsParse {
        /// The file.
        path: PathBuf,
        /// What parsing it said.
        #[source]
        source: serde_json::Error,
    },
    /// The cell lists fewer bins than a decision needs.
    #[error("{source_name} lists {listed} bins, the decision needs {needed}")]
    TooFewBins {
        /// Where the bins came from (the bins file, or "the configuration").
        source_name: String,
        /// Bins listed.
        listed: usize,
        /// Bins the decision sorts into.
        needed: u32,
    },
}

/// Which arm the bridge drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Driver {
    /// The simulated arm.
    #[default]
    Sim,
    /// A Universal Robots controller (URScript on the secondary interface, state over RTDE).
    Ur,
}

/// The arm-bridge's configuration (every field has the default of its `urs node arm-bridge` flag).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct ArmConfig {
    /// Cell id (default "cell0").
    pub cell: String,
    /// Arm id (default "arm0").
    pub arm: String,
    /// Journal of executed commands and of the emergency stop (default none: exactly-once and a
    /// stop hold only within the process).
    pub journal: Option<PathBuf>,
    /// Bins file the poses were read from: a JSON list of poses (default none: a row of bins at
    /// y = `bin_row_y_m`). Kept for the record; planning uses [`ArmConfig::bins`].
    pub bins_file: Option<PathBuf>,
    /// The poses above the bins, as read from `bins_file` by [`ArmConfig::resolve`] (default
    /// none: the default row).
    pub bins: Option<Vec<Pose>>,
    /// y of the default row of bins, metres (default 0.45).
    pub bin_row_y_m: f64,
    /// x of the first default bin, metres (default 0.20).
    pub bin_row_x0_m: f64,
    /// x of the last default bin, metres (default 0.60).
    pub bin_row_x1_m: f64,
    /// Height of the release above a bin, metres (default 0.10).
    pub release_height_m: f64,
    /// Length of the tool (gripper) along the flange axis, metres (default 0.15).
    pub tool_m: f64,
    /// Height of the approach above a pick and of the retreat above a bin, metres (default 0.10).
    pub approach_m: f64,
    /// Joint speed limit, rad/s (default 1.05, URScript's movej default).
    pub joint_speed: f64,
    /// Joint acceleration limit, rad/s² (default 1.4).
    pub joint_accel: f64,
    /// The volume the tool may be in (default: radius 0.15..0.85 m, height -0.05..0.60 m).
    pub workspace: Workspace,
    /// The arm: the simulator or a UR controller (default sim).
    pub driver: Driver,
    /// Address of the UR controller with the UR driver (default "127.0.0.1").
    pub ur_host: String,
    /// The controller's secondary interface (URScript) port (default 30002).
    pub ur_script_port: u16,
    /// The controller's RTDE port (default 30004).
    pub ur_rtde_port: u16,
    /// Real seconds per simulated second of the simulator (default 0: do not wait, only account
    /// simulated time).
    pub time_scale: f64,
    /// How long a decision waits for its session's manifest, milliseconds (default 5000).
    pub manifest_wait_ms: u64,
    /// How long a manifest is known without a decision before the bridge asks the cell for the
    /// decision, milliseconds (default 10 000).
    pub await_first_ms: u64,
    /// The longest time between two asks for a missing decision (the interval doubles from
    /// `await_first_ms`), milliseconds (default 60 000).
    pub await_max_ms: u64,
    /// How long after its manifest the bridge stops asking for a session's decision,
    /// milliseconds (default 1 800 000, 30 min).
    pub await_give_up_ms: u64,
    /// Objects a bin takes before it must be emptied (default none: no limit). A pick into a
    /// full bin is rejected (the object stays where it is, and the bin memory forgets it) until
    /// the operator says the bin was emptied (`urs bins empty <bin>`); the counts are the
    /// journal's, so they survive a restart.
    pub bin_capacity: Option<u64>,
}

impl Default for ArmConfig {
    fn default() -> Self {
        Self {
            cell: "cell0".into(),
            arm: "arm0".into(),
            journal: None,
            bins_file: None,
            bins: None,
            bin_row_y_m: 0.45,
            bin_row_x0_m: 0.20,
            bin_row_x1_m: 0.60,
            release_height_m: 0.10,
            tool_m: 0.15,
            approach_m: 0.10,
            joint_speed: 1.05,
            joint_accel: 1.4,
            workspace: Workspace::default(),
            driver: Driver::Sim,
            ur_host: "127.0.0.1".into(),
            ur_script_port: UR_SCRIPT_PORT,
            ur_rtde_port: UR_RTDE_PORT,
            time_scale: 0.0,
            manifest_wait_ms: 5_000,
            await_first_ms: 10_000,
            await_max_ms: 60_000,
            await_give_up_ms: 30 * 60 * 1000,
            bin_capacity: None,
        }
    }
}

impl ArmConfig {
    /// Reads the bins file (if any, and not read yet) into [`ArmConfig::bins`]: done once, when
    /// the node starts, never per decision.
    pub fn resolve(mut self) -> Result<Self, ConfigError> {
        if let (None, Some(path)) = (&self.bins, &self.bins_file) {
            let text = std::fs::read_to_string(path).map_err(|source| ConfigError::BinsRead {
                path: path.clone(),
                source,
            })?;
            let poses: Vec<Pose> =
                serde_json::from_str(&text).map_err(|source| ConfigError::BinsParse {
                    path: path.clone(),
                    source,
                })?;
            self.bins = Some(poses);
        }
        Ok(self)
    }

    /// The motion planner this configuration describes.
    pub fn planner(&self) -> Result<Planner, ConfigError> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !(ok(self.joint_speed) && ok(self.joint_accel)) {
            return Err(ConfigError::Limits {
                speed: self.joint_speed,
                accel: self.joint_accel,
            });
        }
        if !(self.tool_m.is_finite() && self.approach_m.is_finite() && self.approach_m >= 0.0) {
            return Err(ConfigError::Lengths {
                tool_m: self.tool_m,
                approach_m: self.approach_m,
            });
        }
        Ok(Planner {
            kinematics: UrKinematics::ur5e(self.tool_m),
            limits: Limits::uniform(self.joint_speed, self.joint_accel),
            workspace: self.workspace,
            approach_m: self.approach_m,
            ..Planner::default()
        })
    }

    /// The poses above the bins of a decision sorting into `k` bins: the listed bins (all of
    /// them, at least `k`), or a default row of `k` bins from `bin_row_x0_m` to `bin_row_x1_m`.
    /// A bins file not yet [resolved](ArmConfig::resolve) is read here (once per call).
    pub fn bin_poses(&self, k: u32) -> Result<Vec<Pose>, ConfigError> {
        let listed = match &self.bins {
            Some(b) => Some((b.clone(), "the configuration".to_string())),
            None => match &self.bins_file {
                Some(path) => {
                    let resolved = self.clone().resolve()?;
                    resolved
                        .bins
                        .map(|b| (b, format!("bins file {}", path.display())))
                }
                None => None,
            },
        };
        if let Some((poses, source_name)) = listed {
            if poses.len() < k as usize {
                return Err(ConfigError::TooFewBins {
                    source_name,
                    listed: poses.len(),
                    needed: k,
                });
            }
            return Ok(poses);
        }
        Ok((0..k)
            .map(|b| {
                let t = if k > 1 {
                    f64::from(b) / f64::from(k - 1)
                } else {
                    0.5
                };
                Pose {
                    x_m: self.bin_row_x0_m + t * (self.bin_row_x1_m - self.bin_row_x0_m),
                    y_m: self.bin_row_y_m,
                    z_m: self.release_height_m,
                    yaw_rad: 0.0,
                }
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_row_spans_the_configured_x_range() {
        let c = ArmConfig::default();
        let bins = c.bin_poses(3).unwrap();
        assert_eq!(bins.len(), 3);
        assert!((bins[0].x_m - 0.20).abs() < 1e-12 && (bins[2].x_m - 0.60).abs() < 1e-12);
        assert!((bins[1].y_m - 0.45).abs() < 1e-12 && (bins[1].z_m - 0.10).abs() < 1e-12);
        assert!((c.bin_poses(1).unwrap()[0].x_m - 0.40).abs() < 1e-12);
    }

    #[test]
    fn a_bins_file_is_read_once_and_travels_in_the_config() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bins.json");
        let poses = vec![
            Pose {
                x_m: 0.3,
                y_m: 0.4,
                z_m: 0.1,
                yaw_rad: 0.0,
            };
            2
        ];
        std::fs::write(&path, serde_json::to_string(&poses).unwrap()).unwrap();
        let c = ArmConfig {
            bins_file: Some(path.clone()),
            ..ArmConfig::default()
        }
        .resolve()
        .unwrap();
        assert_eq!(c.bins.as_deref(), Some(&poses[..]));
        std::fs::remove_file(&path).unwrap();
        // The file is gone: the resolved value still plans, and so does its JSON round trip.
        let back: ArmConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        assert_eq!(back.bin_poses(2).unwrap(), poses);
        assert!(matches!(
            back.bin_poses(3),
            Err(ConfigError::TooFewBins { listed: 2, .. })
        ));
    }

    #[test]
    fn an_empty_json_object_is_the_default() {
        let c: ArmConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(c, ArmConfig::default());
    }

    #[test]
    fn bad_limits_are_refused() {
        let c = ArmConfig {
            joint_speed: 0.0,
            ..ArmConfig::default()
        };
        assert!(matches!(c.planner(), Err(ConfigError::Limits { .. })));
        let c = ArmConfig {
            approach_m: -1.0,
            ..ArmConfig::default()
        };
        assert!(matches!(c.planner(), Err(ConfigError::Lengths { .. })));
    }
}
