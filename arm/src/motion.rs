//! Pick-and-place planning: the seven steps of one object (approach above it, descend, grasp,
//! lift, travel above its bin, release, retreat) as joint moves from inverse kinematics, each a
//! synchronised trapezoidal segment, every target and the path between checked against the
//! workspace and the joint limits before anything moves.

use urs_protocol::Pose;

use crate::kinematics::{position, top_down, IkError, Joints, UrKinematics};
use crate::trajectory::{Limits, Segment};
use crate::workspace::{ArmError, Workspace};

/// One step of a pick and place.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// A joint move.
    Move(Segment),
    /// Close (grasp) or open (release) the gripper; the arm holds still for `ms`.
    Grip {
        /// True to grasp.
        closed: bool,
        /// How long the gripper takes, milliseconds.
        ms: u64,
    },
}

/// The planned motion of one command.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    /// The steps, in order.
    pub steps: Vec<Step>,
}

impl Motion {
    /// Joint targets of the moves, in order.
    pub fn joint_targets(&self) -> Vec<Joints> {
        self.steps
            .iter()
            .filter_map(|s| match s {
                Step::Move(m) => Some(m.end),
                Step::Grip { .. } => None,
            })
            .collect()
    }

    /// Planned duration, milliseconds.
    pub fn duration_ms(&self) -> u64 {
        let s: f64 = self
            .steps
            .iter()
            .map(|s| match s {
                Step::Move(m) => m.duration_s(),
                Step::Grip { ms, .. } => *ms as f64 / 1000.0,
            })
            .sum();
        (s * 1000.0).round() as u64
    }

    /// Joints at the end of the motion.
    pub fn final_joints(&self) -> Option<Joints> {
        self.joint_targets().last().copied()
    }
}

/// Plans pick-and-place motions of a UR arm.
#[derive(Debug, Clone)]
pub struct Planner {
    /// The arm's kinematics.
    pub kinematics: UrKinematics,
    /// Joint speed and acceleration limits.
    pub limits: Limits,
    /// The volume the tool may be in.
    pub workspace: Workspace,
    /// Height of the approach and retreat above the pick and place poses, metres.
    pub approach_m: f64,
    /// Time to close the gripper, milliseconds.
    pub grasp_ms: u64,
    /// Time to open it, milliseconds.
    pub release_ms: u64,
}

impl Default for Planner {
    fn default() -> Self {
        Self {
            kinematics: UrKinematics::ur5e(0.15),
            // URScript's movej defaults (1.05 rad/s, 1.4 rad/s²), well under a UR5e's 180°/s.
            limits: Limits::uniform(1.05, 1.4),
            workspace: Workspace::default(),
            approach_m: 0.10,
            grasp_ms: 300,
            release_ms: 200,
        }
    }
}

/// The home pose: the tool pointing down, 35 cm above the base plane, in front of the arm.
pub const HOME_POSE: Pose = Pose {
    x_m: 0.35,
    y_m: 0.0,
    z_m: 0.35,
    yaw_rad: 0.0,
};

