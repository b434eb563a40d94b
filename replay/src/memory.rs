//! The bin memory in a recording: every version consensus published (`urs/<cell>/bins/memory`),
//! to re-decide each session against the version its decision names, and the chain of versions
//! re-computed from the recorded sessions and bin-emptied events, digest for digest.
//!
//! A session's decision is checked against the recorded state of its version (the bins'
//! centroids and counts are all the decision reads), so a recording that starts mid-shift still
//! verifies its decisions. The chain (each version's full memory, reservoir included) can only be
//! re-computed from the shift's start: from the first session ever remembered (version 0 -> 1). A
//! recording that starts later says from which version the chain could not be followed.

use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;

use serde::Serialize;
use urs_decide::shift::{
    anchors_of_state, decide_with_anchors, memory_digest, MemorySettings, Shift,
};
use urs_protocol::{
    BinMemoryState, BinsEmptied, Decision, Features, MemoryCause, MemoryRef, SessionManifest,
    ViewRef,
};

/// What the memory check found, for a verdict.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MemoryReport {
    /// Memory versions recorded.
    pub versions: usize,
    /// Versions whose digest was re-computed from the recorded sessions and events and matched.
    pub chain_checked: usize,
    /// Why the chain stops where it does (`None`: followed to the last version).
    pub chain_note: Option<String>,
    /// Versions whose re-computed memory differs from the recorded one.
    pub divergences: Vec<String>,
}

/// What the chain needs of a session decided with the memory.
#[derive(Debug, Clone)]
struct ChainInput {
    manifest: SessionManifest,
    features: BTreeMap<ViewRef, Features>,
    decision: Decision,
}

/// The memory versions of a recording, and the chain of versions re-computed as the sessions
/// are checked (in whatever order their last messages come).
#[derive(Debug, Default)]
pub struct MemoryTrack {
    /// By version; a version published twice (a restart's `restored`) keeps the first.
    states: BTreeMap<u64, BinMemoryState>,
    emptied: BTreeMap<String, BinsEmptied>,
    /// The re-computed memory; `None` until the shift's first version is seen (or for good when
    /// the recording starts mid-shift, with `report.chain_note` saying so).
    chain: Option<Shift>,
    /// Sessions checked whose version the chain has not reached yet, by session id.
    waiting: BTreeMap<String, ChainInput>,
    /// Whether the first state has been seen (the chain starts there or never).
    started: bool,
    new_kind_distance: f64,
    report: MemoryReport,
}

/// The new-kind distance of the recorded consensus configuration (the default when none is
/// recorded, or it predates the bin memory).
pub fn recorded_new_kind_distance<'a>(
    configs: impl Iterator<Item = &'a (u64, urs_protocol::NodeConfig)>,
) -> f64 {
    configs
        .filter(|(_, c)| c.role == "consensus")
        .find_map(|(_, c)| {
            serde_json::from_str::<serde_json::Value>(&c.config_json)
                .ok()?
                .get("new_kind_distance")?
                .as_f64()
        })
        .unwrap_or_else(|| MemorySettings::default().new_kind_distance)
}

impl MemoryTrack {
    /// Takes what the memory check needs of a recorded message (memory versions, emptied bins).
    pub fn observe(&mut self, message: &urs_protocol::Inbound) {
        match message {
            urs_protocol::Inbound::BinMemory(s) => self.add_state(s.clone()),
            urs_protocol::Inbound::BinsEmptied(e) => self.add_emptied(e.clone()),
            _ => {}
        }
    }

    /// A track whose decisions use `new_kind_distance` (the recorded consensus's).
    pub fn new(new_kind_distance: f64) -> Self {
        MemoryTrack {
            new_kind_distance,
            ..MemoryTrack::default()
        }
    }

    /// Takes a recorded memory version.
    pub fn add_state(&mut self, state: BinMemoryState) {
        if !self.started {
            self.started = true;
            let starts_shift = state.version == 1
                && matches!(
                    state.cause,
                    MemoryCause::Session {
                        used_version: 0,
                        ..
                    }
                );
            if starts_shift {
                self.chain = Some(Shift::new(MemorySettings {
                    capacity: state.capacity,
                    seed: state.seed,
                    new_kind_distance: self.new_kind_distance,
                }));
            } else {
                self.report.chain_note = Some(format!(
                    "the recording starts at memory version {}: the versions before it (and so \
                     the chain) cannot be re-computed; decisions are still checked against each \
                     recorded version",
                    state.version
                ));
            }
        }
        if let Some(chain) = &self.chain {
            if state.version == chain.memory.version && state.version > 0 {
                // A restarted consensus republished the version it holds: it must be the same.
                if state.digest != memory_digest(&chain.memory) {
                    self.report.divergences.push(format!(
                        "memory version {} was published again with another digest (a restarted \
                         consensus lost or changed its memory)",
                        state.version
                    ));
                    self.chain = None;
                }
            }
        }
        if !self.states.contains_key(&state.version) {
            self.report.versions += 1;
            self.states.insert(state.version, state);
        }
        self.advance();
    }

