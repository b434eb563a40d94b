//! The journal: one JSON line per accepted decision (with its manifest), per finished command
//! (placed, or rejected with its reason), per finished session (executed, or failed with its
//! reason) and per change of the emergency stop, flushed and synced before the bridge moves on
//! (or acknowledges a stop), so a restarted bridge resumes a half-done session by itself, never
//! repeats a pick nor retries a rejected one, never resumes a failed session, and comes up stopped
//! when it went down stopped.
//!
//! The file is compacted (rewritten to a temporary file, synced, renamed over the journal) when it is
//! opened with more lines than its state needs, and after every [`Limits::compact_after_lines`] lines:
//! what stays is every unfinished session (its decision, manifest and finished commands) and the ids of
//! the last [`Limits::keep_complete`] complete sessions (with their counts of rejected commands) and
//! failed sessions (with their reasons), so that neither the file nor the memory grows
//! with the number of sessions a bridge has run; an engaged emergency stop stays too (a reset needs
//! no line). Journals written before the emergency stop was journalled read as "not stopped".
//!
//! It also counts, per bin, the objects placed since the operator last emptied it (a `done` line
//! names its bin; an `emptied` line, once per event id, starts a bin again from 0; a compaction
//! keeps the counts in a `fill` line), for the arm-bridge's `--bin-capacity`.
//!
//! Compatibility: every line is an internally tagged JSON object (`"event": ...`); variants and
//! fields are only ever added, with defaults, so a journal written by an older bridge reads as
//! it did (`rejected` and `failed` lines came later; a `complete` line without `rejected` means
//! none was). A journal written by this version is not readable by an older one once it holds a
//! `rejected` or `failed` line.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use urs_protocol::{Decision, SessionManifest};

/// Why the journal cannot be read or written: the bridge refuses to move rather than risk a repeat.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// Reading, writing, syncing or renaming the file failed.
    #[error("journal {path}: {op}")]
    Io {
        /// The file (or its temporary companion during compaction).
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not text.
    #[error("journal {path}: not UTF-8")]
    NotUtf8 {
        /// The file.
        path: PathBuf,
        /// Where the text breaks.
        #[source]
        source: std::str::Utf8Error,
    },
    /// A line other than a torn last one cannot be read: guessing could repeat a motion.
    #[error("journal {path}: line {line} is unreadable")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// The line, from 1.
        line: usize,
        /// What parsing it said.
        #[source]
        source: serde_json::Error,
    },
    /// An entry cannot be written as JSON.
    #[error("journal {path}: encoding an entry")]
    Encode {
        /// The file.
        path: PathBuf,
        /// What encoding it said.
        #[source]
        source: serde_json::Error,
    },
}

fn io_err<'a>(
    path: &'a Path,
    op: &'static str,
) -> impl FnOnce(std::io::Error) -> JournalError + 'a {
    move |source| JournalError::Io {
        path: path.to_path_buf(),
        op,
        source,
    }
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
enum Entry {
    Accepted {
        session: String,
        manifest: Box<SessionManifest>,
        decision: Box<Decision>,
    },
    Done {
        session: String,
        seq: u32,
        /// The bin the object was placed in; absent in older journals (and in the lines a
        /// compaction writes again: the [`Entry::Fill`] line carries the counts).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        bin: Option<u32>,
    },
    /// The operator emptied a bin (`None`: all of them), as event `id` said: its count of
    /// objects placed starts again from 0. Applied once per event id.
    Emptied {
        /// The [`urs_protocol::BinsEmptied`] event's id.
        id: String,
        #[serde(default)]
        bin: Option<u32>,
    },
    /// What a compaction keeps of the bins: objects placed in each since it was last emptied,
    /// and the ids of the last emptied events applied.
    Fill {
        /// `[bin, objects]` pairs (a list: JSON map keys are strings).
        bins: Vec<(u32, u64)>,
        #[serde(default)]
        events: Vec<String>,
    },
    Complete {
        session: String,
        /// Commands of it rejected (placed nothing); absent (0) in older journals.
        #[serde(default, skip_serializing_if = "is_zero")]
        rejected: u32,
    },
    /// The emergency stop engaged (with its reason) or reset.
    Estop {
        engaged: bool,
        #[serde(default)]
        reason: String,
    },
    /// Command `seq` of a session was refused (planner, reach check, driver): final, never
    /// retried, and counted in the session's end.
    Rejected {
        session: String,
        seq: u32,
        reason: String,
    },
    /// A session was given up before its end (an error was published for it mid-execution):
    /// never resumed; the commands done before it stay done.
    Failed { session: String, reason: String },
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

/// One journal line: the entry as JSON, then a newline.
fn line_of(entry: &Entry) -> Result<String, serde_json::Error> {
    let mut line = serde_json::to_string(entry)?;
    line.push('\n');
    Ok(line)
}

/// Emptied events whose ids a journal keeps, so one heard twice (a re-sent put, a recovery
/// answer) empties its bin once.
pub const EMPTIED_EVENTS: usize = 1024;

/// How much of its history a journal keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Ids of finished sessions remembered, as many complete ones and as many failed ones (a
    /// decision repeated for one of them moves nothing); the oldest are forgotten first. The bridge's cache of manifests is smaller, so a decision for a
    /// forgotten session is refused as unknown anyway.
    pub keep_complete: usize,
    /// Lines appended before the file is compacted.
    pub compact_after_lines: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            keep_complete: 65_536,
            compact_after_lines: 100_000,
        }
    }
}

