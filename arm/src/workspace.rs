//! The workspace envelope and why the arm refuses or fails a command.

use serde::{Deserialize, Serialize};
use urs_protocol::Pose;

use crate::kinematics::Joints;

/// Why the arm refuses or fails a command.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ArmError {
    /// A target lies outside the cell's workspace envelope.
    #[error("{what} ({x:.3}, {y:.3}, {z:.3}) m is outside the workspace: {why}")]
    OutOfReach {
        what: &'static str,
        x: f64,
        y: f64,
        z: f64,
        why: String,
    },
    /// Inverse kinematics has no solution for a target.
    #[error("{what} ({x:.3}, {y:.3}, {z:.3}) m is unreachable: {why}")]
    Unreachable {
        what: &'static str,
        x: f64,
        y: f64,
        z: f64,
        why: String,
    },
    /// Joints outside their limits.
    #[error("{what}: joints {joints:?} outside the joint limits")]
    JointLimit { what: &'static str, joints: Joints },
    /// The emergency stop halted the motion.
    #[error("emergency stop: {0}")]
    Halted(String),
    /// The controller failed or did not answer.
    #[error("controller: {0}")]
    Driver(String),
}

/// A reachable workspace: an annulus around the base and a height range (a UR5e reaches 850 mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Workspace {
    /// Closest reachable radius, metres (default 0.15).
    pub min_radius_m: f64,
    /// Farthest reachable radius, metres (default 0.85).
    pub max_radius_m: f64,
    /// Lowest reachable z, metres (default -0.05).
    pub min_z_m: f64,
    /// Highest reachable z, metres (default 0.60).
    pub max_z_m: f64,
}

impl Default for Workspace {
    fn default() -> Self {
        Self {
            min_radius_m: 0.15,
            max_radius_m: 0.85,
            min_z_m: -0.05,
            max_z_m: 0.60,
        }
    }
}

impl Workspace {
    /// Checks that a pose is inside the envelope.
    pub fn check(&self, what: &'static str, p: &Pose) -> Result<(), ArmError> {
        let r = p.x_m.hypot(p.y_m);
        let why = if !(p.x_m.is_finite() && p.y_m.is_finite() && p.z_m.is_finite()) {
            Some("non-finite coordinate".to_string())
        } else if r < self.min_radius_m || r > self.max_radius_m {
            Some(format!(
                "radius {r:.3} m not in [{:.2}, {:.2}]",
                self.min_radius_m, self.max_radius_m
            ))
        } else if p.z_m < self.min_z_m || p.z_m > self.max_z_m {
            Some(format!(
                "height not in [{:.2}, {:.2}]",
                self.min_z_m, self.max_z_m
            ))
        } else {
            None
        };
        match why {
            None => Ok(()),
            Some(why) => Err(ArmError::OutOfReach {
                what,
                x: p.x_m,
                y: p.y_m,
                z: p.z_m,
                why,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, y: f64, z: f64) -> Pose {
        Pose {
            x_m: x,
            y_m: y,
            z_m: z,
            yaw_rad: 0.0,
        }
    }

    #[test]
    fn out_of_reach_is_refused() {
        let w = Workspace::default();
        let err = w
            .check("pick pose", &pose(1.2, 0.0, 0.0))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("pick pose") && err.contains("outside the workspace"),
            "{err}"
        );
        assert!(w.check("p", &pose(0.05, 0.0, 0.0)).is_err());
        assert!(w.check("p", &pose(0.4, 0.0, 2.0)).is_err());
        assert!(w.check("p", &pose(f64::NAN, 0.0, 0.0)).is_err());
    }
}
