//! The arm interface every driver implements.

use std::future::Future;
use std::pin::Pin;

use urs_arm::{ArmError, Joints, Segment};

/// What an arm's asynchronous operations return.
pub type ArmFuture<'a, T> = Pin<Box<dyn Future<Output = Result<T, ArmError>> + Send + 'a>>;

/// An arm that executes planned joint moves and works a gripper. Implementations:
/// [`super::SimArm`] (simulated time) and [`super::UrArm`] (a Universal Robots controller). A
/// future dropped before it finishes (the emergency stop) leaves the arm where it got to;
/// [`Arm::halt`] then stops it.
pub trait Arm: Send + Sync {
    /// Joint angles now (the last known state).
    fn joints(&self) -> Joints;
    /// Motion time since the arm started, milliseconds (simulated or the controller's clock).
    fn time_ms(&self) -> u64;
    /// Asks the arm itself where it is now (a fresh controller state, not the last remembered
    /// one). The bridge plans every command from this after a restart, a halt or a failure, never
    /// from where it thought the arm was.
    fn read_joints(&mut self) -> ArmFuture<'_, Joints>;
    /// Executes one joint move; returns once the arm is at its end, at rest.
    fn move_joints<'a>(&'a mut self, segment: &'a Segment) -> ArmFuture<'a, ()>;
    /// Closes (grasps) or opens (releases) the gripper, taking `ms`.
    fn grip(&mut self, closed: bool, ms: u64) -> ArmFuture<'_, ()>;
    /// Stops any motion at once.
    fn halt(&mut self) -> ArmFuture<'_, ()>;
}