/// What has been accepted and executed, per session.
#[derive(Debug)]
pub struct Journal {
    file: Option<(PathBuf, File)>,
    accepted: BTreeMap<String, (SessionManifest, Decision)>,
    done: BTreeMap<String, BTreeSet<u32>>,
    /// Commands rejected, with their reason, per session not finished.
    rejected: BTreeMap<String, BTreeMap<u32, String>>,
    complete: BTreeSet<String>,
    /// `complete` in the order the sessions finished, oldest first.
    complete_order: VecDeque<String>,
    /// Commands rejected per complete session (only those with any).
    complete_rejected: BTreeMap<String, u32>,
    /// Sessions failed before their end, with the reason.
    failed: BTreeMap<String, String>,
    /// `failed` in the order the sessions failed, oldest first.
    failed_order: VecDeque<String>,
    /// The emergency stop's reason while it is engaged.
    estop: Option<String>,
    /// Objects placed in each bin since it was last emptied.
    fill: BTreeMap<u32, u64>,
    /// Ids of the last [`EMPTIED_EVENTS`] emptied events applied, oldest first.
    emptied: VecDeque<String>,
    limits: Limits,
    /// Lines in the file.
    lines: usize,
    /// The file is compacted when it reaches this many lines.
    compact_at: usize,
    /// Compactions done since open (including the one at open).
    compactions: u64,
}

impl Journal {
    /// A journal kept in memory only.
    pub fn in_memory() -> Self {
        Self::in_memory_with(Limits::default())
    }

    fn in_memory_with(limits: Limits) -> Self {
        Self {
            file: None,
            accepted: BTreeMap::new(),
            done: BTreeMap::new(),
            rejected: BTreeMap::new(),
            complete: BTreeSet::new(),
            complete_order: VecDeque::new(),
            complete_rejected: BTreeMap::new(),
            failed: BTreeMap::new(),
            failed_order: VecDeque::new(),
            estop: None,
            fill: BTreeMap::new(),
            emptied: VecDeque::new(),
            limits,
            lines: 0,
            compact_at: limits.compact_after_lines.max(1),
            compactions: 0,
        }
    }

    /// Opens (or creates) a journal file and replays it, with the default [`Limits`].
    pub fn open(path: &Path) -> Result<Self, JournalError> {
        Self::open_with(path, Limits::default())
    }

    /// Opens (or creates) a journal file and replays it. A torn last line (a crash mid-write) is
    /// ignored; any other unreadable line is an error, since guessing could repeat a motion. A file
    /// with more lines than its state needs is compacted at once.
    pub fn open_with(path: &Path, limits: Limits) -> Result<Self, JournalError> {
        let mut journal = Self::in_memory_with(limits);
        let mut good_len = 0u64;
        if path.exists() {
            let bytes = std::fs::read(path).map_err(io_err(path, "reading"))?;
            // Lines end with '\n'; what follows the last one is a torn write (a crash mid-line),
            // cut off below so that the next entry starts on a line of its own.
            let complete = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            let text = std::str::from_utf8(&bytes[..complete]).map_err(|source| {
                JournalError::NotUtf8 {
                    path: path.to_path_buf(),
                    source,
                }
            })?;
            for (i, line) in text.lines().enumerate() {
                if line.trim().is_empty() {
                    continue;
                }
                let entry = serde_json::from_str::<Entry>(line).map_err(|source| {
                    JournalError::Corrupt {
                        path: path.to_path_buf(),
                        line: i + 1,
                        source,
                    }
                })?;
                journal.apply(entry);
                journal.lines += 1;
            }
            good_len = complete as u64;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io_err(path, "opening"))?;
        if file
            .metadata()
            .map_err(io_err(path, "reading metadata"))?
            .len()
            > good_len
        {
            file.set_len(good_len)
                .map_err(io_err(path, "cutting a torn tail"))?;
            file.sync_data().map_err(io_err(path, "syncing"))?;
        }
        journal.file = Some((path.to_path_buf(), file));
        journal.compact_at = journal.lines + limits.compact_after_lines.max(1);
        if journal.lines > journal.live_lines() + 1024 {
            journal.compact()?;
        }
        Ok(journal)
    }

