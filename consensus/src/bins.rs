//! The cell's bin memory as this node keeps it ([`urs_decide::shift::Shift`]): saved crash-safely
//! in the state directory after every change, before anything is published.
//!
//! Order of a memory decision: plan (the current version and its anchors) -> decide on the
//! blocking pool -> remember (a new version) -> save -> publish the version on
//! `urs/<cell>/bins/memory` -> publish the decision. A crash before the save decides the session
//! again against the same version (the same decision); a crash after it finds the session among
//! the shift's decisions and publishes that one, never a second decision against a newer memory.
//!
//! Decisions run side by side, as without the memory: a heavy session never holds up a light one.
//! Two sessions decided at the same time are both decided against the version current when they
//! became ready (each decision names it), and remembered in the order they finish; a bin-emptied
//! event is applied at once. In a cell with one camera, sessions rarely overlap: a decision takes
//! a fraction of a second, a session's inference seconds.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::BusError;
use urs_decide::shift::{decide_with_anchors, MemorySettings, Shift};
use urs_decide::{Ready, SessionTable};
use urs_protocol::keys::select;
use urs_protocol::{
    decode_keyed, encode, ArmState, BinMemoryState, Decision, ErrorCode, Features, Inbound, Key,
    MemoryCause, SessionManifest, ViewRef,
};

use crate::shell::Shell;
use crate::{counters, StateError};

/// The memory's file inside the state directory.
pub const MEMORY_FILE: &str = "bin-memory.bin";

/// The memory's file, written whole (a temporary file, synced, renamed over it).
#[derive(Debug)]
pub struct MemoryStore {
    dir: PathBuf,
    path: PathBuf,
}

impl MemoryStore {
    /// Opens the store in `dir` and reads what it holds. A file that does not read back is an
    /// error, not an empty memory: starting empty would mix the kinds already in the bins.
    pub fn open(dir: &Path) -> Result<(Self, Option<Shift>), StateError> {
        let path = dir.join(MEMORY_FILE);
        std::fs::create_dir_all(dir).map_err(|source| StateError {
            op: "create the directory",
            path: dir.to_path_buf(),
            source,
        })?;
        let shift = match std::fs::read(&path) {
            Ok(bytes) => Some(Shift::from_bytes(&bytes).map_err(|e| StateError {
                op: "read the bin memory (remove the file to start the bins empty)",
                path: path.clone(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            })?),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(source) => {
                return Err(StateError {
                    op: "read",
                    path,
                    source,
                })
            }
        };
        Ok((
            MemoryStore {
                dir: dir.to_path_buf(),
                path,
            },
            shift,
        ))
    }

    /// Writes `shift` durably: on return the file holds it whole, whatever happens next.
    pub fn save(&self, shift: &Shift) -> Result<(), StateError> {
        let tmp = self.dir.join(format!("{MEMORY_FILE}.tmp"));
        let err = |op, path: &Path| {
            let path = path.to_path_buf();
            move |source| StateError { op, path, source }
        };
        let mut f = File::create(&tmp).map_err(err("create", &tmp))?;
        f.write_all(&shift.to_bytes())
            .and_then(|()| f.sync_all())
            .map_err(err("write", &tmp))?;
        std::fs::rename(&tmp, &self.path).map_err(err("rename", &self.path))?;
        File::open(&self.dir)
            .and_then(|d| d.sync_all())
            .map_err(err("sync the directory", &self.dir))?;
        Ok(())
    }
}

/// The latest published version, encoded, served to whoever asks (`urs bins`).
pub type Latest = Arc<Mutex<Option<(String, Vec<u8>)>>>;

/// Sessions this node remembered whose end it waits for, with the objects the arm reported
/// placed so far ([`PLACEMENTS`] at most, the oldest forgotten first).
pub const PLACEMENTS: usize = 256;

/// The memory, its store, and the sessions it waits to hear the end of.
pub(crate) struct Bins {
    pub(crate) enabled: bool,
    pub(crate) shift: Shift,
    store: Option<MemoryStore>,
    pub(crate) latest: Latest,
    cell: String,
    /// Per session remembered by this process: the objects the arm reported done. Only the
    /// sessions this process remembered are followed: a restarted node did not hear the arm
    /// from the start of the ones before, and forgets nothing of them.
    placements: BTreeMap<String, BTreeSet<u32>>,
    placement_order: VecDeque<String>,
}

impl Bins {
    /// The memory of `cell`: off, or read from `state_dir` (empty when there is none).
    pub(crate) fn open(
        cell: &str,
        enabled: bool,
        settings: MemorySettings,
        state_dir: Option<&Path>,
    ) -> Result<Self, StateError> {
        let (store, saved) = match (enabled, state_dir) {
            (true, Some(dir)) => {
                let (store, saved) = MemoryStore::open(dir)?;
                (Some(store), saved)
            }
            _ => (None, None),
        };
        let shift = match saved {
            Some(mut shift) => {
                info!(
                    cell,
                    version = shift.memory.version,
                    items = shift.memory.items(),
                    "bin memory restored"
                );
                // The saved memory keeps its capacity and seed; the threshold is today's.
                shift.settings.new_kind_distance = settings.new_kind_distance;
                shift
            }
            None => Shift::new(settings),
        };
        if enabled && state_dir.is_none() {
            warn!(
                cell,
                "the bin memory is not saved (no --state-dir): a restart starts the bins empty"
            );
        }
        Ok(Bins {
            enabled,
            shift,
            store,
            latest: Arc::new(Mutex::new(None)),
            cell: cell.to_string(),
            placements: BTreeMap::new(),
            placement_order: VecDeque::new(),
        })
    }

