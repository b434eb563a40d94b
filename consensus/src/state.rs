//! The crash-safe record of finished session ids (`<state_dir>/decided.log`): one line per
//! session that consensus decided or failed ([`Finished::to_line`]), appended and synced before
//! the node moves on, so that a restarted consensus still knows every id it used and refuses a
//! manifest that reuses one. A torn last line (a crash mid-write) is skipped on load. The file is
//! bounded: past twice [`FINISHED_MEMORY`] lines it is rewritten (temporary file, sync, rename)
//! with the sessions the table still remembers.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use tracing::warn;
use urs_decide::{Finished, FINISHED_MEMORY};

/// The record's file name inside the state directory.
pub const RECORD_FILE: &str = "decided.log";

/// The record could not be read or written.
#[derive(Debug, thiserror::Error)]
#[error("the state file {path}: {op}")]
pub struct StateError {
    /// What was being done.
    pub(crate) op: &'static str,
    /// The file or directory.
    pub(crate) path: PathBuf,
    /// The I/O error.
    #[source]
    pub(crate) source: std::io::Error,
}

/// The open record.
#[derive(Debug)]
pub struct DecidedRecord {
    dir: PathBuf,
    path: PathBuf,
    file: File,
    lines: usize,
}

impl DecidedRecord {
    /// Opens (creating it if needed) the record in `dir`, with what it holds, oldest first.
    pub fn open(dir: &Path) -> Result<(Self, Vec<Finished>), StateError> {
        let err = |op, path: &Path| {
            let path = path.to_path_buf();
            move |source| StateError { op, path, source }
        };
        std::fs::create_dir_all(dir).map_err(err("create the directory", dir))?;
        let path = dir.join(RECORD_FILE);
        let mut records = Vec::new();
        let mut lines = 0;
        let mut torn = false;
        match std::fs::read_to_string(&path) {
            Ok(text) => {
                torn = !text.is_empty() && !text.ends_with('\n');
                for line in text.lines() {
                    lines += 1;
                    match Finished::parse_line(line) {
                        Some(r) => records.push(r),
                        None => {
                            warn!(path = %path.display(), "skipping a line that is not a record: {line:?}")
                        }
                    }
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(err("read", &path)(e)),
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(err("open for appending", &path))?;
        let mut record = Self {
            dir: dir.to_path_buf(),
            path,
            file,
            lines,
        };
        if torn {
            // The next line must not be glued to the torn one.
            record
                .file
                .write_all(b"\n")
                .and_then(|()| record.file.sync_data())
                .map_err(err("append", &record.path))?;
        }
        Ok((record, records))
    }

    /// Appends one session's end and syncs it to disk. Past the bound the file is rewritten with
    /// `remembered` (everything the table still knows, oldest first, `record` included) instead.
    pub fn append<'a>(
        &mut self,
        record: &Finished,
        remembered: impl FnOnce() -> Vec<&'a Finished>,
    ) -> Result<(), StateError> {
        if self.lines >= 2 * FINISHED_MEMORY {
            return self.compact(remembered());
        }
        let line = format!("{}\n", record.to_line());
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.sync_data())
            .map_err(|source| StateError {
                op: "append",
                path: self.path.clone(),
                source,
            })?;
        self.lines += 1;
        Ok(())
    }

    /// Rewrites the record with `records`: a temporary file, synced, renamed over the record.
    fn compact(&mut self, records: Vec<&Finished>) -> Result<(), StateError> {
        let tmp = self.dir.join(format!("{RECORD_FILE}.tmp"));
        let err = |op, path: &Path| {
            let path = path.to_path_buf();
            move |source| StateError { op, path, source }
        };
        let mut text = String::new();
        for r in &records {
            text.push_str(&r.to_line());
            text.push('\n');
        }
        let mut f = File::create(&tmp).map_err(err("create", &tmp))?;
        f.write_all(text.as_bytes())
            .and_then(|()| f.sync_all())
            .map_err(err("write", &tmp))?;
        std::fs::rename(&tmp, &self.path).map_err(err("rename", &self.path))?;
        // The rename itself is durable once the directory is synced.
        if let Ok(d) = File::open(&self.dir) {
            let _ = d.sync_all();
        }
        self.file = OpenOptions::new()
            .append(true)
            .open(&self.path)
            .map_err(err("open for appending", &self.path))?;
        self.lines = records.len();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_decide::Outcome;

    fn finished(session: &str) -> Finished {
        Finished {
            session: session.into(),
            outcome: Outcome::Decided,
            at_ns: 5,
            created_ns: 1,
            digest: "ab".repeat(32),
            restored: false,
        }
    }

    #[test]
    fn records_survive_a_reopen_a_torn_line_is_skipped_and_the_file_stays_bounded() {
        let dir = tempfile::tempdir().unwrap();
        let (mut record, old) = DecidedRecord::open(dir.path()).unwrap();
        assert!(old.is_empty());
        record.append(&finished("a"), Vec::new).unwrap();
        record.append(&finished("b"), Vec::new).unwrap();
        drop(record);
        // A crash mid-write.
        let path = dir.path().join(RECORD_FILE);
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"v1 decided c 5 1 abab").unwrap();
        drop(f);
        let (mut record, old) = DecidedRecord::open(dir.path()).unwrap();
        let ids: Vec<_> = old.iter().map(|r| r.session.as_str()).collect();
        assert_eq!(ids, ["a", "b"]);
        assert!(old.iter().all(|r| r.restored));
        record.append(&finished("e"), Vec::new).unwrap();
        let (_, old) = DecidedRecord::open(dir.path()).unwrap();
        let ids: Vec<_> = old.iter().map(|r| r.session.as_str()).collect();
        assert_eq!(ids, ["a", "b", "e"], "not glued to the torn line");
        // Past the bound: rewritten with what is remembered.
        record.lines = 2 * FINISHED_MEMORY;
        let keep = finished("b");
        record.append(&finished("d"), || vec![&keep]).unwrap();
        drop(record);
        let (_, old) = DecidedRecord::open(dir.path()).unwrap();
        assert_eq!(old.len(), 1);
        assert_eq!(old[0].session, "b");
    }
}
