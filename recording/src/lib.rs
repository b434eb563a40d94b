//! The urs recording format, with no transport: what a recorder writes and what the offline tools
//! (`urs info`, `urs replay`, `urs verify`) read.
//!
//! - [`McapSink`] writes one MCAP file: one channel per key, one schema per message kind (the
//!   protocol's schema texts), zstd chunks, message indexes and a summary, plus viewable JSON copies
//!   of frames (Foxglove `CompressedImage`) and decisions.
//! - [`SplitWriter`] is a sink that starts a new file (`<name>-0001.mcap`, ...) past a size or a
//!   time span ([`SplitPolicy`]).
//! - [`Recording`] reads a whole file back ([`RecordedMessage`]s and metadata records);
//!   [`Recording::decoded`] gives each urs message through `urs_protocol::decode_keyed`;
//!   [`recover`] rewrites the readable part of a damaged file.
//!
//! The bytes written depend only on what is written, so the same input gives the same file.

mod error;
pub mod read;
mod split;
mod write;

pub use error::RecordingError;
pub use read::{recover, RecordedMessage, Recording, Recovered};
pub use split::{split_path, SplitPolicy, SplitWriter};
pub use write::{viz_camera_topic, viz_decision_topic, McapSink, RecordingSummary};
