//! A shift, not a session: the cell's bin memory as consensus keeps it, and the decision of a
//! session together with it.
//!
//! [`Shift`] owns one cell's [`BinMemory`] and what it needs around it: the decisions it made
//! with it (so that a session decided again during a recovery gets the same decision, not one
//! against a newer memory), and the bin-emptied events it applied (so that one event received
//! twice empties once). It is the state consensus persists after every change, and what
//! `urs verify` rebuilds from a recording.
//!
//! Versions: a decision names the version it was decided with ([`urs_protocol::MemoryRef`]);
//! remembering it makes the next version; every emptied bin makes one too. Each version is
//! published as a [`BinMemoryState`] (the bins' centroids and counts: exactly what deciding
//! against it reads, see [`anchors_of_state`]), so a recording holds every version a decision
//! names, and [`decide_with_anchors`] re-decides a recorded session from the recording alone.
//!
//! Rules:
//! * The memory takes the number of bins of the first session; while it holds anything, a
//!   session with another number of bins, or features of another model, is refused
//!   ([`MemoryRefusal`]): the physical bins hold what they hold. Emptying every bin lifts both.
//! * An empty memory (version 0, or every bin emptied) decides like the constrained clustering
//!   with no anchors: a batch with fewer kinds than bins does not split a kind to fill them.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use urs_cluster::{
    assign_to_bins_cancellable, Anchor, ConstrainedConfig, DEFAULT_NEW_KIND_DISTANCE,
};
use urs_protocol::{
    BinMemoryState, BinSummary, BinsEmptied, Decision, Features, MemoryCause, MemoryRef, Method,
    SessionManifest, ViewRef,
};

use crate::decision::{assemble, gather};
use crate::memory::{Applied, BinMemory, MemoryError, DEFAULT_MEMORY_SIZE};
use crate::DecideError;

/// Decisions made with the memory that [`Shift`] keeps, to give a session decided again the same
/// decision.
pub const RECENT_DECISIONS: usize = 256;
/// Bin-emptied events (and forgotten unplaced objects) remembered as applied.
pub const EVENTS_MEMORY: usize = 1024;
/// The prefix of the event id under which a session's unplaced objects were forgotten (`/` is
/// not allowed in an operator's event id, so the two never meet).
const UNPLACED_EVENT: &str = "unplaced/";

/// Settings of a cell's bin memory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MemorySettings {
    /// Items kept per bin ([`BinMemory::capacity`]).
    pub capacity: u32,
    /// Seed of the reservoir's slots.
    pub seed: u64,
    /// Ward height above which a cluster of a session is a new kind
    /// ([`ConstrainedConfig::new_kind_distance`]).
    pub new_kind_distance: f64,
}

impl Default for MemorySettings {
    /// 64 items per bin, seed 0, a new kind above a Ward height of 0.7 (docs/bin-memory.md).
    fn default() -> Self {
        MemorySettings {
            capacity: DEFAULT_MEMORY_SIZE,
            seed: 0,
            new_kind_distance: DEFAULT_NEW_KIND_DISTANCE,
        }
    }
}

/// Why a session cannot be decided with the cell's memory.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MemoryRefusal {
    /// The bins hold objects of earlier sessions and the manifest asks for another number of bins.
    #[error(
        "the cell's {held} bins hold what earlier sessions placed, and this session asks for {asked} \
         bins: empty every bin (`urs bins empty --all`) to change their number"
    )]
    OtherBinCount {
        /// Bins of the memory.
        held: usize,
        /// Bins of the manifest.
        asked: u32,
    },
    /// The remembered features come from another model.
    #[error(
        "the cell's bins were sorted with model {held}, and this session's features come from \
         {found}: they cannot be compared; empty every bin (`urs bins empty --all`) to change model"
    )]
    OtherModel {
        /// Model of the memory.
        held: String,
        /// Model of the session's features.
        found: String,
    },
}

/// What a session is decided with: the memory's version and its bins' anchors.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryPlan {
    /// The version, as the decision will name it.
    pub reference: MemoryRef,
    /// The non-empty bins.
    pub anchors: Vec<Anchor>,
}

/// One cell's bin memory with the decisions and events it applied (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Shift {
    /// Settings.
    pub settings: MemorySettings,
    /// The memory (no bins until the first session).
    pub memory: BinMemory,
    /// The last [`RECENT_DECISIONS`] decisions made with the memory, oldest first.
    recent: VecDeque<Decision>,
    /// The last [`EVENTS_MEMORY`] bin-emptied events applied, oldest first.
    events: VecDeque<String>,
}

