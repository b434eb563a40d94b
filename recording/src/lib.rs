//! The urs recording format, with no transport: what a recorder writes and what the offline tools
//! (`urs info`, `urs replay`, `urs verify`) read.
//!
//! - [`McapSink`] writes one MCAP file: a channel per cell and message kind
//!   (`urs/<cell>/Features`, ...; [`layout`]), each message in a small envelope with the Zenoh
//!   key it arrived on, one schema per message kind (the protocol's schema texts), chunks with
//!   message indexes and a summary, plus viewable copies on channels of their own. A frame is
//!   stored once, as the cell's camera image that holds the urs frame whole ([`frame_image`]).
//! - [`SplitWriter`] is a sink that starts a new file past a size or a time span
//!   ([`SplitPolicy`]), into a named file and its `-0001` parts or into a folder, numbered on
//!   from the files already there ([`Output`]), never overwriting one.
//! - [`MessageReader`] streams a file in bounded memory (one chunk at a time);
//!   [`Recording`] holds a file's messages ([`RecordedMessage`]s, with their keys, in both the
//!   keyed layout and the first, per-key one) and metadata records; [`Recording::decoded`]
//!   gives each urs message through `urs_protocol::decode_keyed`; [`recover`] rewrites the
//!   readable part of a damaged file.
//!
//! The bytes written depend only on what is written, so the same input gives the same file.

mod error;
pub mod frame_image;
pub mod layout;
pub mod read;
mod split;
pub mod viewable;
mod write;

pub use error::RecordingError;
pub use read::{recover, MessageReader, RecordedMessage, Recording, Recovered};
pub use split::{split_path, Output, SplitPolicy, SplitWriter};
pub use viewable::{json_schema, json_schema_name, ViewSchema, ViewableCopy, Viewables};
pub use write::{Dropped, McapSink, RecordingSummary, SinkOptions};
