//! The crash-safe record of the sessions camera-edge has open: one small file per session,
//! `<state-dir>/<cell>/<session>.open`, written (and fsync'd, with its folder) before the
//! manifest goes out and removed once the session has its end. The process that runs the
//! session holds an exclusive lock on its file, so a record whose lock can be taken belongs to a
//! camera-edge that died (kill -9, a crash, a power cut): [`StateDir::orphans`] finds those, for
//! the restarted camera-edge to settle (see [`crate::recovery::recover_open_sessions`]).

use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Errors of the state folder.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A file or folder of the state folder cannot be written or read.
    #[error("state {}: {source}", .path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: std::io::Error,
    },
    /// A record cannot be encoded.
    #[error("state {}: {source}", .path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: serde_json::Error,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What the record of an open session says.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct OpenSession {
    /// Cell id.
    pub cell: String,
    /// Session id.
    pub session: String,
    /// When it was opened (wall clock, ns since the epoch).
    pub opened_ns: u64,
    /// The process that ran it.
    pub pid: u32,
}

/// The state folder of camera-edge.
#[derive(Debug, Clone)]
pub struct StateDir {
    root: PathBuf,
}

/// The record of a session this process runs, locked while it lives. Dropping it without
/// [`OpenRecord::close`] leaves the record for a restart to find (as a crash would).
#[derive(Debug)]
pub struct OpenRecord {
    path: PathBuf,
    dir: PathBuf,
    _lock: File,
    /// What the record says.
    pub session: OpenSession,
}

fn sync_dir(dir: &Path) -> Result<(), RecordError> {
    File::open(dir).and_then(|d| d.sync_all()).map_err(io(dir))
}

impl StateDir {
    /// The state folder at `root` (created when first written).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        StateDir { root: root.into() }
    }

    /// Its path.
    pub fn path(&self) -> &Path {
        &self.root
    }

    fn cell_dir(&self, cell: &str) -> PathBuf {
        self.root.join(cell)
    }

    /// Records `session` of `cell` as open, durably (file and folder fsync'd), and locks it.
    pub fn open(&self, session: OpenSession) -> Result<OpenRecord, RecordError> {
        let dir = self.cell_dir(&session.cell);
        fs::create_dir_all(&dir).map_err(io(&dir))?;
        let path = dir.join(format!("{}.open", session.session));
        let tmp = dir.join(format!(".{}.open.tmp", session.session));
        let bytes = serde_json::to_vec(&session).map_err(|source| RecordError::Json {
            path: path.clone(),
            source,
        })?;
        let mut file = OpenOptions::new()
            .create(true)
            .write(true)
            .truncate(true)
            .open(&tmp)
            .map_err(io(&tmp))?;
        // Locked before it has its name: nobody can take it for an orphan.
        file.lock().map_err(io(&tmp))?;
        file.write_all(&bytes).map_err(io(&tmp))?;
        file.sync_all().map_err(io(&tmp))?;
        fs::rename(&tmp, &path).map_err(io(&path))?;
        sync_dir(&dir)?;
        Ok(OpenRecord {
            path,
            dir,
            _lock: file,
            session,
        })
    }

    /// The open sessions of `cell` whose camera-edge is gone (their lock is free), each locked
    /// now by this process. A record that cannot be read is reported by its file name.
    pub fn orphans(&self, cell: &str) -> Result<Vec<OpenRecord>, RecordError> {
        let dir = self.cell_dir(cell);
        let entries = match fs::read_dir(&dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(io(&dir)(e)),
        };
        let mut found = Vec::new();
        for entry in entries {
            let path = entry.map_err(io(&dir))?.path();
            let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            let Some(sid) = name.strip_suffix(".open") else {
                continue;
            };
            if name.starts_with('.') {
                continue;
            }
            let file = File::open(&path).map_err(io(&path))?;
            match file.try_lock() {
                Ok(()) => {}
                // A live camera-edge runs it.
                Err(TryLockError::WouldBlock) => continue,
                Err(TryLockError::Error(e)) => return Err(io(&path)(e)),
            }
            let text = fs::read(&path).map_err(io(&path))?;
            let session = serde_json::from_slice::<OpenSession>(&text).unwrap_or(OpenSession {
                cell: cell.to_string(),
                session: sid.to_string(),
                opened_ns: 0,
                pid: 0,
            });
            found.push(OpenRecord {
                path,
                dir: dir.clone(),
                _lock: file,
                session,
            });
        }
        found.sort_by(|a, b| a.session.session.cmp(&b.session.session));
        Ok(found)
    }
}

impl OpenRecord {
    /// The session has its end: the record goes, durably.
    pub fn close(self) -> Result<(), RecordError> {
        fs::remove_file(&self.path).map_err(io(&self.path))?;
        sync_dir(&self.dir)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn open(cell: &str, session: &str) -> OpenSession {
        OpenSession {
            cell: cell.into(),
            session: session.into(),
            opened_ns: 1,
            pid: std::process::id(),
        }
    }

    #[test]
    fn a_live_record_is_no_orphan_a_dropped_one_is() {
        let dir = tempfile::tempdir().unwrap();
        let state = StateDir::new(dir.path());
        assert!(state.orphans("c").unwrap().is_empty());
        let live = state.open(open("c", "s1")).unwrap();
        let dead = state.open(open("c", "s2")).unwrap();
        drop(dead);
        let orphans = state.orphans("c").unwrap();
        assert_eq!(orphans.len(), 1);
        assert_eq!(orphans[0].session, open("c", "s2"));
        // Another cell's sessions are not this cell's.
        assert!(state.orphans("other").unwrap().is_empty());
        for o in orphans {
            o.close().unwrap();
        }
        live.close().unwrap();
        assert!(state.orphans("c").unwrap().is_empty());
    }
}