    /// Follows the arm's progress on a session just remembered.
    fn follow(&mut self, session: &str) {
        if self
            .placements
            .insert(session.to_string(), BTreeSet::new())
            .is_none()
        {
            self.placement_order.push_back(session.to_string());
        }
        while self.placement_order.len() > PLACEMENTS {
            if let Some(old) = self.placement_order.pop_front() {
                self.placements.remove(&old);
            }
        }
    }

    /// Stops following a session; the objects the arm placed of it.
    fn unfollow(&mut self, session: &str) -> Option<BTreeSet<u32>> {
        let placed = self.placements.remove(session)?;
        self.placement_order.retain(|s| s != session);
        Some(placed)
    }

    /// Saves the memory (when it has a store).
    pub(crate) fn save(&self) -> Result<(), StateError> {
        match &self.store {
            Some(store) => store.save(&self.shift),
            None => Ok(()),
        }
    }

    /// The current version's state, remembered as the one served; `None` before any session.
    pub(crate) fn publishable(&self, cause: MemoryCause) -> Option<BinMemoryState> {
        let state = self.shift.state(&self.cell, cause)?;
        match encode(&state) {
            Ok(bytes) => {
                let key = urs_protocol::Key::BinMemory {
                    cell: self.cell.clone(),
                };
                if let Ok(mut latest) = self.latest.lock() {
                    *latest = Some((key.to_string(), bytes));
                }
                Some(state)
            }
            Err(e) => {
                warn!(
                    version = state.version,
                    "the bin memory cannot be published: {e}"
                );
                None
            }
        }
    }
}

/// Serves the latest version on `urs/<cell>/bins/memory` to whoever asks (`urs bins`).
pub(crate) async fn serve_latest(
    session: &Session,
    cell: &str,
    latest: Latest,
) -> Result<urs_bus::zenoh::query::Queryable<()>, BusError> {
    let key = select::bin_memory(cell);
    session
        .declare_queryable(&key)
        .callback(move |query| {
            let got = latest.lock().ok().and_then(|l| l.clone());
            if let Some((key, bytes)) = got {
                if let Err(e) = urs_bus::zenoh::Wait::wait(query.reply(&key, bytes)) {
                    warn!("serving {key}: {e}");
                }
            }
        })
        .await
        .map_err(BusError::zenoh("declare queryable", key))
}

impl Shell {
    /// A session ready to decide, with the memory on: the same decision again if the memory
    /// already holds it, else decided now.
    pub(crate) async fn decide_with_memory(
        &self,
        table: &mut SessionTable,
        bins: &mut Bins,
        ready: Ready,
    ) {
        let session = ready.manifest.session.clone();
        if let Some(decision) = bins.shift.decided(&session).cloned() {
            info!(
                session,
                "decided with the bin memory before; the same decision again"
            );
            self.publish_decision(&ready.manifest, &decision).await;
            return;
        }
        if bins.shift.has_applied(&session) {
            self.refuse(
                table,
                &session,
                "decided with the bin memory long ago; its decision is no longer held".into(),
            )
            .await;
            return;
        }
        let model = ready
            .features
            .values()
            .next()
            .map(|f| f.model_sha256.clone())
            .unwrap_or_default();
        let plan = match bins.shift.plan(&ready.manifest, &model) {
            Ok(plan) => plan,
            Err(refusal) => {
                self.refuse(table, &session, refusal.to_string()).await;
                return;
            }
        };
        let distance = bins.shift.settings.new_kind_distance;
        self.spawn_decide(ready, move |ready, cancel| {
            decide_with_anchors(
                &ready.manifest,
                &ready.features,
                &plan.anchors,
                plan.reference,
                distance,
                cancel,
            )
        });
    }

    /// Fails a session the memory cannot take.
    async fn refuse(&self, table: &mut SessionTable, session: &str, reason: String) {
        let reason = format!("cannot decide with the bin memory: {reason}");
        self.fail_session(table, session, ErrorCode::InvalidInput, reason)
            .await;
    }

