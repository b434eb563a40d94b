//! What a recording is good for after the fact: `info` (what it holds), `replay` (republish it to
//! Zenoh) and `verify` (re-run its inputs with the recorded configuration and compare every
//! output, bit for bit). `info` and `verify` are offline: they link the recording format and the
//! pure crates (`urs-embed`, `urs-decide`, `urs-arm`), never a node.

mod arm_check;
pub mod cache;
pub mod configs;
pub mod info;
pub mod memory;
pub mod replay;
pub mod scan;
mod stream;
mod verdict;
pub mod verify;

pub use info::{info, info_file, Info, InfoBuilder};
pub use replay::{replay, replay_file, BadRate, Rate, ReplayError, ReplayOptions, ReplayReport};
pub use scan::{Scanned, Source, Span};
pub use verify::{
    embedding_for, joinable, recorded_feature_space, verify, verify_joined, ConfigUsed,
    EmbeddingUsed, Outcome, SessionVerdict, Verdict, VerifyError, VerifyOptions,
};