    /// Takes a recorded bin-emptied event.
    pub fn add_emptied(&mut self, event: BinsEmptied) {
        self.emptied.entry(event.event.clone()).or_insert(event);
        self.advance();
    }

    /// A session was checked: its recorded inputs and decision, for the chain.
    pub fn session_checked(
        &mut self,
        manifest: &SessionManifest,
        features: &BTreeMap<ViewRef, Features>,
        decision: &Decision,
    ) {
        if decision.memory.is_none() || self.chain.is_none() && self.started {
            return;
        }
        self.waiting.insert(
            decision.session.clone(),
            ChainInput {
                manifest: manifest.clone(),
                features: features.clone(),
                decision: decision.clone(),
            },
        );
        self.advance();
    }

    /// Moves the chain over every next version whose inputs are in.
    fn advance(&mut self) {
        loop {
            let Some(chain) = self.chain.as_mut() else {
                self.waiting.clear();
                return;
            };
            let next = chain.memory.version + 1;
            let Some(state) = self.states.get(&next) else {
                return;
            };
            let applied = match &state.cause {
                MemoryCause::Session { session, .. } => {
                    let Some(input) = self.waiting.remove(session) else {
                        return;
                    };
                    chain
                        .remember(&input.decision, &input.manifest, &input.features)
                        .map(|c| c.is_some())
                }
                MemoryCause::Emptied { event, bin } => {
                    let e = self.emptied.get(event).cloned().unwrap_or(BinsEmptied {
                        cell: state.cell.clone(),
                        bin: *bin,
                        event: event.clone(),
                        operator: String::new(),
                        created_ns: 0,
                    });
                    chain.empty(&e).map(|c| c.is_some())
                }
                MemoryCause::Unplaced { session, objects } => {
                    Ok(chain.forget_unplaced(session, objects).is_some())
                }
                MemoryCause::Restored => {
                    // The version was recorded only as a restarted consensus republished it.
                    self.report.chain_note = Some(format!(
                        "memory version {next} is recorded only as restored (what made it was \
                         not recorded); the chain stops at {}",
                        chain.memory.version
                    ));
                    self.chain = None;
                    return;
                }
            };
            let problem = match applied {
                Ok(true) if memory_digest(&chain.memory) == state.digest => None,
                Ok(true) => Some(format!(
                    "memory version {next} ({:?}): the re-computed memory (digest {}) differs \
                     from the recorded one ({})",
                    state.cause,
                    memory_digest(&chain.memory),
                    state.digest
                )),
                Ok(false) => Some(format!(
                    "memory version {next} ({:?}) changes nothing when re-computed",
                    state.cause
                )),
                Err(e) => Some(format!("memory version {next} ({:?}): {e}", state.cause)),
            };
            match problem {
                None => self.report.chain_checked += 1,
                Some(p) => {
                    self.report.divergences.push(p);
                    self.chain = None;
                }
            }
        }
    }

    /// The report, once every message was read: where the chain stopped, and why.
    pub fn finish(mut self) -> MemoryReport {
        if let Some(chain) = &self.chain {
            let last = self.states.keys().next_back().copied().unwrap_or(0);
            if chain.memory.version < last && self.report.chain_note.is_none() {
                let next = chain.memory.version + 1;
                let why = match self.states.get(&next).map(|s| &s.cause) {
                    Some(MemoryCause::Session { session, .. }) => {
                        format!("session {session} is not whole in the recording")
                    }
                    Some(_) => "its event is missing".to_string(),
                    None => "it is not in the recording".to_string(),
                };
                self.report.chain_note = Some(format!(
                    "the chain stops at memory version {}: version {next} cannot be re-computed \
                     ({why})",
                    chain.memory.version
                ));
            }
        }
        self.report
    }

    /// Whether the recording holds the version `reference` names (version 0, the empty memory,
    /// needs none).
    pub fn holds(&self, reference: &MemoryRef) -> bool {
        reference.version == 0 || self.states.contains_key(&reference.version)
    }