    /// Remembers a memory decision, saves the memory and publishes the new version, before the
    /// decision itself goes out.
    pub(crate) async fn remember(
        &self,
        bins: &mut Bins,
        manifest: &SessionManifest,
        features: &BTreeMap<ViewRef, Features>,
        decision: &Decision,
    ) -> Result<(), String> {
        let before = bins.shift.clone();
        let cause = match bins.shift.remember(decision, manifest, features) {
            Ok(Some(cause)) => cause,
            Ok(None) => return Ok(()),
            Err(e) => return Err(e.to_string()),
        };
        if let Err(e) = self.save_or_revert(bins, before) {
            return Err(format!("the bin memory could not be saved: {e}"));
        }
        bins.follow(&decision.session);
        if let Some(state) = bins.publishable(cause) {
            self.publish_memory(&state).await;
        }
        Ok(())
    }

    /// An arm status of the cell: for a session this node remembered, an object placed is noted,
    /// and at the session's end (complete, or given up by the arm) the objects the arm did not
    /// place (rejected, or never reached) are forgotten: a new version.
    pub(crate) async fn on_arm_status(&self, bins: &mut Bins, key: &str, payload: &[u8]) {
        if !bins.enabled {
            return;
        }
        let status = match decode_keyed(key, payload) {
            Ok((_, Inbound::ArmStatus(status))) => status,
            Ok(_) => return,
            Err(e) => {
                self.counters.incr(counters::MALFORMED);
                warn!("malformed message: {e}");
                return;
            }
        };
        if status.state == ArmState::Done {
            if let Some(placed) = bins.placements.get_mut(&status.session) {
                placed.insert(status.object);
            }
            return;
        }
        if status.state != ArmState::SessionComplete && !status.abandoned() {
            return;
        }
        let Some(placed) = bins.unfollow(&status.session) else {
            return;
        };
        let objects = bins.shift.unplaced(&status.session, &placed);
        let before = bins.shift.clone();
        let Some(cause) = bins.shift.forget_unplaced(&status.session, &objects) else {
            return;
        };
        if let Err(e) = self.save_or_revert(bins, before) {
            warn!(
                session = status.session,
                "the bin memory could not be saved; the unplaced objects stay remembered: {e}"
            );
            return;
        }
        info!(
            session = status.session,
            objects = ?objects,
            "objects the arm did not place are forgotten"
        );
        if let Some(state) = bins.publishable(cause) {
            self.publish_memory(&state).await;
        }
    }

    /// Saves the memory after a change made to `before`. When it cannot be saved the change is
    /// undone (counted): what this node holds and what its next start reads stay the same.
    fn save_or_revert(&self, bins: &mut Bins, before: Shift) -> Result<(), StateError> {
        bins.save().inspect_err(|_| {
            bins.shift = before;
            self.counters.incr(counters::RECORD_FAILURES);
        })
    }

    /// Publishes a version of the memory.
    pub(crate) async fn publish_memory(&self, state: &BinMemoryState) {
        let key = Key::BinMemory {
            cell: self.cell.clone(),
        };
        let served = "; it is still served to whoever asks";
        if self.publish_or_warn(&key, state, served).await {
            info!(version = state.version, cause = ?state.cause, "bin memory");
        }
    }

    /// A bin-emptied event.
    pub(crate) async fn on_emptied(&self, bins: &mut Bins, key: &str, payload: &[u8]) {
        let event = match decode_keyed(key, payload) {
            Ok((_, Inbound::BinsEmptied(event))) => event,
            Ok(_) => return,
            Err(e) => {
                self.counters.incr(counters::MALFORMED);
                warn!("malformed message: {e}");
                return;
            }
        };
        if !bins.enabled {
            info!(bin = ?event.bin, "a bin was emptied; the bin memory is off");
            return;
        }

        let before = bins.shift.clone();
        let cause = match bins.shift.empty(&event) {
            Ok(Some(cause)) => cause,
            Ok(None) => return,
            Err(e) => {
                self.counters.incr(counters::MALFORMED);
                warn!(bin = ?event.bin, "bin-emptied event refused: {e}");
                return;
            }
        };
        if let Err(e) = self.save_or_revert(bins, before) {
            warn!(bin = ?event.bin, "the bin memory could not be saved; the event is not applied: {e}");
            return;
        }
        info!(bin = ?event.bin, operator = event.operator, "bin emptied");
        if let Some(state) = bins.publishable(cause) {
            self.publish_memory(&state).await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_memory_survives_a_reopen_and_a_damaged_one_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let (store, saved) = MemoryStore::open(dir.path()).unwrap();
        assert!(saved.is_none());
        let mut shift = Shift::new(MemorySettings::default());
        shift.memory = urs_decide::memory::BinMemory::new(3, 8, 1);
        shift.memory.version = 9;
        store.save(&shift).unwrap();
        let (_, saved) = MemoryStore::open(dir.path()).unwrap();
        assert_eq!(saved, Some(shift));
        assert!(!dir.path().join(format!("{MEMORY_FILE}.tmp")).exists());
        std::fs::write(dir.path().join(MEMORY_FILE), b"URSMEM01\xff\xff").unwrap();
        let e = MemoryStore::open(dir.path()).unwrap_err();
        assert!(e.to_string().contains("bin-memory.bin"), "{e}");
    }
}