    /// Lines a compacted file of the current state has.
    fn live_lines(&self) -> usize {
        usize::from(!self.fill.is_empty() || !self.emptied.is_empty())
            + self.complete_order.len()
            + self.failed_order.len()
            + usize::from(self.estop.is_some())
            + self.accepted.len()
            + self.done.values().map(BTreeSet::len).sum::<usize>()
            + self.rejected.values().map(BTreeMap::len).sum::<usize>()
    }

    /// Compactions done since the journal was opened.
    pub fn compactions(&self) -> u64 {
        self.compactions
    }

    /// Rewrites the file with the current state only: to a temporary file beside it, synced, then
    /// renamed over it (atomic: a crash leaves the old file or the new one), then the folder synced.
    fn compact(&mut self) -> Result<(), JournalError> {
        let Some((path, _)) = &self.file else {
            return Ok(());
        };
        let path = path.clone();
        let mut text = String::new();
        let mut push = |entry: &Entry| -> Result<(), JournalError> {
            let line = line_of(entry).map_err(|source| JournalError::Encode {
                path: path.clone(),
                source,
            })?;
            text.push_str(&line);
            Ok(())
        };
        if let Some(reason) = &self.estop {
            push(&Entry::Estop {
                engaged: true,
                reason: reason.clone(),
            })?;
        }
        if !self.fill.is_empty() || !self.emptied.is_empty() {
            push(&Entry::Fill {
                bins: self.fill.iter().map(|(&b, &n)| (b, n)).collect(),
                events: self.emptied.iter().cloned().collect(),
            })?;
        }
        for session in &self.complete_order {
            push(&Entry::Complete {
                session: session.clone(),
                rejected: self.complete_rejected.get(session).copied().unwrap_or(0),
            })?;
        }
        for session in &self.failed_order {
            push(&Entry::Failed {
                session: session.clone(),
                reason: self.failed.get(session).cloned().unwrap_or_default(),
            })?;
        }
        for (session, (manifest, decision)) in &self.accepted {
            push(&Entry::Accepted {
                session: session.clone(),
                manifest: Box::new(manifest.clone()),
                decision: Box::new(decision.clone()),
            })?;
        }
        for (session, seqs) in &self.done {
            for &seq in seqs {
                // Without its bin: the fill line above already counts it.
                push(&Entry::Done {
                    session: session.clone(),
                    seq,
                    bin: None,
                })?;
            }
        }
        for (session, seqs) in &self.rejected {
            for (&seq, reason) in seqs {
                push(&Entry::Rejected {
                    session: session.clone(),
                    seq,
                    reason: reason.clone(),
                })?;
            }
        }
        let mut tmp_name = path.as_os_str().to_owned();
        tmp_name.push(".compact");
        let tmp = PathBuf::from(tmp_name);
        {
            let mut f = File::create(&tmp).map_err(io_err(&tmp, "creating"))?;
            f.write_all(text.as_bytes())
                .and_then(|()| f.sync_all())
                .map_err(io_err(&tmp, "writing"))?;
        }
        std::fs::rename(&tmp, &path).map_err(io_err(&tmp, "renaming over the journal"))?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            // The rename is durable once the folder is synced (not supported everywhere: best effort).
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        let file = OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(io_err(&path, "reopening"))?;
        self.file = Some((path, file));
        self.lines = self.live_lines();
        self.compact_at = self.lines + self.limits.compact_after_lines.max(1);
        self.compactions += 1;
        Ok(())
    }

