//! `urs verify`: re-runs a recording's inputs (manifests and frames) through fresh embedding,
//! decision and arm planning code (the pure crates the nodes run: `urs-embed`, `urs-decide`,
//! `urs-arm`), in process, and compares every output with the recorded one.
//!
//! What is compared, and how strictly:
//! - features: every recorded vector against a fresh one from the same frame bytes, within
//!   `tolerance` (absolute, per value; default 1e-4); a recorded rejection must be rejected again;
//! - decisions: the encoded bytes, bit for bit, of `decide(manifest, fresh features)`;
//! - arm commands: the encoded bytes, bit for bit, of each recorded command against the plan for
//!   the fresh decision from the joints the arm started it at, as the recording shows them; a
//!   command re-sent after a recorded interruption is compared with its own plan and counted (see
//!   `arm_check.rs`); no session may have been decided twice.
//!
//! A session the recording does not hold whole (messages lost while the router or the recorder
//! was down, a file that begins or ends mid-session) is [`Outcome::Incomplete`], with what is
//! missing, not diverged: what is there is still compared. [`verify_joined`] verifies the files of
//! a shift as one stream, so that a session across two files is whole.
//!
//! With the configuration the cell ran: each node publishes its configuration when it starts
//! (`urs/<cell>/config/<role>/<id>`) and the recorder records it. An arm's commands are
//! re-planned with the arm-bridge's recorded `urs_arm::ArmConfig` (tool length, bins, limits,
//! workspace), the features re-made by the embedder of the workers' recorded [`EmbedConfig`]
//! ([`embedding_for`]); see [`crate::configs`].
//! A recording without configurations (made before nodes published them) falls back to the
//! defaults, with the feature space its features name. The [`Verdict`] says which was used.
//!
//! In bounded memory: a recording is read twice, streaming (`verify_sources`). The first pass
//! ([`crate::Scanned`]) finds the configurations and where each session's messages begin and
//! end; the second holds a session from its first message to its last, checks it there
//! (`check_one`) and lets it go, so memory holds the sessions under way (and the embedder),
//! not the file. The verdicts, and their order, are those of reading the file whole.
//!
//! Nothing here reads a clock or depends on arrival order: views are processed in (object, view)
//! order, MVEC draws come from the manifest's seed, and the time fields of the outputs are copied
//! from inputs (capture time), never read.

use std::collections::BTreeMap;

use urs_embed::{EmbedConfig, EmbedInput, Embedder};
use urs_protocol::{
    encode, ArmCommand, Decision, Features, Frame, FrameRejected, Inbound, Key, SessionError,
    SessionManifest, ViewRef,
};
use urs_recording::RecordingError;

use crate::arm_check::{self, Timeline};
use crate::cache::{frame_key, FrameCache};
use crate::configs::{arm_config_for, configs_from, non_default, RecordedConfigs, WORKER_ROLE};
pub use crate::configs::{embedding_for, ConfigUsed};
use crate::scan::{Source, Span};
pub use crate::stream::{joinable, verify_joined};
pub use crate::verdict::{print, EmbeddingUsed, Outcome, SessionVerdict, Verdict};

/// Options of a verification.
#[derive(Debug, Clone)]
pub struct VerifyOptions {
    /// Largest absolute difference allowed between a recorded and a fresh feature value.
    pub tolerance: f32,
    /// Frames per inference batch.
    pub batch: usize,
    /// Fresh features kept by the frame bytes they were made from, so that a frame seen again
    /// (the same bytes, encoding and region) is not embedded twice (0: every frame is embedded;
    /// see [`crate::cache`]).
    pub frame_cache: usize,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        Self {
            tolerance: 1e-4,
            batch: 8,
            frame_cache: crate::cache::DEFAULT_FRAME_CACHE,
        }
    }
}

