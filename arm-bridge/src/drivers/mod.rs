//! The arms the bridge drives: the [`Arm`] interface, the simulator and a Universal Robots
//! controller (URScript on the secondary interface, state over RTDE).

mod arm;
pub mod rtde;
pub mod sim;
pub mod ur;

pub use arm::{Arm, ArmFuture};
pub use sim::SimArm;
pub use ur::{UrArm, UrConfig};
