//! Errors of writing and reading recordings.

use std::path::PathBuf;

/// Why a recording cannot be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The file or its folder cannot be created, written or read.
    #[error("recording {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the file system said.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP writer failed.
    #[error("recording {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What the MCAP writer said.
        #[source]
        source: mcap::McapError,
    },
    /// A viewable JSON copy cannot be serialised.
    #[error("recording {path}: viewable copy: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What serde_json said.
        #[source]
        source: serde_json::Error,
    },
    /// The file is not MCAP at all.
    #[error("recording {path}: not a readable MCAP file: {source}")]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What the MCAP reader said.
        #[source]
        source: mcap::McapError,
    },
    /// The file is MCAP but damaged (e.g. its recorder was killed): [`crate::recover`] saves its
    /// complete chunks.
    #[error("recording {path}: damaged MCAP file ({source}); try `urs record --recover`")]
    Damaged {
        /// The file.
        path: PathBuf,
        /// What the MCAP reader said.
        #[source]
        source: mcap::McapError,
    },
    /// The file exists and the writer was not told to replace it.
    #[error("recording {path}: the file exists (a recorder never overwrites one; remove it, or pass --overwrite)")]
    Exists {
        /// The file.
        path: PathBuf,
    },
    /// A key too long for the envelope (more than 65535 bytes).
    #[error("recording {path}: a key of {len} bytes is too long to record")]
    KeyTooLong {
        /// The file.
        path: PathBuf,
        /// The key's length.
        len: usize,
    },
    /// The recorder's files reached the most bytes they may take (`--max-total-bytes`).
    #[error(
        "recording {path}: stopped: --max-total-bytes {limit} reached ({used} bytes in {dir})"
    )]
    QuotaReached {
        /// The file being written.
        path: PathBuf,
        /// The folder of the recorder's files.
        dir: PathBuf,
        /// The limit.
        limit: u64,
        /// Bytes used (earlier files plus what this recorder wrote).
        used: u64,
    },
}
