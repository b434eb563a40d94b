//! The command-line options of every node: clap lives here, in the `urs` binary, and each
//! options struct turns into its node's plain serde configuration (`into_config`).

pub mod arm;
pub mod camera;
pub mod consensus;
pub mod recorder;
pub mod replay;
pub mod worker;