/// Errors that stop a verification before any comparison.
#[derive(Debug, thiserror::Error)]
pub enum VerifyError {
    /// The model on this machine is not the one the recording used.
    #[error("the recording's features come from model {recorded}, this machine has {local}: verification needs the same model")]
    ModelMismatch {
        /// Feature space and sha256 of the recording.
        recorded: String,
        /// Feature space and sha256 of the embedder given.
        local: String,
    },
    /// A recorded arm-bridge configuration is not an arm configuration.
    #[error("recorded configuration of arm-bridge {id}: {source}")]
    ArmConfig {
        /// The node id.
        id: String,
        /// What parsing it said.
        #[source]
        source: serde_json::Error,
    },
    /// A recorded worker configuration does not say what it embedded with.
    #[error("recorded configuration of inference-worker {id}: {source}")]
    WorkerConfig {
        /// The node id.
        id: String,
        /// What reading it said.
        #[source]
        source: urs_embed::EmbedError,
    },
    /// The features name a feature space whose recipe is unknown here.
    #[error("unknown feature space {0:?} in the recording")]
    UnknownFeatureSpace(String),
    /// The recording could not be read again for the second pass (changed or damaged since it
    /// was scanned).
    #[error(transparent)]
    Read(#[from] RecordingError),
}

#[derive(Debug, Default)]
struct Recorded {
    cell: String,
    manifest: Option<SessionManifest>,
    frames: BTreeMap<ViewRef, Frame>,
    features: BTreeMap<ViewRef, Features>,
    rejected: BTreeMap<ViewRef, FrameRejected>,
    decisions: Vec<Decision>,
    commands: Vec<ArmCommand>,
    /// Log time of the first arm command: sessions reach the arm in this order.
    first_command_ns: Option<u64>,
    errors: Vec<SessionError>,
}

/// Adds a urs message (through `decode_keyed`: a message its key disowns is left out, as every
/// node leaves it out) to the session it belongs to.
fn add(sessions: &mut BTreeMap<String, Recorded>, log_time_ns: u64, key: Key, message: Inbound) {
    match (key, message) {
        (Key::Manifest { cell, session }, Inbound::Manifest(man)) => {
            let s = sessions.entry(session).or_default();
            s.cell = cell;
            s.manifest.get_or_insert(man);
        }
        (Key::Frame { session, .. }, Inbound::Frame(f)) => {
            // A re-dispatched frame is recorded once per dispatch, with the same bytes.
            let view = ViewRef {
                object: f.object,
                view: f.view,
            };
            sessions
                .entry(session)
                .or_default()
                .frames
                .entry(view)
                .or_insert(f);
        }
        (Key::Features { session, .. }, Inbound::Features(f)) => {
            let view = ViewRef {
                object: f.object,
                view: f.view,
            };
            sessions
                .entry(session)
                .or_default()
                .features
                .entry(view)
                .or_insert(f);
        }
        (Key::FrameRejected { session, .. }, Inbound::Rejected(r)) => {
            let view = ViewRef {
                object: r.object,
                view: r.view,
            };
            sessions
                .entry(session)
                .or_default()
                .rejected
                .entry(view)
                .or_insert(r);
        }
        (Key::Decision { session, .. }, Inbound::Decision(d)) => {
            sessions.entry(session).or_default().decisions.push(d);
        }
        (Key::SessionError { session, .. }, Inbound::SessionError(e)) => {
            sessions.entry(session).or_default().errors.push(e);
        }
        (Key::ArmCommand { .. }, Inbound::ArmCommand(c)) => {
            let s = sessions.entry(c.session.clone()).or_default();
            s.first_command_ns.get_or_insert(log_time_ns);
            s.commands.push(c);
        }
        _ => {}
    }
}

fn diff_decisions(recorded: &Decision, fresh: &Decision) -> Vec<String> {
    let mut out = Vec::new();
    for (a, b) in recorded.assignments.iter().zip(&fresh.assignments) {
        if a.bin != b.bin {
            out.push(format!(
                "object {}: recorded bin {}, replayed bin {}",
                a.object, a.bin, b.bin
            ));
        } else if a.confidence.to_bits() != b.confidence.to_bits() {
            out.push(format!(
                "object {}: recorded confidence {:?}, replayed {:?}",
                a.object, a.confidence, b.confidence
            ));
        }
    }
    if recorded.assignments.len() != fresh.assignments.len() {
        out.push(format!(
            "recorded {} assignments, replayed {}",
            recorded.assignments.len(),
            fresh.assignments.len()
        ));
    }
    for (what, a, b) in [
        (
            "method",
            recorded.method.to_string(),
            fresh.method.to_string(),
        ),
        ("bins", recorded.bins.to_string(), fresh.bins.to_string()),
        ("seed", recorded.seed.to_string(), fresh.seed.to_string()),
        (
            "features used",
            recorded.features_used.to_string(),
            fresh.features_used.to_string(),
        ),
        (
            "model",
            recorded.model_sha256.clone(),
            fresh.model_sha256.clone(),
        ),
        ("session", recorded.session.clone(), fresh.session.clone()),
    ] {
        if a != b {
            out.push(format!("{what}: recorded {a}, replayed {b}"));
        }
    }
    if out.is_empty() {
        out.push("the encoded decisions differ in a field not listed above".into());
    }
    out
}

/// The feature space (model id and recipe, see `urs_embed::Recipe`) of the first features in a
/// recording (of its first session, by id, that holds any), if it holds any.
pub fn recorded_feature_space<S: Source + ?Sized>(rec: &S) -> Option<String> {
    rec.scan().feature_space()
}

/// Verifies a recording (a [`urs_recording::Recording`] in memory, or a file
/// [`crate::Scanned`] and streamed) with a loaded embedder (whose feature space must be the
/// recording's: see [`embedding_for`]); arms are re-planned with their recorded configurations.
pub fn verify<S: Source>(
    rec: &S,
    embedder: &mut Embedder,
    opts: &VerifyOptions,
) -> Result<Verdict, VerifyError> {
    verify_sources(&[rec as &dyn Source], embedder, opts)
}

/// What the sessions' checks carry from one to the next: the embedder, the features it made
/// (by frame digest), and the chain of memory versions.
struct Run<'a> {
    embedder: &'a mut Embedder,
    cache: FrameCache,
    memory: crate::memory::MemoryTrack,
}

