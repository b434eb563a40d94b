//! The simulated arm: follows each segment's time law in simulated time.

use std::time::Duration;

use urs_arm::{Joints, Segment};

use super::{Arm, ArmFuture};

/// A simulated arm: follows each segment's time law in simulated time, and in real time too
/// when `time_scale` > 0 (so that an emergency stop can catch it mid-move).
#[derive(Debug, Clone)]
pub struct SimArm {
    joints: Joints,
    elapsed: Duration,
    time_scale: f64,
    gripper_closed: bool,
}

impl SimArm {
    /// A simulated arm at `home`; `time_scale` real seconds per simulated second (0: no waiting).
    pub fn new(home: Joints, time_scale: f64) -> Self {
        Self {
            joints: home,
            elapsed: Duration::ZERO,
            time_scale: if time_scale.is_finite() {
                time_scale.max(0.0)
            } else {
                0.0
            },
            gripper_closed: false,
        }
    }

    /// The same arm, standing at `joints` (where a real arm was left by a crash or a halt).
    pub fn at(mut self, joints: Joints) -> Self {
        self.joints = joints;
        self
    }

    /// Whether the gripper is closed.
    pub fn gripper_closed(&self) -> bool {
        self.gripper_closed
    }
}

/// Real-time step of the simulation when it waits: joint states are updated this often.
const SIM_STEP: Duration = Duration::from_millis(10);

impl Arm for SimArm {
    fn joints(&self) -> Joints {
        self.joints
    }

    fn time_ms(&self) -> u64 {
        self.elapsed.as_millis() as u64
    }

    fn read_joints(&mut self) -> ArmFuture<'_, Joints> {
        Box::pin(async move { Ok(self.joints) })
    }

    fn move_joints<'a>(&'a mut self, segment: &'a Segment) -> ArmFuture<'a, ()> {
        Box::pin(async move {
            let total = segment.duration_s();
            if self.time_scale > 0.0 && total > 0.0 {
                let step_sim = SIM_STEP.as_secs_f64() / self.time_scale;
                let mut t = 0.0;
                while t < total {
                    tokio::time::sleep(SIM_STEP).await;
                    let dt = step_sim.min(total - t);
                    t += dt;
                    self.elapsed += Duration::from_secs_f64(dt);
                    self.joints = segment.sample(t).0;
                }
            } else {
                self.elapsed += Duration::from_secs_f64(total);
            }
            self.joints = segment.end;
            Ok(())
        })
    }

    fn grip(&mut self, closed: bool, ms: u64) -> ArmFuture<'_, ()> {
        Box::pin(async move {
            let d = Duration::from_millis(ms);
            if self.time_scale > 0.0 {
                tokio::time::sleep(d.mul_f64(self.time_scale)).await;
            }
            self.elapsed += d;
            self.gripper_closed = closed;
            Ok(())
        })
    }

    fn halt(&mut self) -> ArmFuture<'_, ()> {
        // The simulated arm has no momentum: dropping the move already froze it where it was.
        Box::pin(async { Ok(()) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_arm::{Planner, Step};
    use urs_protocol::Pose;

    fn pose(x: f64, y: f64, z: f64) -> Pose {
        Pose {
            x_m: x,
            y_m: y,
            z_m: z,
            yaw_rad: 0.0,
        }
    }

    #[tokio::test]
    async fn the_simulated_arm_follows_the_plan_in_simulated_time() {
        let planner = Planner::default();
        let mut arm = SimArm::new(planner.home(), 0.0);
        let m = planner
            .plan(&pose(0.4, 0.0, 0.0), &pose(0.2, 0.45, 0.1), &arm.joints())
            .unwrap();
        for s in &m.steps {
            match s {
                Step::Move(seg) => arm.move_joints(seg).await.unwrap(),
                Step::Grip { closed, ms } => arm.grip(*closed, *ms).await.unwrap(),
            }
        }
        assert_eq!(Some(arm.joints()), m.final_joints());
        assert!(!arm.gripper_closed());
        assert!((arm.time_ms() as i64 - m.duration_ms() as i64).abs() <= 1);
    }

    #[tokio::test]
    async fn a_dropped_move_leaves_the_arm_part_way() {
        let planner = Planner::default();
        let home = planner.home();
        let mut arm = SimArm::new(home, 1.0);
        let m = planner
            .plan(&pose(0.6, -0.3, 0.0), &pose(0.2, 0.45, 0.1), &arm.joints())
            .unwrap();
        let Step::Move(first) = &m.steps[0] else {
            panic!("first step is a move")
        };
        assert!(first.duration_s() > 0.3);
        let r = tokio::time::timeout(Duration::from_millis(150), arm.move_joints(first)).await;
        assert!(r.is_err(), "still moving");
        let q = arm.joints();
        assert_ne!(q, home);
        assert_ne!(q, first.end);
    }
}