    fn apply(&mut self, entry: Entry) {
        match entry {
            Entry::Accepted {
                session,
                manifest,
                decision,
            } => {
                self.accepted.insert(session, (*manifest, *decision));
            }
            Entry::Done { session, seq, bin } => {
                let new = self.done.entry(session).or_default().insert(seq);
                if let (true, Some(bin)) = (new, bin) {
                    *self.fill.entry(bin).or_default() += 1;
                }
            }
            Entry::Emptied { id: event, bin } => {
                if self.emptied.contains(&event) {
                    return;
                }
                match bin {
                    Some(bin) => {
                        self.fill.remove(&bin);
                    }
                    None => self.fill.clear(),
                }
                self.emptied.push_back(event);
                while self.emptied.len() > EMPTIED_EVENTS {
                    self.emptied.pop_front();
                }
            }
            Entry::Fill { bins, events } => {
                self.fill = bins.into_iter().collect();
                self.emptied = events.into();
            }
            Entry::Complete { session, rejected } => {
                // A complete session needs no per-command record: memory stays flat over sessions.
                self.accepted.remove(&session);
                self.done.remove(&session);
                self.rejected.remove(&session);
                if rejected > 0 {
                    self.complete_rejected.insert(session.clone(), rejected);
                }
                if self.complete.insert(session.clone()) {
                    self.complete_order.push_back(session);
                }
                while self.complete_order.len() > self.limits.keep_complete.max(1) {
                    if let Some(old) = self.complete_order.pop_front() {
                        self.complete.remove(&old);
                        self.complete_rejected.remove(&old);
                    }
                }
            }
            Entry::Rejected {
                session,
                seq,
                reason,
            } => {
                self.rejected
                    .entry(session)
                    .or_default()
                    .insert(seq, reason);
            }
            Entry::Failed { session, reason } => {
                // Like a complete session: no per-command record stays, and it is never resumed.
                self.accepted.remove(&session);
                self.done.remove(&session);
                self.rejected.remove(&session);
                if self.failed.insert(session.clone(), reason).is_none() {
                    self.failed_order.push_back(session);
                }
                while self.failed_order.len() > self.limits.keep_complete.max(1) {
                    if let Some(old) = self.failed_order.pop_front() {
                        self.failed.remove(&old);
                    }
                }
            }
            Entry::Estop { engaged, reason } => {
                self.estop = engaged.then_some(reason);
            }
        }
    }

    fn write(&mut self, entry: Entry) -> Result<(), JournalError> {
        if let Some((path, file)) = &mut self.file {
            let line = line_of(&entry).map_err(|source| JournalError::Encode {
                path: path.clone(),
                source,
            })?;
            file.write_all(line.as_bytes())
                .map_err(io_err(path, "appending"))?;
            file.sync_data().map_err(io_err(path, "syncing"))?;
            self.lines += 1;
        }
        self.apply(entry);
        if self.file.is_some() && self.lines >= self.compact_at {
            self.compact()?;
        }
        Ok(())
    }

    /// Records that a decision was accepted for execution, with its manifest: a bridge restarted
    /// before the session completes resumes it from here, without waiting for the decision again.
    pub fn record_accepted(
        &mut self,
        manifest: &SessionManifest,
        decision: &Decision,
    ) -> Result<(), JournalError> {
        if self.accepted.contains_key(&decision.session) || self.is_finished(&decision.session) {
            return Ok(());
        }
        self.write(Entry::Accepted {
            session: decision.session.clone(),
            manifest: Box::new(manifest.clone()),
            decision: Box::new(decision.clone()),
        })
    }

    /// Whether a session was accepted and is not finished.
    pub fn is_accepted(&self, session: &str) -> bool {
        self.accepted.contains_key(session)
    }

    /// The manifest and decision of a session accepted and not finished.
    pub fn accepted(&self, session: &str) -> Option<(&SessionManifest, &Decision)> {
        self.accepted.get(session).map(|(m, d)| (m, d))
    }

    /// Sessions accepted and not finished (a previous run stopped in the middle), by session id.
    pub fn unfinished(&self) -> Vec<(SessionManifest, Decision)> {
        self.accepted.values().cloned().collect()
    }

    /// Records that command `seq` of a session is finished (with no bin counted: see
    /// [`Journal::record_placed`]).
    pub fn record_done(&mut self, session: &str, seq: u32) -> Result<(), JournalError> {
        self.write(Entry::Done {
            session: session.to_string(),
            seq,
            bin: None,
        })
    }

    /// Records that command `seq` of a session placed its object in `bin`: finished, and one
    /// more object in that bin (once, however often it is recorded).
    pub fn record_placed(&mut self, session: &str, seq: u32, bin: u32) -> Result<(), JournalError> {
        if self.is_done(session, seq) {
            return Ok(());
        }
        self.write(Entry::Done {
            session: session.to_string(),
            seq,
            bin: Some(bin),
        })
    }

    /// Records that the operator emptied `bin` (`None`: every bin) in event `event`; `false`
    /// (nothing written) when that event was already applied.
    pub fn record_emptied(&mut self, event: &str, bin: Option<u32>) -> Result<bool, JournalError> {
        if self.has_emptied(event) {
            return Ok(false);
        }
        self.write(Entry::Emptied {
            id: event.to_string(),
            bin,
        })?;
        Ok(true)
    }

    /// Whether emptied event `event` was applied (one of the last [`EMPTIED_EVENTS`]).
    pub fn has_emptied(&self, event: &str) -> bool {
        self.emptied.iter().any(|e| e == event)
    }