/// SHA-256 (hex) of the memory's canonical encoding (bincode 2, standard configuration).
pub fn memory_digest(memory: &BinMemory) -> String {
    // A memory is plain data (numbers, strings, vectors): its encoding cannot fail.
    let bytes =
        bincode::serde::encode_to_vec(memory, bincode::config::standard()).unwrap_or_default();
    hex::encode(Sha256::digest(&bytes))
}

/// The version and digest of `memory`, as a decision names it.
pub fn memory_ref(memory: &BinMemory) -> MemoryRef {
    MemoryRef {
        version: memory.version,
        digest: memory_digest(memory),
    }
}

/// The published form of `memory` (its summary per bin, with the centroids deciding reads).
pub fn state_of(cell: &str, memory: &BinMemory, cause: MemoryCause) -> BinMemoryState {
    BinMemoryState {
        cell: cell.to_string(),
        version: memory.version,
        digest: memory_digest(memory),
        cause,
        model_sha256: memory.model_sha256.clone(),
        capacity: memory.capacity,
        seed: memory.seed,
        bins: memory
            .bins
            .iter()
            .map(|b| BinSummary {
                placed: b.placed,
                items: b.items.len() as u32,
                sessions: b.sessions.iter().cloned().collect(),
                centroid: b.centroid().unwrap_or_default(),
            })
            .collect(),
    }
}

/// The anchors of a published memory version: what [`BinMemory::anchors`] gave when it was made.
pub fn anchors_of_state(state: &BinMemoryState) -> Vec<Anchor> {
    state
        .bins
        .iter()
        .enumerate()
        .filter(|(_, b)| b.items > 0)
        .map(|(bin, b)| Anchor {
            bin,
            centroid: b.centroid.clone(),
            items: b.items as usize,
        })
        .collect()
}

/// Decides a session together with a memory version's `anchors` (cancelled soon after `cancel`
/// is set, for a stopping node): constrained agglomerative
/// clustering ([`urs_cluster::assign_to_bins`]) into the manifest's bins, MVEC's draws of one
/// view per object when the session has several views, the first views otherwise. The decision
/// names `reference`. A pure function of its arguments, as [`crate::decide`] is.
pub fn decide_with_anchors(
    manifest: &SessionManifest,
    features: &BTreeMap<ViewRef, Features>,
    anchors: &[Anchor],
    reference: MemoryRef,
    new_kind_distance: f64,
    cancel: &AtomicBool,
) -> Result<Decision, DecideError> {
    let (per_object, model) = gather(manifest, features)?;
    let method = manifest.resolved_method();
    let partitions = match method {
        Method::Mvec => manifest.clustering.partitions as usize,
        Method::SingleView | Method::Auto => 1,
    };
    let cfg = ConstrainedConfig {
        partitions,
        seed: manifest.seed,
        new_kind_distance,
    };
    let result =
        assign_to_bins_cancellable(&per_object, anchors, manifest.bins as usize, &cfg, cancel)
            .map_err(DecideError::Clustering)?;
    let mut decision = assemble(
        manifest,
        method,
        model,
        features.len(),
        &result.bins,
        &result.confidence,
    );
    decision.memory = Some(reference);
    Ok(decision)
}

/// A saved [`Shift`] that cannot be read back.
#[derive(Debug, thiserror::Error)]
pub enum ShiftDecodeError {
    /// Not a saved shift, or one of another format version.
    #[error("not a urs bin memory (format URSMEM01): the file starts {found:?}")]
    Magic {
        /// The first bytes found.
        found: Vec<u8>,
    },
    /// The body does not decode.
    #[error("the bin memory does not decode: {0}")]
    Body(#[source] bincode::error::DecodeError),
}

/// The header of a saved [`Shift`]: format name and version.
const FORMAT: &[u8; 8] = b"URSMEM01";

impl Shift {
    /// The bytes to save ([`Shift::from_bytes`] reads them): a format header, then bincode.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = FORMAT.to_vec();
        // Plain data: encoding into a vector cannot fail.
        let _ = bincode::serde::encode_into_std_write(self, &mut out, bincode::config::standard());
        out
    }