/// What every session's check shares.
struct Context<'a> {
    local_sha: &'a str,
    local_space: &'a str,
    configs: &'a RecordedConfigs,
}

/// Verifies recordings that follow each other as one stream, in two passes: the first (each
/// source's [`crate::Scanned`]) says where each session's messages begin and end; the second
/// streams the messages, holds each session from its first message to its last, and checks it
/// there ([`check_one`]), so that memory holds the sessions under way, not the file. The arm
/// timeline is trimmed as sessions end ([`Timeline::trim`]). Verdicts come in the order the
/// sessions reached the arm (the others after them, by id), as if the whole file were read.
pub(crate) fn verify_sources(
    sources: &[&dyn Source],
    embedder: &mut Embedder,
    opts: &VerifyOptions,
) -> Result<Verdict, VerifyError> {
    let scans: Vec<_> = sources.iter().map(|s| s.scan()).collect();
    let local_sha = embedder.model().spec.sha256.clone();
    let local_space = embedder.feature_space();
    let configs = configs_from(scans.iter().flat_map(|s| s.configs.iter()))?;
    for (worker, e) in &configs.workers {
        if e.model_id != local_space || e.model_sha256 != local_sha {
            return Err(VerifyError::ModelMismatch {
                recorded: format!("{} ({}, worker {worker})", e.model_id, e.model_sha256),
                local: format!("{local_space} ({local_sha})"),
            });
        }
    }
    let embed_used = match configs.workers.first() {
        Some((worker, e)) => ConfigUsed {
            recorded_by: Some(format!("{WORKER_ROLE}/{worker}")),
            non_default: non_default(&e.embed, &EmbedConfig::default()),
        },
        None => ConfigUsed {
            recorded_by: None,
            non_default: EmbedConfig::from_feature_space(&local_space)
                .map(|c| non_default(&c, &EmbedConfig::default()))
                .unwrap_or_default(),
        },
    };
    let mut run = Run {
        embedder,
        cache: FrameCache::new(opts.frame_cache),
        memory: crate::memory::MemoryTrack::new(crate::memory::recorded_new_kind_distance(
            scans.iter().flat_map(|s| s.configs.iter()),
        )),
    };
    let mut verdict = Verdict {
        path: scans
            .first()
            .map(|s| s.path.display().to_string())
            .unwrap_or_default(),
        embedding: EmbeddingUsed {
            feature_space: local_space.clone(),
            model_sha256: local_sha.clone(),
            config: embed_used,
        },
        sessions: Vec::new(),
        memory: Default::default(),
    };
    // Where each session lies in the joined stream, and which end at each message.
    let mut spans: BTreeMap<String, Span> = BTreeMap::new();
    let mut offset = 0u64;
    for scan in &scans {
        for (sid, span) in scan.sessions() {
            let at = Span {
                first: offset + span.first,
                last: offset + span.last,
            };
            spans
                .entry(sid.clone())
                .and_modify(|s| s.last = at.last)
                .or_insert(at);
        }
        offset += scan.message_count;
    }
    let mut ending: BTreeMap<u64, Vec<&str>> = BTreeMap::new();
    for (sid, span) in &spans {
        ending.entry(span.last).or_default().push(sid);
    }
    drop(scans);
    let ctx = Context {
        local_sha: &local_sha,
        local_space: &local_space,
        configs: &configs,
    };
    let mut open: BTreeMap<String, Recorded> = BTreeMap::new();
    let mut timeline = Timeline::default();
    let mut checked: Vec<(Option<u64>, String, SessionVerdict)> = Vec::new();
    let mut at = 0u64;
    for source in sources {
        for m in source.messages()? {
            let m = m?;
            if m.is_urs() {
                if let Ok((key, message)) = m.decode() {
                    run.memory.observe(&message);
                    timeline.push(&key, &message);
                    add(&mut open, m.log_time_ns, key, message);
                }
            }
            if let Some(ended) = ending.remove(&at) {
                for sid in ended {
                    if let Some(r) = open.remove(sid) {
                        let first_command_ns = r.first_command_ns;
                        let v = check_one(sid, r, &mut run, opts, &ctx, &timeline)?;
                        checked.push((first_command_ns, sid.to_string(), v));
                    }
                }
                timeline.trim(|s| {
                    spans
                        .get(s)
                        .is_some_and(|sp| sp.first <= at && at < sp.last)
                });
            }
            at += 1;
        }
    }
    // Sessions the first pass did not see end (the file grew between the passes).
    for (sid, r) in std::mem::take(&mut open) {
        let first_command_ns = r.first_command_ns;
        let v = check_one(&sid, r, &mut run, opts, &ctx, &timeline)?;
        checked.push((first_command_ns, sid, v));
    }
    // Sessions in the order they reached the arm (the others after them, by id). Each command
    // was re-planned from the joints the recording shows the arm started it at, whatever the
    // order.
    checked.sort_by(|a, b| (a.0.unwrap_or(u64::MAX), &a.1).cmp(&(b.0.unwrap_or(u64::MAX), &b.1)));
    verdict.sessions = checked.into_iter().map(|(_, _, v)| v).collect();
    verdict.memory = run.memory.finish();
    Ok(verdict)
}

