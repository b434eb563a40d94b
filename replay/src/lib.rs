//! What a recording is good for after the fact: `info` (what it holds), `replay` (republish it to
//! Zenoh) and `verify` (re-run its inputs and compare every output, bit for bit).

pub mod info;
pub mod replay;
pub mod verify;

pub use info::{info, Info};
pub use replay::{replay, Rate, ReplayArgs, ReplayReport};
pub use verify::{recorded_feature_space, verify, Verdict, VerifyError, VerifyOptions};
