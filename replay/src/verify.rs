//! `urs verify`: re-runs a recording's inputs (manifests and frames) through fresh inference,
//! consensus and arm-bridge code, in process, and compares every output with the recorded one.
//!
//! What is compared, and how strictly:
//! - features: every recorded vector against a fresh one from the same frame bytes, within
//!   `tolerance` (absolute, per value; default 1e-4); a recorded rejection must be rejected again;
//! - decisions: the encoded bytes, bit for bit, of `decide(manifest, fresh features)`;
//! - arm commands: the encoded bytes, bit for bit, in order, of the commands the arm-bridge plans
//!   and accepts for the fresh decision; no session may have been decided or executed twice.
//!
//! Nothing here reads a clock or depends on arrival order: views are processed in (object, view)
//! order, MVEC draws come from the manifest's seed, and the time fields of the outputs are copied
//! from inputs (capture time), never read.

use std::collections::BTreeMap;

use serde::Serialize;
use urs_arm_bridge::{ArmArgs, Joints};
use urs_inference_worker::{EmbedInput, Embedder};
use urs_protocol::{
    decode, encode, ArmCommand, Decision, Features, Frame, FrameRejected, Key, SessionError,
    SessionManifest, ViewRef,
};
use urs_recorder::Recording;

/// Options of a verification.
#[derive(Debug, Clone)]
pub struct VerifyOptions {
    /// Largest absolute difference allowed between a recorded and a fresh feature value.
    pub tolerance: f32,
    /// Frames per inference batch.
    pub batch: usize,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        Self {
            tolerance: 1e-4,
            batch: 8,
        }
    }
}

/// What verification found for one session.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SessionVerdict {
    /// Session id.
    pub session: String,
    /// Frames re-run.
    pub frames: usize,
    /// Largest feature difference seen.
    pub max_feature_diff: f32,
    /// Whether a decision was recorded and compared.
    pub decision_compared: bool,
    /// Arm commands compared.
    pub commands_compared: usize,
    /// Every divergence, readable.
    pub divergences: Vec<String>,
    /// Remarks that are not divergences (e.g. a session that failed in the recording).
    pub notes: Vec<String>,
}

/// The verification of one recording.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Verdict {
    /// File.
    pub path: String,
    /// Per session.
    pub sessions: Vec<SessionVerdict>,
}