    /// Whether the recording holds any memory version.
    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    /// Decides `manifest` again against the memory version `reference` names. Version 0 is the
    /// empty memory.
    pub fn decide(
        &self,
        manifest: &SessionManifest,
        features: &BTreeMap<ViewRef, Features>,
        reference: &MemoryRef,
    ) -> Result<Decision, String> {
        let anchors = match self.states.get(&reference.version) {
            Some(state) if state.digest == reference.digest => anchors_of_state(state),
            Some(state) => {
                return Err(format!(
                    "the decision names memory version {} with digest {}, the recording's has {}",
                    reference.version, reference.digest, state.digest
                ))
            }
            None if reference.version == 0 => Vec::new(),
            None => {
                return Err(format!(
                    "memory version {} is not in the recording (published before it began?)",
                    reference.version
                ))
            }
        };
        decide_with_anchors(
            manifest,
            features,
            &anchors,
            reference.clone(),
            self.new_kind_distance,
            &AtomicBool::new(false),
        )
        .map_err(|e| format!("the replay cannot decide with the memory: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use super::*;
    use urs_protocol::{ClusteringSpec, ObjectSpec, Pose};

    fn session(sid: &str) -> (SessionManifest, BTreeMap<ViewRef, Features>) {
        let manifest = SessionManifest {
            session: sid.into(),
            cell: "c".into(),
            created_ns: 1,
            source: "test".into(),
            bins: 2,
            seed: 3,
            clustering: ClusteringSpec::default(),
            objects: (0..4)
                .map(|id| ObjectSpec {
                    id,
                    views: 1,
                    pose: Pose::default(),
                    label: None,
                })
                .collect(),
            feature_space: None,
        };
        let features = (0..4u32)
            .map(|object| {
                let mut values = vec![0.0f32; 4];
                values[(object % 2) as usize] = 1.0;
                values[3] = 0.01 * object as f32;
                let f = Features {
                    session: sid.into(),
                    object,
                    view: 0,
                    model_id: "m".into(),
                    model_sha256: "sha".into(),
                    dim: 4,
                    values,
                    worker: "w".into(),
                    capture_ns: 0,
                    compute_us: 0,
                };
                (ViewRef { object, view: 0 }, f)
            })
            .collect();
        (manifest, features)
    }

    /// Session `sid` decided and remembered live, its version and its inputs recorded.
    fn decide_and_record(live: &mut Shift, track: &mut MemoryTrack, sid: &str) {
        let (m, f) = session(sid);
        let plan = live.plan(&m, "sha").unwrap();
        let d = decide_with_anchors(
            &m,
            &f,
            &plan.anchors,
            plan.reference,
            live.settings.new_kind_distance,
            &AtomicBool::new(false),
        )
        .unwrap();
        let cause = live.remember(&d, &m, &f).unwrap().unwrap();
        track.add_state(live.state("c", cause).unwrap());
        track.session_checked(&m, &f, &d);
    }

    #[test]
    fn a_recorded_chain_with_forgotten_objects_is_re_computed() {
        let settings = MemorySettings::default();
        let mut live = Shift::new(settings);
        let mut track = MemoryTrack::new(settings.new_kind_distance);
        for sid in ["s1", "s2"] {
            decide_and_record(&mut live, &mut track, sid);
            // The arm placed object 0 only.
            let unplaced = live.unplaced(sid, &BTreeSet::from([0]));
            let cause = live.forget_unplaced(sid, &unplaced).unwrap();
            track.add_state(live.state("c", cause).unwrap());
        }
        let report = track.finish();
        assert_eq!(report.divergences, Vec::<String>::new());
        assert_eq!((report.versions, report.chain_checked), (4, 4));
    }

    #[test]
    fn a_forgotten_object_list_that_does_not_match_diverges() {
        let settings = MemorySettings::default();
        let mut live = Shift::new(settings);
        let mut track = MemoryTrack::new(settings.new_kind_distance);
        decide_and_record(&mut live, &mut track, "s1");
        live.forget_unplaced("s1", &[1, 2, 3]).unwrap();
        // Recorded as if only object 3 had been forgotten.
        let forged = MemoryCause::Unplaced {
            session: "s1".into(),
            objects: vec![3],
        };
        track.add_state(live.state("c", forged).unwrap());
        let report = track.finish();
        assert_eq!(report.chain_checked, 1);
        assert_eq!(report.divergences.len(), 1, "{:?}", report.divergences);
    }
}