    /// Reads what [`Shift::to_bytes`] wrote.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ShiftDecodeError> {
        let Some(body) = bytes.strip_prefix(FORMAT.as_slice()) else {
            return Err(ShiftDecodeError::Magic {
                found: bytes.iter().take(FORMAT.len()).copied().collect(),
            });
        };
        let (shift, _): (Shift, usize) =
            bincode::serde::decode_from_slice(body, bincode::config::standard())
                .map_err(ShiftDecodeError::Body)?;
        Ok(shift)
    }

    /// A shift with an empty memory.
    pub fn new(settings: MemorySettings) -> Self {
        Shift {
            settings,
            memory: BinMemory::new(0, settings.capacity, settings.seed),
            recent: VecDeque::new(),
            events: VecDeque::new(),
        }
    }

    /// Whether the memory holds nothing.
    pub fn is_empty(&self) -> bool {
        self.memory.bins.iter().all(|b| b.items.is_empty())
    }

    /// The decision made with the memory for `session`, if it was (among the last
    /// [`RECENT_DECISIONS`]): a session decided again gets this one.
    pub fn decided(&self, session: &str) -> Option<&Decision> {
        self.recent.iter().rev().find(|d| d.session == session)
    }

    /// Whether `session` is already remembered (decided with the memory, perhaps long ago).
    pub fn has_applied(&self, session: &str) -> bool {
        self.memory.has_applied(session)
    }

    /// What `manifest` is decided with, or why it cannot be: the memory holds another number of
    /// bins, or features of another model (`model_sha256`: the session's).
    pub fn plan(
        &self,
        manifest: &SessionManifest,
        model_sha256: &str,
    ) -> Result<MemoryPlan, MemoryRefusal> {
        if !self.is_empty() {
            if self.memory.bins.len() != manifest.bins as usize {
                return Err(MemoryRefusal::OtherBinCount {
                    held: self.memory.bins.len(),
                    asked: manifest.bins,
                });
            }
            if !self.memory.model_sha256.is_empty() && self.memory.model_sha256 != model_sha256 {
                return Err(MemoryRefusal::OtherModel {
                    held: self.memory.model_sha256.clone(),
                    found: model_sha256.to_string(),
                });
            }
        }
        Ok(MemoryPlan {
            reference: memory_ref(&self.memory),
            anchors: self.memory.anchors(),
        })
    }

    /// Remembers a decision made with the memory: each object's views' features go to the bin it
    /// was given, and the decision is kept for [`Shift::decided`]. Returns the new version's
    /// cause, or `None` when the session was already remembered (nothing changes).
    pub fn remember(
        &mut self,
        decision: &Decision,
        manifest: &SessionManifest,
        features: &BTreeMap<ViewRef, Features>,
    ) -> Result<Option<MemoryCause>, MemoryError> {
        if self.memory.has_applied(&decision.session) {
            return Ok(None);
        }
        // Decisions run side by side (a heavy one never holds up a light one): a decision may
        // have used an older version than the one it is remembered onto.
        let used_version = decision
            .memory
            .as_ref()
            .map_or(self.memory.version, |m| m.version);
        if self.is_empty() && self.memory.bins.len() != decision.bins as usize {
            // An empty memory takes the session's number of bins (and keeps its version).
            let version = self.memory.version;
            let applied = std::mem::take(&mut self.memory.applied);
            self.memory = BinMemory::new(
                decision.bins as usize,
                self.settings.capacity,
                self.settings.seed,
            );
            self.memory.version = version;
            self.memory.applied = applied;
        }
        let bin_of: BTreeMap<u32, u32> = decision
            .assignments
            .iter()
            .map(|a| (a.object, a.bin))
            .collect();
        let placed: Vec<(u32, u32, Vec<&[f32]>)> = manifest
            .objects
            .iter()
            .filter_map(|o| {
                let bin = *bin_of.get(&o.id)?;
                let views: Vec<&[f32]> = (0..o.views)
                    .filter_map(|view| features.get(&ViewRef { object: o.id, view }))
                    .map(|f| f.values.as_slice())
                    .collect();
                (!views.is_empty()).then_some((o.id, bin, views))
            })
            .collect();
        match self
            .memory
            .apply(&decision.session, &decision.model_sha256, &placed)?
        {
            Applied::AlreadyApplied => return Ok(None),
            Applied::Updated => {}
        }
        self.recent.push_back(decision.clone());
        while self.recent.len() > RECENT_DECISIONS {
            self.recent.pop_front();
        }
        Ok(Some(MemoryCause::Session {
            session: decision.session.clone(),
            used_version,
        }))
    }

    /// Applies a bin-emptied event. Returns the new version's cause, or `None` when the event was
    /// already applied or there is nothing to empty (no session yet).
    pub fn empty(&mut self, event: &BinsEmptied) -> Result<Option<MemoryCause>, MemoryError> {
        if self.events.iter().any(|e| *e == event.event) {
            return Ok(None);
        }
        if self.memory.bins.is_empty() {
            return Ok(None);
        }
        self.memory.empty(event.bin.map(|b| b as usize))?;
        self.events.push_back(event.event.clone());
        while self.events.len() > EVENTS_MEMORY {
            self.events.pop_front();
        }
        Ok(Some(MemoryCause::Emptied {
            bin: event.bin,
            event: event.event.clone(),
        }))
    }

    /// The objects of a remembered session that the arm did not place: those of its decision
    /// outside `placed` (the objects the arm reported done). Empty when the session is not
    /// among the decisions kept ([`RECENT_DECISIONS`]).
    pub fn unplaced(&self, session: &str, placed: &BTreeSet<u32>) -> Vec<u32> {
        self.decided(session).map_or_else(Vec::new, |d| {
            let mut objects: Vec<u32> = d
                .assignments
                .iter()
                .map(|a| a.object)
                .filter(|o| !placed.contains(o))
                .collect();
            objects.sort_unstable();
            objects
        })
    }

    /// Forgets `objects` of a remembered session, which the arm did not place (see
    /// [`BinMemory::forget_unplaced`]); applied once per session. Returns the new version's
    /// cause, or `None` when nothing changes (no such objects, a session whose decision is no
    /// longer kept, bins emptied since, or already applied).
    pub fn forget_unplaced(&mut self, session: &str, objects: &[u32]) -> Option<MemoryCause> {
        let id = format!("{UNPLACED_EVENT}{session}");
        if objects.is_empty() || self.events.iter().any(|e| *e == id) {
            return None;
        }
        let decision = self.decided(session)?;
        let wanted: std::collections::BTreeSet<u32> = objects.iter().copied().collect();
        let pairs: Vec<(u32, u32)> = decision
            .assignments
            .iter()
            .filter(|a| wanted.contains(&a.object))
            .map(|a| (a.object, a.bin))
            .collect();
        if !self.memory.forget_unplaced(session, &pairs) {
            return None;
        }
        self.events.push_back(id);
        while self.events.len() > EVENTS_MEMORY {
            self.events.pop_front();
        }
        Some(MemoryCause::Unplaced {
            session: session.to_string(),
            objects: objects.to_vec(),
        })
    }

    /// The published form of the current version (`None` before the first session: no bins).
    pub fn state(&self, cell: &str, cause: MemoryCause) -> Option<BinMemoryState> {
        (!self.memory.bins.is_empty()).then(|| state_of(cell, &self.memory, cause))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_protocol::{ClusteringSpec, ObjectSpec, Pose};

    fn manifest(session: &str, objects: u32, views: u32, bins: u32) -> SessionManifest {
        SessionManifest {
            session: session.into(),
            cell: "c".into(),
            created_ns: 1,
            source: "test".into(),
            bins,
            seed: 7,
            clustering: ClusteringSpec::default(),
            objects: (0..objects)
                .map(|id| ObjectSpec {
                    id,
                    views,
                    pose: Pose::default(),
                    label: None,
                })
                .collect(),
            feature_space: None,
        }
    }

    /// Kind `kind` of 3, one unit vector each, with a small per-view offset.
    fn features(
        m: &SessionManifest,
        kind_of: impl Fn(u32) -> usize,
    ) -> BTreeMap<ViewRef, Features> {
        let mut out = BTreeMap::new();
        for o in &m.objects {
            for view in 0..o.views {
                let mut values = vec![0.0f32; 8];
                values[kind_of(o.id)] = 1.0;
                values[7] = 0.01 * view as f32;
                out.insert(
                    ViewRef { object: o.id, view },
                    Features {
                        session: m.session.clone(),
                        object: o.id,
                        view,
                        model_id: "m".into(),
                        model_sha256: "sha".into(),
                        dim: 8,
                        values,
                        worker: "w".into(),
                        capture_ns: 0,
                        compute_us: 0,
                    },
                );
            }
        }
        out
    }

    fn run(shift: &mut Shift, m: &SessionManifest, f: &BTreeMap<ViewRef, Features>) -> Decision {
        let plan = shift.plan(m, "sha").unwrap();
        let d = decide_with_anchors(
            m,
            f,
            &plan.anchors,
            plan.reference,
            shift.settings.new_kind_distance,
            &AtomicBool::new(false),
        )
        .unwrap();
        shift.remember(&d, m, f).unwrap();
        d
    }

    fn bins(d: &Decision) -> Vec<u32> {
        d.assignments.iter().map(|a| a.bin).collect()
    }

    #[test]
    fn kinds_keep_their_bins_from_one_session_to_the_next() {
        let mut shift = Shift::new(MemorySettings::default());
        // Session 1: kinds 0 and 1 only, 3 bins: no kind is split to fill the third bin.
        let m1 = manifest("s1", 4, 2, 3);
        let d1 = run(&mut shift, &m1, &features(&m1, |o| (o % 2) as usize));
        assert_eq!(d1.memory.as_ref().unwrap().version, 0);
        assert_eq!(bins(&d1), vec![0, 1, 0, 1]);
        // Session 2: kind 1 first, then a new kind 2, then kind 0.
        let m2 = manifest("s2", 3, 2, 3);
        let d2 = run(&mut shift, &m2, &features(&m2, |o| [1, 2, 0][o as usize]));
        assert_eq!(d2.memory.as_ref().unwrap().version, 1);
        assert_eq!(bins(&d2), vec![1, 2, 0]);
        assert_eq!(shift.memory.version, 2);
        // Deciding again against the recorded state gives the same decision, bit for bit.
        let mut replayed = Shift::new(MemorySettings::default());
        let r1 = run(&mut replayed, &m1, &features(&m1, |o| (o % 2) as usize));
        let state = replayed.state("c", MemoryCause::Restored).unwrap();
        assert_eq!(state.digest, d2.memory.as_ref().unwrap().digest);
        let again = decide_with_anchors(
            &m2,
            &features(&m2, |o| [1, 2, 0][o as usize]),
            &anchors_of_state(&state),
            d2.memory.clone().unwrap(),
            0.7,
            &AtomicBool::new(false),
        )
        .unwrap();
        assert_eq!(r1, d1);
        assert_eq!(again, d2);
    }

    #[test]
    fn objects_the_arm_did_not_place_are_forgotten_once_and_not_from_an_emptied_bin() {
        let mut shift = Shift::new(MemorySettings::default());
        let m1 = manifest("s1", 4, 1, 2);
        let d1 = run(&mut shift, &m1, &features(&m1, |o| (o % 2) as usize));
        assert_eq!(bins(&d1), vec![0, 1, 0, 1]);
        let m2 = manifest("s2", 2, 1, 2);
        run(&mut shift, &m2, &features(&m2, |o| (o % 2) as usize));
        let placed = |s: &Shift| s.memory.bins.iter().map(|b| b.placed).collect::<Vec<_>>();
        assert_eq!(placed(&shift), vec![3, 3]);
        // The arm placed objects 0 and 1 of s1: 2 (bin 0) and 3 (bin 1) are forgotten.
        let unplaced = shift.unplaced("s1", &BTreeSet::from([0, 1]));
        assert_eq!(unplaced, vec![2, 3]);
        let cause = shift.forget_unplaced("s1", &unplaced);
        assert_eq!(
            cause,
            Some(MemoryCause::Unplaced {
                session: "s1".into(),
                objects: vec![2, 3],
            })
        );
        assert_eq!(shift.memory.version, 3);
        assert_eq!(placed(&shift), vec![2, 2]);
        let kept: Vec<(String, u32)> = shift
            .memory
            .bins
            .iter()
            .flat_map(|b| b.items.iter().map(|i| (i.session.clone(), i.object)))
            .collect();
        assert!(!kept.contains(&("s1".into(), 2)) && !kept.contains(&("s1".into(), 3)));
        assert!(kept.contains(&("s1".into(), 0)) && kept.contains(&("s2".into(), 1)));
        // Once per session, and replayed from the cause alone the same memory.
        let before = shift.clone();
        assert_eq!(shift.forget_unplaced("s1", &[2, 3]), None);
        assert_eq!(shift, before);
        // A bin emptied since keeps its (new) count: only bin 1 loses s2's object 1.
        shift
            .empty(&BinsEmptied {
                cell: "c".into(),
                bin: Some(0),
                event: "e1".into(),
                operator: "op".into(),
                created_ns: 0,
            })
            .unwrap();
        assert!(shift.forget_unplaced("s2", &[0, 1]).is_some());
        assert_eq!(placed(&shift), vec![0, 1]);
        // Nothing to forget, or a session not decided here: no version.
        assert_eq!(shift.forget_unplaced("s3", &[0]), None);
        assert!(shift.unplaced("s3", &BTreeSet::new()).is_empty());
    }

    #[test]
    fn an_unplaced_object_named_twice_leaves_its_bin_once() {
        let mut shift = Shift::new(MemorySettings::default());
        let m1 = manifest("s1", 4, 1, 2);
        run(&mut shift, &m1, &features(&m1, |o| (o % 2) as usize));
        // Object 2 went to bin 0, object 3 to bin 1; a pair given twice counts once.
        assert!(shift
            .memory
            .forget_unplaced("s1", &[(2, 0), (2, 0), (3, 1)]));
        let placed: Vec<u64> = shift.memory.bins.iter().map(|b| b.placed).collect();
        assert_eq!(placed, vec![1, 1]);
    }

    #[test]
    fn a_session_remembered_twice_counts_once_and_keeps_its_decision() {
        let mut shift = Shift::new(MemorySettings::default());
        let m = manifest("s1", 4, 1, 2);
        let f = features(&m, |o| (o % 2) as usize);
        let d = run(&mut shift, &m, &f);
        let before = shift.clone();
        assert_eq!(shift.remember(&d, &m, &f).unwrap(), None);
        assert_eq!(shift, before);
        assert_eq!(shift.decided("s1"), Some(&d));
    }

    #[test]
    fn other_bin_counts_and_models_are_refused_until_every_bin_is_emptied() {
        let mut shift = Shift::new(MemorySettings::default());
        let m = manifest("s1", 4, 1, 2);
        run(&mut shift, &m, &features(&m, |o| (o % 2) as usize));
        let five = manifest("s2", 4, 1, 5);
        assert!(matches!(
            shift.plan(&five, "sha"),
            Err(MemoryRefusal::OtherBinCount { held: 2, asked: 5 })
        ));
        assert!(matches!(
            shift.plan(&m, "other"),
            Err(MemoryRefusal::OtherModel { .. })
        ));
        let all = BinsEmptied {
            cell: "c".into(),
            bin: None,
            event: "e1".into(),
            operator: "op".into(),
            created_ns: 0,
        };
        assert!(shift.empty(&all).unwrap().is_some());
        assert_eq!(shift.empty(&all).unwrap(), None, "the same event twice");
        assert_eq!(shift.memory.version, 2);
        let d = run(&mut shift, &five, &features(&five, |o| o as usize));
        assert_eq!(d.bins, 5);
        assert_eq!(shift.memory.bins.len(), 5);
        assert_eq!(shift.memory.version, 3);
    }

    #[test]
    fn a_saved_shift_reads_back_and_garbage_is_refused() {
        let mut shift = Shift::new(MemorySettings::default());
        let m = manifest("s1", 6, 2, 3);
        run(&mut shift, &m, &features(&m, |o| (o % 3) as usize));
        let bytes = shift.to_bytes();
        assert_eq!(Shift::from_bytes(&bytes).unwrap(), shift);
        assert!(matches!(
            Shift::from_bytes(b"garbage!"),
            Err(ShiftDecodeError::Magic { .. })
        ));
        assert!(matches!(
            Shift::from_bytes(&bytes[..bytes.len() / 2]),
            Err(ShiftDecodeError::Body(_))
        ));
    }

    #[test]
    fn the_published_state_decodes_and_names_the_digest() {
        let mut shift = Shift::new(MemorySettings::default());
        assert!(shift.state("c", MemoryCause::Restored).is_none());
        let m = manifest("s1", 6, 3, 3);
        run(&mut shift, &m, &features(&m, |o| (o % 3) as usize));
        let state = shift.state("c", MemoryCause::Restored).unwrap();
        let bytes = urs_protocol::encode(&state).unwrap();
        assert_eq!(
            urs_protocol::decode::<BinMemoryState>(&bytes).unwrap(),
            state
        );
        assert_eq!(state.digest, memory_digest(&shift.memory));
        assert_eq!(anchors_of_state(&state), shift.memory.anchors());
    }
}