impl Verdict {
    /// Whether everything matched.
    pub fn identical(&self) -> bool {
        self.sessions.iter().all(|s| s.divergences.is_empty())
    }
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

/// Errors that stop a verification before any comparison.
#[derive(Debug, thiserror::Error)]
pub enum VerifyError {
    /// The recording cannot be read.
    #[error(transparent)]
    Read(#[from] urs_recorder::RecorderError),
    /// The model on this machine is not the one the recording used.
    #[error("the recording's features come from model {recorded}, this machine has {local}: verification needs the same model")]
    ModelMismatch { recorded: String, local: String },
}

fn group(rec: &Recording) -> BTreeMap<String, Recorded> {
    let mut sessions: BTreeMap<String, Recorded> = BTreeMap::new();
    for m in rec.urs_messages() {
        let Ok(key) = Key::parse(&m.topic) else {
            continue;
        };
        match key {
            Key::Manifest { cell, session } => {
                if let Ok(man) = decode::<SessionManifest>(&m.data) {
                    let s = sessions.entry(session).or_default();
                    s.cell = cell;
                    s.manifest.get_or_insert(man);
                }
            }
            Key::Frame {
                session,
                object,
                view,
                ..
            } => {
                if let Ok(f) = decode::<Frame>(&m.data) {
                    // A re-dispatched frame is recorded once per dispatch, with the same bytes.
                    sessions
                        .entry(session)
                        .or_default()
                        .frames
                        .entry(ViewRef { object, view })
                        .or_insert(f);
                }
            }
            Key::Features {
                session,
                object,
                view,
                ..
            } => {
                if let Ok(f) = decode::<Features>(&m.data) {
                    sessions
                        .entry(session)
                        .or_default()
                        .features
                        .entry(ViewRef { object, view })
                        .or_insert(f);
                }
            }
            Key::FrameRejected {
                session,
                object,
                view,
                ..
            } => {
                if let Ok(r) = decode::<FrameRejected>(&m.data) {
                    sessions
                        .entry(session)
                        .or_default()
                        .rejected
                        .entry(ViewRef { object, view })
                        .or_insert(r);
                }
            }
            Key::Decision { session, .. } => {
                if let Ok(d) = decode::<Decision>(&m.data) {
                    sessions.entry(session).or_default().decisions.push(d);
                }
            }
            Key::SessionError { session, .. } => {
                if let Ok(e) = decode::<SessionError>(&m.data) {
                    sessions.entry(session).or_default().errors.push(e);
                }
            }
            Key::ArmCommand { .. } => {
                if let Ok(c) = decode::<ArmCommand>(&m.data) {
                    let s = sessions.entry(c.session.clone()).or_default();
                    s.first_command_ns.get_or_insert(m.log_time_ns);
                    s.commands.push(c);
                }
            }
            _ => {}
        }
    }
    sessions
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

/// The feature space (model id and recipe, see `urs_inference_worker::Recipe`) of the first
/// features in a recording, if it holds any.
pub fn recorded_feature_space(rec: &Recording) -> Option<String> {
    group(rec)
        .into_values()
        .find_map(|r| r.features.values().next().map(|f| f.model_id.clone()))
}

/// Verifies a recording with a loaded model (whose feature space must be the recording's).
pub fn verify(
    rec: &Recording,
    embedder: &mut Embedder,
    opts: &VerifyOptions,
) -> Result<Verdict, VerifyError> {
    let local_sha = embedder.model().spec.sha256.clone();
    let mut verdict = Verdict {
        path: rec.path.display().to_string(),
        sessions: Vec::new(),
    };
    // Each arm starts a session where its previous one ended: sessions are re-planned in the
    // order they reached the arm (the others after them, by id), from home for the first.
    let mut sessions: Vec<(String, Recorded)> = group(rec).into_iter().collect();
    sessions.sort_by_key(|(_, r)| r.first_command_ns.unwrap_or(u64::MAX));
    let mut arm_at: BTreeMap<String, Joints> = BTreeMap::new();
    for (sid, r) in sessions {
        let mut v = SessionVerdict {
            session: sid.clone(),
            ..SessionVerdict::default()
        };
        let Some(manifest) = &r.manifest else {
            v.notes
                .push("no manifest in the recording: nothing to replay".into());
            verdict.sessions.push(v);
            continue;
        };
        if let Some(f) = r.features.values().next() {
            if f.model_sha256 != local_sha || f.model_id != embedder.feature_space() {
                return Err(VerifyError::ModelMismatch {
                    recorded: format!("{} ({})", f.model_id, f.model_sha256),
                    local: format!("{} ({})", embedder.feature_space(), local_sha),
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
            for ((view, frame), result) in chunk.iter().zip(embedder.embed(&images)) {
                v.frames += 1;
                match (result, r.features.get(view), r.rejected.get(view)) {
                    (Ok(values), recorded, _) => {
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
                                session: sid.clone(),
                                object: view.object,
                                view: view.view,
                                model_id: embedder.feature_space(),
                                model_sha256: local_sha.clone(),
                                dim: values.len() as u32,
                                values,
                                worker: "verify".into(),
                                capture_ns: frame.capture_ns,
                                compute_us: 0,
                            },
                        );
                    }
                    (Err(e), Some(_), _) => v.divergences.push(format!(
                        "frame {}/{}: features in the recording, but the replay rejects it: {e}",
                        view.object, view.view
                    )),
                    (Err(_), None, _) => {}
                }
            }
        }

        // Fresh consensus.
        if r.decisions.len() > 1 {
            v.divergences.push(format!(
                "the session was decided {} times",
                r.decisions.len()
            ));
        }
        let Some(recorded) = r.decisions.first() else {
            for e in &r.errors {
                v.notes.push(format!(
                    "failed in the recording ({}: {:?}: {})",
                    e.stage, e.code, e.reason
                ));
            }
            if r.errors.is_empty() {
                v.notes.push("no decision in the recording".into());
            }
            verdict.sessions.push(v);
            continue;
        };
        // Consensus decided on the views whose features it had (rejected ones were left out).
        fresh.retain(|view, _| r.features.contains_key(view));
        let decision = match urs_consensus::decide(manifest, &fresh) {
            Ok(d) => d,
            Err(e) => {
                v.divergences.push(format!("the replay cannot decide: {e}"));
                verdict.sessions.push(v);
                continue;
            }
        };
        v.decision_compared = true;
        let same = matches!((encode(recorded), encode(&decision)), (Ok(a), Ok(b)) if a == b);
        if !same {
            for d in diff_decisions(recorded, &decision) {
                v.divergences.push(format!("decision: {d}"));
            }
        }

        // Fresh arm-bridge planning, on the replayed decision.
        let arm_id = r
            .commands
            .first()
            .map_or("arm0".to_string(), |c| c.arm.clone());
        let args: ArmArgs = match urs_bus::parse_args(&["--cell", &r.cell, "--arm", &arm_id]) {
            Ok(a) => a,
            Err(e) => {
                v.divergences.push(format!("arm options: {e}"));
                verdict.sessions.push(v);
                continue;
            }
        };
        let planner = match args.planner() {
            Ok(p) => p,
            Err(e) => {
                v.divergences.push(format!("arm options: {e}"));
                verdict.sessions.push(v);
                continue;
            }
        };
        let start = *arm_at.get(&arm_id).unwrap_or(&planner.home());
        let planned = args
            .bin_poses(decision.bins)
            .map_err(|e| e.to_string())
            .and_then(|bins| {
                urs_arm_bridge::expected_commands(
                    &planner, &decision, manifest, &arm_id, &bins, start,
                )
            });
        let planned: Vec<ArmCommand> = match planned {
            Ok((cmds, end)) => {
                arm_at.insert(arm_id.clone(), end);
                cmds
            }
            Err(e) => {
                if !r.commands.is_empty() {
                    v.divergences.push(format!(
                        "the replay refuses the decision the arm executed: {e}"
                    ));
                }
                Vec::new()
            }
        };
        if planned.len() != r.commands.len() {
            v.divergences.push(format!(
                "arm: recorded {} commands, replayed {}",
                r.commands.len(),
                planned.len()
            ));
        }
        for (a, b) in r.commands.iter().zip(&planned) {
            v.commands_compared += 1;
            let same = matches!((encode(a), encode(b)), (Ok(x), Ok(y)) if x == y);
            if !same {
                v.divergences.push(format!(
                    "arm command {}: recorded object {} -> bin {} at {:?}, replayed object {} -> bin {} at {:?}",
                    a.seq, a.object, a.bin, a.place, b.object, b.bin, b.place
                ));
            }
        }
        verdict.sessions.push(v);
    }
    Ok(verdict)
}

/// Prints a verdict for a person.
pub fn print(v: &Verdict) {
    for s in &v.sessions {
        let status = if s.divergences.is_empty() {
            "identical"
        } else {
            "DIVERGED"
        };
        println!(
            "{}: session {}: {status} ({} frames re-run, max feature diff {:e}, decision {}, {} arm commands compared)",
            v.path,
            s.session,
            s.frames,
            s.max_feature_diff,
            if s.decision_compared { "compared" } else { "not recorded" },
            s.commands_compared
        );
        for n in &s.notes {
            println!("  note: {n}");
        }
        for d in &s.divergences {
            println!("  - {d}");
        }
    }
}