    /// Objects placed in `bin` since it was last emptied (or since the journal began).
    pub fn fill(&self, bin: u32) -> u64 {
        self.fill.get(&bin).copied().unwrap_or(0)
    }

    /// Objects placed in each bin since it was last emptied (bins with none are absent).
    pub fn fills(&self) -> &BTreeMap<u32, u64> {
        &self.fill
    }

    /// Records that command `seq` of a session was refused (by the planner, the reach check or
    /// the driver), with the reason: finished, never retried, and counted as rejected when the
    /// session completes.
    pub fn record_rejected(
        &mut self,
        session: &str,
        seq: u32,
        reason: &str,
    ) -> Result<(), JournalError> {
        self.write(Entry::Rejected {
            session: session.to_string(),
            seq,
            reason: reason.to_string(),
        })
    }

    /// Records that a whole session is finished (with the number of its commands rejected, from
    /// the journal).
    pub fn record_complete(&mut self, session: &str) -> Result<(), JournalError> {
        let rejected = self.rejected_count(session) as u32;
        self.write(Entry::Complete {
            session: session.to_string(),
            rejected,
        })
    }

    /// Records that a session was given up before its end, with the reason: it is no longer
    /// accepted (a restart does not resume it) and a decision for it moves nothing. Nothing is
    /// written for a session already finished (complete or failed).
    pub fn record_failed(&mut self, session: &str, reason: &str) -> Result<(), JournalError> {
        if self.is_finished(session) {
            return Ok(());
        }
        self.write(Entry::Failed {
            session: session.to_string(),
            reason: reason.to_string(),
        })
    }

    /// Whether command `seq` of a session is finished (placed or rejected).
    pub fn is_done(&self, session: &str, seq: u32) -> bool {
        self.done.get(session).is_some_and(|s| s.contains(&seq))
            || self
                .rejected
                .get(session)
                .is_some_and(|s| s.contains_key(&seq))
    }

    /// Finished commands of a session not finished itself (placed or rejected).
    pub fn done_count(&self, session: &str) -> usize {
        let done = self.done.get(session);
        let rejected = self.rejected.get(session);
        let both = match (done, rejected) {
            (Some(d), Some(r)) => r.keys().filter(|seq| d.contains(seq)).count(),
            _ => 0,
        };
        done.map_or(0, BTreeSet::len) + rejected.map_or(0, BTreeMap::len) - both
    }

    /// The commands of a session rejected, with their reasons, by `seq` (while the session is
    /// not finished).
    pub fn rejected(&self, session: &str) -> impl Iterator<Item = (u32, &str)> {
        self.rejected
            .get(session)
            .into_iter()
            .flat_map(|m| m.iter().map(|(&seq, r)| (seq, r.as_str())))
    }

    /// Commands of a session rejected: of a session in progress, or of a complete one (as
    /// journalled when it completed).
    pub fn rejected_count(&self, session: &str) -> usize {
        match self.rejected.get(session) {
            Some(m) => m.len(),
            None => self
                .complete_rejected
                .get(session)
                .map_or(0, |&k| k as usize),
        }
    }

    /// Why a session failed before its end, when the journal says it did.
    pub fn failed(&self, session: &str) -> Option<&str> {
        self.failed.get(session).map(String::as_str)
    }

    /// Whether a session is finished: complete, or failed.
    pub fn is_finished(&self, session: &str) -> bool {
        self.is_complete(session) || self.failed.contains_key(session)
    }

    /// The failed sessions remembered (the last [`Limits::keep_complete`]), oldest first, with
    /// their reasons.
    pub fn failed_ids(&self) -> impl Iterator<Item = (&str, &str)> {
        self.failed_order.iter().filter_map(|s| {
            self.failed
                .get(s)
                .map(|reason| (s.as_str(), reason.as_str()))
        })
    }

    /// Whether a whole session is finished.
    pub fn is_complete(&self, session: &str) -> bool {
        self.complete.contains(session)
    }

    /// The finished sessions remembered (the last [`Limits::keep_complete`]), oldest first.
    pub fn complete_ids(&self) -> impl Iterator<Item = &str> {
        self.complete_order.iter().map(String::as_str)
    }

    /// Records that the emergency stop engaged (`Some(reason)`) or was reset (`None`), synced
    /// before it returns: the bridge acknowledges a stop only once this is done, and a bridge
    /// restarted on this journal comes up in the same state.
    pub fn record_estop(&mut self, engaged: Option<&str>) -> Result<(), JournalError> {
        self.write(Entry::Estop {
            engaged: engaged.is_some(),
            reason: engaged.unwrap_or_default().to_string(),
        })
    }

