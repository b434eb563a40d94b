//! What `urs verify` found: per session and per recording, its [`Outcome`], and how it prints.

use serde::Serialize;

use crate::configs::ConfigUsed;

/// The embedding a verification ran.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct EmbeddingUsed {
    /// Feature space: model id and recipe (`efficientnet_lite0+flip+sqrt+l2`).
    pub feature_space: String,
    /// sha256 of the ONNX file.
    pub model_sha256: String,
    /// Where the embedder's configuration came from.
    pub config: ConfigUsed,
}

/// What verification found for one session.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SessionVerdict {
    /// Session id.
    pub session: String,
    /// Frames re-run.
    pub frames: usize,
    /// Of those, frames whose bytes were embedded earlier in the same verification: their
    /// recorded features were compared with those fresh ones (see `urs_replay::cache`).
    pub frames_cached: usize,
    /// Largest feature difference seen.
    pub max_feature_diff: f32,
    /// Whether a decision was recorded and compared.
    pub decision_compared: bool,
    /// Arm commands compared, each with the plan from the joints it started at.
    pub commands_compared: usize,
    /// Of those, the commands sent again after an interruption the recording shows (a failed or
    /// emergency_stop status, a restarted arm-bridge), re-planned from where the arm halted.
    pub commands_replanned: usize,
    /// The arm the session was re-planned for, and with which configuration.
    pub arm: Option<(String, ConfigUsed)>,
    /// Every divergence, readable.
    pub divergences: Vec<String>,
    /// What the recording lacks of the session (messages published while the router or the
    /// recorder was down, or before the file began): readable; what is there is still compared.
    pub incomplete: Vec<String>,
    /// Remarks that are not divergences (e.g. a session that failed in the recording).
    pub notes: Vec<String>,
}

/// The verification of one recording.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Verdict {
    /// File.
    pub path: String,
    /// The embedding the features were re-made with.
    pub embedding: EmbeddingUsed,
    /// Per session.
    pub sessions: Vec<SessionVerdict>,
    /// The bin memory's versions: how many were re-computed and matched, and what differs.
    pub memory: crate::memory::MemoryReport,
}

/// The outcome of a session, or of a whole verification (the worst of its sessions).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Everything recorded matched, and the recording holds the session whole.
    Identical,
    /// Everything recorded matched, but the recording lacks part of the session.
    Incomplete,
    /// Something recorded differs from the replay.
    Diverged,
}

impl Outcome {
    /// `identical`, `INCOMPLETE`, `DIVERGED`.
    pub fn label(self) -> &'static str {
        match self {
            Self::Identical => "identical",
            Self::Incomplete => "INCOMPLETE",
            Self::Diverged => "DIVERGED",
        }
    }
}

impl SessionVerdict {
    /// Diverged when anything differs, else incomplete when anything is missing.
    pub fn outcome(&self) -> Outcome {
        if !self.divergences.is_empty() {
            Outcome::Diverged
        } else if !self.incomplete.is_empty() {
            Outcome::Incomplete
        } else {
            Outcome::Identical
        }
    }
}

impl Verdict {
    /// The worst outcome of the sessions (identical for a recording without any).
    pub fn outcome(&self) -> Outcome {
        let memory = if self.memory.divergences.is_empty() {
            Outcome::Identical
        } else {
            Outcome::Diverged
        };
        self.sessions
            .iter()
            .map(SessionVerdict::outcome)
            .max()
            .unwrap_or(Outcome::Identical)
            .max(memory)
    }

    /// Whether everything matched and every session is whole.
    pub fn identical(&self) -> bool {
        self.outcome() == Outcome::Identical
    }

    /// Whether anything recorded differs from the replay.
    pub fn diverged(&self) -> bool {
        self.outcome() == Outcome::Diverged
    }

    /// The verdict as JSON (what `urs verify --json` prints): its fields, with the `outcome`
    /// (`identical`, `incomplete`, `diverged`) of the whole and of each session.
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).unwrap_or_default();
        v["outcome"] = serde_json::to_value(self.outcome()).unwrap_or_default();
        v["commands_replanned"] = self.commands_replanned().into();
        if let Some(sessions) = v["sessions"].as_array_mut() {
            for (j, s) in sessions.iter_mut().zip(&self.sessions) {
                j["outcome"] = serde_json::to_value(s.outcome()).unwrap_or_default();
            }
        }
        v
    }

    /// Commands re-planned after an interruption, in every session.
    pub fn commands_replanned(&self) -> usize {
        self.sessions.iter().map(|s| s.commands_replanned).sum()
    }
}

/// Prints a verdict for a person.
pub fn print(v: &Verdict) {
    println!(
        "{}: features re-made in {}, configuration {}",
        v.path,
        v.embedding.feature_space,
        v.embedding.config.describe()
    );
    for s in &v.sessions {
        let replanned = if s.commands_replanned > 0 {
            format!(
                ", {} re-planned after an interruption",
                s.commands_replanned
            )
        } else {
            String::new()
        };
        let cached = if s.frames_cached > 0 {
            format!(", {} of them embedded earlier", s.frames_cached)
        } else {
            String::new()
        };
        println!(
            "{}: session {}: {} ({} frames re-run{cached}, max feature diff {:e}, decision {}, {} arm commands compared{replanned})",
            v.path,
            s.session,
            s.outcome().label(),
            s.frames,
            s.max_feature_diff,
            if s.decision_compared { "compared" } else { "not compared" },
            s.commands_compared
        );
        if let Some((arm, used)) = &s.arm {
            println!("  arm {arm}: configuration {}", used.describe());
        }
        for n in &s.notes {
            println!("  note: {n}");
        }
        for m in &s.incomplete {
            println!("  missing: {m}");
        }
        for d in &s.divergences {
            println!("  - {d}");
        }
    }
    if v.memory.versions > 0 {
        println!(
            "{}: bin memory: {} versions recorded, {} re-computed and identical",
            v.path, v.memory.versions, v.memory.chain_checked
        );
        if let Some(n) = &v.memory.chain_note {
            println!("  note: {n}");
        }
        for d in &v.memory.divergences {
            println!("  - {d}");
        }
    }
    let count = |o: Outcome| v.sessions.iter().filter(|s| s.outcome() == o).count();
    println!(
        "{}: {} sessions: {} identical, {} incomplete, {} diverged; {} arm commands re-planned after an interruption",
        v.path,
        v.sessions.len(),
        count(Outcome::Identical),
        count(Outcome::Incomplete),
        count(Outcome::Diverged),
        v.commands_replanned()
    );
}