/// Checks one session, whole (its last message read): fresh features from its frames, the
/// decision from them, the arm's commands from the decision (see `check_arm`).
fn check_one(
    sid: &str,
    r: Recorded,
    run: &mut Run<'_>,
    opts: &VerifyOptions,
    ctx: &Context<'_>,
    timeline: &Timeline,
) -> Result<SessionVerdict, VerifyError> {
    let Run {
        embedder,
        cache,
        memory,
    } = run;
    let mut v = SessionVerdict {
        session: sid.to_string(),
        ..SessionVerdict::default()
    };
    let Some(manifest) = &r.manifest else {
        // Published before this recording began (or lost): what is there is still checked.
        v.incomplete
            .push("no manifest recorded (published before the recording began, or lost)".into());
        let failed = r.errors.iter().any(|e| e.stage == "arm-bridge");
        check_arm(&mut v, &r, None, failed, ctx.configs, timeline);
        return Ok(v);
    };
    if let Some(f) = r.features.values().next() {
        if f.model_sha256 != ctx.local_sha || f.model_id != ctx.local_space {
            return Err(VerifyError::ModelMismatch {
                recorded: format!("{} ({})", f.model_id, f.model_sha256),
                local: format!("{} ({})", ctx.local_space, ctx.local_sha),
            });
        }
    }

    // Fresh inference on the recorded frames, in (object, view) order.
    let views: Vec<(&ViewRef, &Frame)> = r.frames.iter().collect();
    let mut fresh: BTreeMap<ViewRef, Features> = BTreeMap::new();
    for chunk in views.chunks(opts.batch.max(1)) {
        let images: Vec<EmbedInput<'_>> = chunk
            .iter()
            .map(|(_, f)| EmbedInput {
                data: f.data.as_slice(),
                encoding: f.encoding,
                roi: f.roi,
            })
            .collect();
        // Frames whose bytes were embedded earlier in this verification take those features.
        // Which were, decided before any of this chunk is embedded (two equal frames in one
        // chunk are both embedded).
        let keys: Vec<[u8; 32]> = images.iter().map(frame_key).collect();
        let kept: Vec<Option<Vec<f32>>> = keys.iter().map(|k| cache.get(k).cloned()).collect();
        let to_embed: Vec<EmbedInput<'_>> = images
            .iter()
            .zip(&kept)
            .filter(|(_, kept)| kept.is_none())
            .map(|(i, _)| *i)
            .collect();
        let mut embedded = embedder.embed(&to_embed).into_iter();
        let mut results = Vec::with_capacity(images.len());
        for (key, kept) in keys.iter().zip(kept) {
            match kept {
                Some(values) => {
                    v.frames_cached += 1;
                    results.push(Ok(values));
                }
                None => {
                    let Some(result) = embedded.next() else {
                        break;
                    };
                    if let Ok(values) = &result {
                        cache.insert(*key, values);
                    }
                    results.push(result);
                }
            }
        }
        for ((view, frame), result) in chunk.iter().zip(results) {
            v.frames += 1;
            match (result, r.features.get(view)) {
                (Ok(values), recorded) => {
                    if let Some(rf) = recorded {
                        if rf.values.len() != values.len() {
                            v.divergences.push(format!(
                                "features {}/{}: recorded dim {}, replayed {}",
                                view.object,
                                view.view,
                                rf.values.len(),
                                values.len()
                            ));
                        } else {
                            let d = rf
                                .values
                                .iter()
                                .zip(&values)
                                .map(|(a, b)| (a - b).abs())
                                .fold(0.0f32, f32::max);
                            v.max_feature_diff = v.max_feature_diff.max(d);
                            if d > opts.tolerance {
                                v.divergences.push(format!(
                                    "features {}/{}: max abs difference {d:e} > tolerance {:e}",
                                    view.object, view.view, opts.tolerance
                                ));
                            }
                        }
                    } else if r.rejected.contains_key(view) {
                        v.divergences.push(format!(
                            "frame {}/{}: rejected in the recording, embedded by the replay",
                            view.object, view.view
                        ));
                    }
                    fresh.insert(
                        **view,
                        Features {
                            session: sid.to_string(),
                            object: view.object,
                            view: view.view,
                            model_id: ctx.local_space.to_string(),
                            model_sha256: ctx.local_sha.to_string(),
                            dim: values.len() as u32,
                            values,
                            worker: "verify".into(),
                            capture_ns: frame.capture_ns,
                            compute_us: 0,
                        },
                    );
                }
                (Err(e), Some(_)) => v.divergences.push(format!(
                    "frame {}/{}: features in the recording, but the replay rejects it: {e}",
                    view.object, view.view
                )),
                (Err(_), None) => {}
            }
        }
    }

    // Fresh decision, when the recording holds what consensus decided on.
    // A consensus that restarts while the session is still served decides it again, by
    // design (an arm-bridge may have missed the first); only the same bytes are harmless.
    if r.decisions.len() > 1 {
        if r.decisions.iter().all(|d| *d == r.decisions[0]) {
            v.notes.push(format!(
                "decided {} times, every decision the same (a consensus restarted)",
                r.decisions.len()
            ));
        } else {
            v.divergences.push(format!(
                "the session was decided {} times, and the decisions differ",
                r.decisions.len()
            ));
        }
    }
    let arm_failed = r.errors.iter().any(|e| e.stage == "arm-bridge");
    let recorded = r.decisions.first();
    if recorded.is_none() {
        for e in &r.errors {
            v.notes.push(format!(
                "failed in the recording ({}: {:?}: {})",
                e.stage, e.code, e.reason
            ));
        }
        if r.errors.is_empty() {
            v.incomplete
                .push("no decision and no error recorded".into());
        }
    }
    // Consensus decided on the views whose features it had (rejected ones were left out).
    fresh.retain(|view, _| r.features.contains_key(view));
    let without_frames = r
        .features
        .keys()
        .filter(|view| !r.frames.contains_key(view))
        .count();
    if without_frames > 0 {
        v.incomplete.push(format!(
            "{without_frames} of {} recorded features without their frame",
            r.features.len()
        ));
    }
    let features_missing = recorded
        .map(|d| (d.features_used as usize).saturating_sub(r.features.len()))
        .unwrap_or(0);
    if let Some(d) = recorded.filter(|_| features_missing > 0) {
        v.incomplete.push(format!(
            "{} of the {} features decided on recorded",
            r.features.len(),
            d.features_used
        ));
    }
    // The decision the arm plans from: the replayed one, or the recorded one when the replay
    // cannot be compared (inputs missing).
    // A memory version the recording lacks (published while the recorder was down) is a missing
    // input, like a missing frame: the decision cannot be compared.
    let memory_missing = recorded
        .and_then(|d| d.memory.as_ref())
        .filter(|m| !memory.holds(m))
        .map(|m| m.version);
    if let Some(version) = memory_missing {
        v.incomplete.push(format!(
            "bin memory version {version} (the one the decision used) not recorded"
        ));
    }
    let inputs_whole = without_frames == 0 && features_missing == 0 && memory_missing.is_none();
    let decision = if inputs_whole {
        // A session decided with the bin memory is decided again against the recorded version
        // its decision names.
        let fresh_decision = match recorded.and_then(|d| d.memory.as_ref()) {
            Some(reference) => memory.decide(manifest, &fresh, reference),
            None => urs_decide::decide(manifest, &fresh).map_err(|e| e.to_string()),
        };
        match fresh_decision {
            Ok(d) => Some(d),
            Err(e) => {
                if recorded.is_some() {
                    v.divergences.push(format!("the replay cannot decide: {e}"));
                }
                None
            }
        }
    } else {
        recorded.cloned()
    };
    if let (Some(recorded), Some(decision)) = (recorded, &decision) {
        if inputs_whole {
            v.decision_compared = true;
            let same = matches!((encode(recorded), encode(decision)), (Ok(a), Ok(b)) if a == b);
            if !same {
                for d in diff_decisions(recorded, decision) {
                    v.divergences.push(format!("decision: {d}"));
                }
            }
        }
    }
    if let Some(d) = recorded {
        memory.session_checked(manifest, &r.features, d);
    }
    let expected = decision.as_ref().map(|d| (d, manifest));
    check_arm(&mut v, &r, expected, arm_failed, ctx.configs, timeline);
    Ok(v)
}