    /// The emergency stop's reason while the journal says it is engaged.
    pub fn estop(&self) -> Option<&str> {
        self.estop.as_deref()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn journal_survives_reopen_and_torn_tail() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        {
            let mut j = Journal::open(&path).unwrap();
            j.record_done("s1", 0).unwrap();
            j.record_done("s1", 1).unwrap();
            j.record_complete("s0").unwrap();
        }
        // A crash in the middle of a line.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"{\"event\":\"done\",\"sess").unwrap();
        drop(f);
        let mut j = Journal::open(&path).unwrap();
        assert!(j.is_done("s1", 0) && j.is_done("s1", 1) && !j.is_done("s1", 2));
        assert!(j.is_complete("s0") && !j.is_complete("s1"));
        assert_eq!(j.done_count("s1"), 2);
        // The torn tail was cut: what is written after it reads back on a line of its own.
        j.record_done("s1", 2).unwrap();
        drop(j);
        let j = Journal::open(&path).unwrap();
        assert!(j.is_done("s1", 2));
        assert_eq!(j.done_count("s1"), 3);
    }

    #[test]
    fn bin_fills_survive_a_restart_and_a_compaction_and_each_emptied_event_counts_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        let limits = Limits {
            keep_complete: 4,
            compact_after_lines: 10,
        };
        {
            let mut j = Journal::open_with(&path, limits).unwrap();
            for seq in 0..3 {
                j.record_placed("s1", seq, seq % 2).unwrap();
            }
            // Recorded twice (a resumed command): counted once.
            j.record_placed("s1", 0, 0).unwrap();
            assert_eq!((j.fill(0), j.fill(1), j.fill(2)), (2, 1, 0));
            // An older line without its bin counts nothing.
            j.record_done("s1", 3).unwrap();
            assert_eq!(j.fill(0), 2);
        }
        let mut j = Journal::open_with(&path, limits).unwrap();
        assert_eq!(j.fills(), &BTreeMap::from([(0, 2), (1, 1)]));
        assert!(j.record_emptied("e1", Some(0)).unwrap());
        assert!(!j.record_emptied("e1", Some(0)).unwrap(), "once per event");
        assert_eq!((j.fill(0), j.fill(1)), (0, 1));
        j.record_placed("s1", 4, 0).unwrap();
        // Enough lines for compactions: the counts and the event ids are kept through them.
        for i in 0..12 {
            j.record_placed(&format!("t{i}"), 0, 1).unwrap();
            j.record_complete(&format!("t{i}")).unwrap();
        }
        assert!(j.compactions() > 0);
        drop(j);
        let mut j = Journal::open_with(&path, limits).unwrap();
        assert_eq!((j.fill(0), j.fill(1)), (1, 13));
        assert!(j.is_done("s1", 4));
        assert!(!j.record_emptied("e1", Some(0)).unwrap(), "still applied");
        assert!(j.record_emptied("e2", None).unwrap());
        assert!(j.fills().is_empty());
        drop(j);
        assert!(Journal::open_with(&path, limits)
            .unwrap()
            .fills()
            .is_empty());
    }

    fn line_count(path: &Path) -> usize {
        std::fs::read_to_string(path).unwrap().lines().count()
    }

    #[test]
    fn compaction_keeps_unfinished_sessions_and_the_last_finished_ids() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        let limits = Limits {
            keep_complete: 5,
            compact_after_lines: 20,
        };
        let mut j = Journal::open_with(&path, limits).unwrap();
        // A session left half done, then 30 finished sessions of 3 picks each.
        let clustering = urs_protocol::ClusteringSpec::default();
        let manifest = SessionManifest {
            session: "open".into(),
            cell: "c".into(),
            created_ns: 1,
            source: "test".into(),
            bins: 1,
            seed: 7,
            clustering,
            objects: Vec::new(),
            feature_space: None,
        };
        let decision = Decision {
            memory: None,
            session: "open".into(),
            cell: "c".into(),
            method: urs_protocol::Method::SingleView,
            clustering,
            bins: 1,
            seed: 7,
            model_sha256: "m".into(),
            features_used: 0,
            assignments: Vec::new(),
        };
        j.record_accepted(&manifest, &decision).unwrap();
        j.record_done("open", 0).unwrap();
        j.record_done("open", 1).unwrap();
        for i in 0..30 {
            let s = format!("s{i}");
            for seq in 0..3 {
                j.record_done(&s, seq).unwrap();
            }
            j.record_complete(&s).unwrap();
        }
        assert!(j.compactions() >= 5, "{}", j.compactions());
        // 123 lines were written; the file holds the state only (plus what came since).
        assert!(line_count(&path) < 20 + 5 + 3, "{}", line_count(&path));
        for j in [j, Journal::open_with(&path, limits).unwrap()] {
            assert!(j.is_done("open", 0) && j.is_done("open", 1) && !j.is_done("open", 2));
            assert_eq!(j.done_count("open"), 2);
            assert_eq!(j.unfinished(), vec![(manifest.clone(), decision.clone())]);
            for i in 25..30 {
                assert!(j.is_complete(&format!("s{i}")), "s{i}");
            }
            assert!(
                !j.is_complete("s0"),
                "the oldest finished ids are forgotten"
            );
        }
        // No temporary file is left beside it.
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1);
    }

    #[test]
    fn a_long_journal_is_compacted_when_opened() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        let mut text = String::new();
        for i in 0..2000 {
            text.push_str(&format!(
                "{{\"event\":\"done\",\"session\":\"s{i}\",\"seq\":0}}\n{{\"event\":\"complete\",\"session\":\"s{i}\"}}\n"
            ));
        }
        std::fs::write(&path, text).unwrap();
        let j = Journal::open(&path).unwrap();
        assert_eq!(j.compactions(), 1);
        assert_eq!(line_count(&path), 2000, "one line per finished session");
        assert!(j.is_complete("s0") && j.is_complete("s1999"));
    }

    #[test]
    fn corrupt_middle_line_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        std::fs::write(
            &path,
            "garbage\n{\"event\":\"complete\",\"session\":\"s\"}\n",
        )
        .unwrap();
        assert!(matches!(
            Journal::open(&path),
            Err(JournalError::Corrupt { line: 1, .. })
        ));
    }

    #[test]
    fn the_emergency_stop_survives_reopen_and_compaction() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        let limits = Limits {
            keep_complete: 3,
            compact_after_lines: 8,
        };
        {
            let mut j = Journal::open_with(&path, limits).unwrap();
            assert_eq!(j.estop(), None);
            j.record_estop(Some("operator pressed the button")).unwrap();
            assert_eq!(j.estop(), Some("operator pressed the button"));
            // Enough sessions after it to compact the file several times.
            for i in 0..20 {
                let s = format!("s{i}");
                j.record_done(&s, 0).unwrap();
                j.record_complete(&s).unwrap();
            }
            assert!(j.compactions() >= 3, "{}", j.compactions());
            // Dropped without any shutdown: a crash.
        }
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text.lines().filter(|l| l.contains("\"estop\"")).count(),
            1,
            "{text}"
        );
        let mut j = Journal::open_with(&path, limits).unwrap();
        assert_eq!(j.estop(), Some("operator pressed the button"));
        assert!(j.is_complete("s19"));
        // A reset is journalled too; the reset state needs no line once compacted.
        j.record_estop(None).unwrap();
        assert_eq!(j.estop(), None);
        drop(j);
        assert_eq!(Journal::open_with(&path, limits).unwrap().estop(), None);
        let mut j = Journal::open_with(&path, limits).unwrap();
        for i in 20..30 {
            j.record_complete(&format!("s{i}")).unwrap();
        }
        drop(j);
        let j = Journal::open_with(&path, limits).unwrap();
        assert_eq!(j.estop(), None);
        assert!(!std::fs::read_to_string(&path).unwrap().contains("estop"));
    }

    #[test]
    fn a_journal_written_before_the_estop_record_still_loads() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        std::fs::write(
            &path,
            "{\"event\":\"done\",\"session\":\"s\",\"seq\":0}\n{\"event\":\"complete\",\"session\":\"s\"}\n",
        )
        .unwrap();
        let j = Journal::open(&path).unwrap();
        assert!(j.is_complete("s"));
        assert_eq!(j.estop(), None);
        // And a stop line without a reason reads as engaged with an empty one.
        std::fs::write(&path, "{\"event\":\"estop\",\"engaged\":true}\n").unwrap();
        assert_eq!(Journal::open(&path).unwrap().estop(), Some(""));
    }

    fn open_session(j: &mut Journal, sid: &str) -> (SessionManifest, Decision) {
        let clustering = urs_protocol::ClusteringSpec::default();
        let manifest = SessionManifest {
            session: sid.into(),
            cell: "c".into(),
            created_ns: 1,
            source: "test".into(),
            bins: 1,
            seed: 7,
            clustering,
            objects: Vec::new(),
            feature_space: None,
        };
        let decision = Decision {
            memory: None,
            session: sid.into(),
            cell: "c".into(),
            method: urs_protocol::Method::SingleView,
            clustering,
            bins: 1,
            seed: 7,
            model_sha256: "m".into(),
            features_used: 0,
            assignments: Vec::new(),
        };
        j.record_accepted(&manifest, &decision).unwrap();
        (manifest, decision)
    }

    #[test]
    fn rejected_commands_are_final_and_remembered_across_reopen_and_compaction() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        let limits = Limits {
            keep_complete: 4,
            compact_after_lines: 6,
        };
        {
            let mut j = Journal::open_with(&path, limits).unwrap();
            open_session(&mut j, "s");
            j.record_done("s", 0).unwrap();
            j.record_rejected("s", 1, "outside the workspace").unwrap();
            j.record_done("s", 2).unwrap();
            // Crash.
        }
        let mut j = Journal::open_with(&path, limits).unwrap();
        assert!(j.is_accepted("s"));
        assert!(j.is_done("s", 1), "a rejected command is not retried");
        assert_eq!(j.done_count("s"), 3);
        assert_eq!(
            j.rejected("s").collect::<Vec<_>>(),
            [(1, "outside the workspace")]
        );
        j.record_rejected("s", 3, "joint limit").unwrap();
        j.record_complete("s").unwrap();
        assert_eq!(j.rejected_count("s"), 2);
        // Compacted several times over by later sessions: the count of the complete one stays.
        for i in 0..3 {
            let t = format!("t{i}");
            j.record_done(&t, 0).unwrap();
            j.record_complete(&t).unwrap();
        }
        assert!(j.compactions() >= 1);
        drop(j);
        let j = Journal::open_with(&path, limits).unwrap();
        assert!(j.is_complete("s"));
        assert_eq!(j.rejected_count("s"), 2);
        assert_eq!(j.rejected_count("t0"), 0);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("{\"event\":\"complete\",\"session\":\"t0\"}"),
            "no rejected field when none was: {text}"
        );
    }

    #[test]
    fn a_failed_session_is_never_resumed_and_keeps_its_reason() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        let limits = Limits {
            keep_complete: 2,
            compact_after_lines: 5,
        };
        let (m, d) = {
            let mut j = Journal::open_with(&path, limits).unwrap();
            let (m, d) = open_session(&mut j, "f");
            j.record_done("f", 0).unwrap();
            j.record_failed("f", "camera-edge: deadline").unwrap();
            assert!(!j.is_accepted("f") && j.unfinished().is_empty());
            assert!(j.is_finished("f") && !j.is_complete("f"));
            (m, d)
        };
        let mut j = Journal::open_with(&path, limits).unwrap();
        assert!(j.unfinished().is_empty(), "a restart does not resume it");
        assert_eq!(j.failed("f"), Some("camera-edge: deadline"));
        // Accepting it again (a recovered decision) is a no-op, and so is failing it again.
        j.record_accepted(&m, &d).unwrap();
        j.record_failed("f", "again").unwrap();
        assert!(!j.is_accepted("f"));
        assert_eq!(j.failed("f"), Some("camera-edge: deadline"));
        // A complete session is not failed afterwards.
        j.record_complete("c").unwrap();
        j.record_failed("c", "late").unwrap();
        assert_eq!(j.failed("c"), None);
        // Compaction keeps it; the oldest are forgotten beyond the limit.
        for i in 0..5 {
            j.record_failed(&format!("g{i}"), "x").unwrap();
        }
        assert!(j.compactions() >= 1);
        drop(j);
        let j = Journal::open_with(&path, limits).unwrap();
        assert_eq!(
            j.failed_ids().collect::<Vec<_>>(),
            [("g3", "x"), ("g4", "x")]
        );
        assert!(j.failed("f").is_none());
    }

    #[test]
    fn todays_journal_lines_still_load() {
        // Written by the bridge before rejections and failures were journalled: a rejected
        // command then was a `done` line.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("arm.journal");
        let mut j = Journal::open(&path).unwrap();
        let (m, d) = open_session(&mut j, "a");
        drop(j);
        let accepted = line_of(&Entry::Accepted {
            session: "a".into(),
            manifest: Box::new(m),
            decision: Box::new(d),
        })
        .unwrap();
        std::fs::write(
            &path,
            format!(
                "{{\"event\":\"estop\",\"engaged\":false,\"reason\":\"\"}}\n{accepted}{{\"event\":\"done\",\"session\":\"a\",\"seq\":0}}\n{{\"event\":\"done\",\"session\":\"b\",\"seq\":0}}\n{{\"event\":\"complete\",\"session\":\"b\"}}\n"
            ),
        )
        .unwrap();
        let j = Journal::open(&path).unwrap();
        assert!(j.is_accepted("a") && j.is_done("a", 0) && j.done_count("a") == 1);
        assert!(j.is_complete("b") && j.rejected_count("b") == 0);
        assert_eq!((j.estop(), j.failed("a")), (None, None));
    }
}
