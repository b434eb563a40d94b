//! The arm without I/O: what the arm-bridge node decides and `urs verify` re-plans, with no bus,
//! no runtime and no driver.
//!
//! - [`kinematics`]: a UR5e's forward and inverse kinematics.
//! - [`trajectory`]: synchronised trapezoidal joint segments under speed and acceleration limits.
//! - [`motion`]: the [`Planner`] of one pick and place (seven steps), checked against the
//!   [`Workspace`] and the joint limits.
//! - [`plan()`] and [`expected_commands`]: a decision as the ordered arm commands the bridge sends.
//! - [`config`]: [`ArmConfig`], the node's configuration with its bins resolved.
//! - [`journal`]: the exactly-once [`Journal`] of accepted decisions, finished commands and the
//!   emergency stop.

pub mod config;
pub mod journal;
pub mod kinematics;
pub mod motion;
pub mod plan;
pub mod trajectory;
pub mod workspace;

pub use config::{ArmConfig, ConfigError, Driver};
pub use journal::{Journal, JournalError};
pub use kinematics::{Joints, UrKinematics};
pub use motion::{Motion, Planner, Step, HOME_POSE, HOME_SEED};
pub use plan::{check_fits, expected_commands, expected_commands_for, plan, PlanError};
pub use trajectory::{Limits, Segment};
pub use workspace::{ArmError, Workspace};