/// Re-plans the session's arm commands with the arm's recorded configuration, each from its own
/// start joints (see `arm_check.rs`).
fn check_arm(
    v: &mut SessionVerdict,
    r: &Recorded,
    expected: Option<(&Decision, &SessionManifest)>,
    arm_failed: bool,
    configs: &RecordedConfigs,
    timeline: &Timeline,
) {
    let arm_id = r
        .commands
        .first()
        .map_or("arm0".to_string(), |c| c.arm.clone());
    if expected.is_none() && r.commands.is_empty() {
        return;
    }
    let (config, used) = arm_config_for(configs, &r.cell, &arm_id, r.first_command_ns);
    v.arm = Some((arm_id.clone(), used));
    let planner = match config.planner() {
        Ok(p) => p,
        Err(e) => {
            v.divergences.push(format!("arm configuration: {e}"));
            return;
        }
    };
    let planned = match expected {
        Some((decision, manifest)) => {
            let plan = config
                .bin_poses(decision.bins)
                .map_err(urs_arm::PlanError::from)
                .and_then(|bins| urs_arm::plan(decision, manifest, &arm_id, &bins));
            match plan {
                Ok(p) => Some(p),
                Err(e) => {
                    if !r.commands.is_empty() {
                        v.divergences.push(format!(
                            "the replay refuses the decision the arm executed: {e}"
                        ));
                    }
                    return;
                }
            }
        }
        None => {
            v.notes.push(
                "no decision to plan from: each recorded command re-planned from its own pick and place"
                    .into(),
            );
            None
        }
    };
    let events = timeline.arms.get(&arm_id).map_or(&[][..], Vec::as_slice);
    let check =
        arm_check::check_session(events, &v.session, &planner, planned.as_deref(), arm_failed);
    v.commands_compared = check.compared;
    v.commands_replanned = check.replanned;
    v.divergences.extend(check.divergences);
    v.incomplete.extend(check.incomplete);
    v.notes.extend(check.notes);
}