/// The elbow-up configuration the home position is solved near.
/// (At zero joints a UR arm points along -x: facing +x is a half turn of the base.)
pub const HOME_SEED: Joints = [
    std::f64::consts::PI,
    -1.2,
    1.6,
    -1.9,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

impl Planner {
    /// Joints of the home pose (the seed itself should the tool make it unreachable).
    pub fn home(&self) -> Joints {
        self.kinematics
            .inverse(&top_down(&HOME_POSE), &HOME_SEED)
            .unwrap_or(HOME_SEED)
    }

    /// Inverse kinematics of a top-down tool pose, closest to `current`, after the workspace check.
    pub fn solve(
        &self,
        what: &'static str,
        pose: &Pose,
        current: &Joints,
    ) -> Result<Joints, ArmError> {
        self.workspace.check(what, pose)?;
        self.kinematics
            .inverse(&top_down(pose), current)
            .map_err(|e: IkError| ArmError::Unreachable {
                what,
                x: pose.x_m,
                y: pose.y_m,
                z: pose.z_m,
                why: e.to_string(),
            })
    }

    /// Plans the pick of the object at `pick` and its release at `place`, starting at `current`.
    pub fn plan(&self, pick: &Pose, place: &Pose, current: &Joints) -> Result<Motion, ArmError> {
        if !self.kinematics.within_limits(current) {
            return Err(ArmError::JointLimit {
                what: "current joints",
                joints: *current,
            });
        }
        let up = |p: &Pose| Pose {
            z_m: p.z_m + self.approach_m,
            ..*p
        };
        let above_pick = self.solve("approach above the pick pose", &up(pick), current)?;
        let at_pick = self.solve("pick pose", pick, &above_pick)?;
        let lifted = self.solve("lift above the pick pose", &up(pick), &at_pick)?;
        let at_place = self.solve("place pose", place, &lifted)?;
        let retreat = self.solve("retreat above the place pose", &up(place), &at_place)?;
        let seg = |label, a: Joints, b: Joints| Segment::new(label, a, b, &self.limits);
        let steps = vec![
            Step::Move(seg("approach", *current, above_pick)),
            Step::Move(seg("descend", above_pick, at_pick)),
            Step::Grip {
                closed: true,
                ms: self.grasp_ms,
            },
            Step::Move(seg("lift", at_pick, lifted)),
            Step::Move(seg("travel", lifted, at_place)),
            Step::Grip {
                closed: false,
                ms: self.release_ms,
            },
            Step::Move(seg("retreat", at_place, retreat)),
        ];
        let motion = Motion { steps };
        self.check_path(&motion)?;
        Ok(motion)
    }

    /// Checks the tool stays inside the workspace all along the joint-space path, not only at the
    /// targets (a joint move sweeps a curve).
    fn check_path(&self, motion: &Motion) -> Result<(), ArmError> {
        for step in &motion.steps {
            let Step::Move(seg) = step else { continue };
            let n = 32;
            for i in 0..=n {
                let t = seg.duration_s() * f64::from(i) / f64::from(n);
                let (q, _, _) = seg.sample(t);
                if !self.kinematics.within_limits(&q) {
                    return Err(ArmError::JointLimit {
                        what: seg.label,
                        joints: q,
                    });
                }
                let p = position(&self.kinematics.forward(&q));
                let pose = Pose {
                    x_m: p[0],
                    y_m: p[1],
                    z_m: p[2],
                    yaw_rad: 0.0,
                };
                self.workspace
                    .check(seg.label, &pose)
                    .map_err(|e| match e {
                        ArmError::OutOfReach { x, y, z, why, .. } => ArmError::OutOfReach {
                            what: seg.label,
                            x,
                            y,
                            z,
                            why: format!("the path leaves the workspace: {why}"),
                        },
                        other => other,
                    })?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::position_error;

    fn pose(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
        Pose {
            x_m: x,
            y_m: y,
            z_m: z,
            yaw_rad: yaw,
        }
    }

    #[test]
    fn a_pick_and_place_reaches_every_target_within_limits() {
        let p = Planner::default();
        let pick = pose(0.45, -0.2, 0.0, 0.7);
        let place = pose(0.3, 0.45, 0.1, 0.0);
        let home = p.home();
        let m = p.plan(&pick, &place, &home).unwrap();
        let targets = m.joint_targets();
        assert_eq!(targets.len(), 5);
        let expect = [
            pose(0.45, -0.2, 0.1, 0.7),
            pick,
            pose(0.45, -0.2, 0.1, 0.7),
            place,
            pose(0.3, 0.45, 0.2, 0.0),
        ];
        for (q, e) in targets.iter().zip(expect.iter()) {
            let err = position_error(&p.kinematics.forward(q), &top_down(e));
            assert!(err < 1e-4, "{err} m from {e:?}");
        }
        // Every move starts where the previous one ended, and each respects the limits.
        let mut at = home;
        for s in &m.steps {
            if let Step::Move(seg) = s {
                assert_eq!(seg.start, at);
                for i in 0..=200 {
                    let (_, qd, qdd) = seg.sample(seg.duration_s() * f64::from(i) / 200.0);
                    for j in 0..6 {
                        assert!(qd[j].abs() <= p.limits.velocity[j] + 1e-9);
                        assert!(qdd[j].abs() <= p.limits.acceleration[j] + 1e-9);
                    }
                }
                at = seg.end;
            }
        }
        assert!(m.duration_ms() > 1000, "{} ms", m.duration_ms());
    }

    #[test]
    fn unreachable_targets_are_refused_before_motion() {
        let p = Planner::default();
        let place = pose(0.3, 0.45, 0.1, 0.0);
        let home = p.home();
        let e = p
            .plan(&pose(2.0, 0.0, 0.0, 0.0), &place, &home)
            .unwrap_err();
        assert!(e.to_string().contains("outside the workspace"), "{e}");
        // Inside the annulus but too low for the arm to point down there: IK says why.
        let mut wide = Planner::default();
        wide.workspace.max_radius_m = 2.0;
        let e = wide
            .plan(&pose(0.95, 0.0, 0.0, 0.0), &place, &home)
            .unwrap_err();
        assert!(e.to_string().contains("out of reach"), "{e}");
        let mut bad = home;
        bad[2] = 4.0;
        assert!(matches!(
            p.plan(&pose(0.4, 0.0, 0.0, 0.0), &place, &bad),
            Err(ArmError::JointLimit { .. })
        ));
    }
}
