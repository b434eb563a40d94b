//! The journal off the async runtime: every write (an fsync) runs on the blocking pool, while the
//! bridge awaits it; reads are in memory.

use std::path::PathBuf;

use urs_arm::{Journal, JournalError};

use crate::BridgeError;

/// The bridge's journal, written on the blocking pool.
#[derive(Debug)]
pub(crate) struct Durable {
    journal: Journal,
}

impl Durable {
    /// Opens the journal file (replaying and maybe compacting it on the blocking pool), or an
    /// in-memory journal when there is no file.
    pub(crate) async fn open(path: Option<PathBuf>) -> Result<Self, BridgeError> {
        let journal = match path {
            Some(path) => tokio::task::spawn_blocking(move || Journal::open(&path))
                .await
                .map_err(BridgeError::Blocking)??,
            None => Journal::in_memory(),
        };
        Ok(Self { journal })
    }

    /// The journal's state.
    pub(crate) fn get(&self) -> &Journal {
        &self.journal
    }

    /// Runs one write (appended and synced, maybe a compaction) on the blocking pool and waits
    /// for it. Should that thread die, the state is lost and the error says so: the bridge stops
    /// rather than move without knowing what it did.
    pub(crate) async fn write(
        &mut self,
        f: impl FnOnce(&mut Journal) -> Result<(), JournalError> + Send + 'static,
    ) -> Result<(), BridgeError> {
        let mut journal = std::mem::replace(&mut self.journal, Journal::in_memory());
        let (journal, result) = tokio::task::spawn_blocking(move || {
            let r = f(&mut journal);
            (journal, r)
        })
        .await
        .map_err(BridgeError::Blocking)?;
        self.journal = journal;
        Ok(result?)
    }
}
