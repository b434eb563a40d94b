//! `urs info`: what a recording holds.

use std::collections::BTreeMap;

use std::collections::BTreeSet;
use std::path::Path;

use serde::Serialize;
use urs_protocol::{Inbound, Key};
use urs_recording::{Dropped, RecordedMessage, Recording, RecordingError};

/// One group of channels (all frames, all features, ...) or one viewable channel.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ChannelGroup {
    /// Key pattern (`urs/<cell>/session/*/frame/*/*/*`) or topic.
    pub pattern: String,
    /// Schema name.
    pub schema: String,
    /// Message encoding.
    pub encoding: String,
    /// Channels in the group.
    pub channels: usize,
    /// Messages.
    pub messages: u64,
    /// Payload bytes.
    pub bytes: u64,
    /// Messages per second over the recording's duration.
    pub rate_hz: f64,
}

/// A session found in a recording.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SessionInfo {
    /// Session id.
    pub session: String,
    /// Cell.
    pub cell: String,
    /// Objects, views, bins.
    pub objects: usize,
    /// Frames the manifest announces.
    pub views: usize,
    /// Bins.
    pub bins: u32,
    /// Decision method, if decided.
    pub method: Option<String>,
    /// Bin of each object, if decided.
    pub bins_by_object: Vec<u32>,
    /// Picks the arm reported done.
    pub picks_done: usize,
    /// Commands the arm refused.
    pub picks_rejected: usize,
    /// Session errors.
    pub errors: Vec<String>,
    /// Whether the arm reported the session complete.
    pub completed: bool,
    /// How the session ends in the recording: `executed`, `failed`, `decided, not executed`,
    /// `not decided`.
    pub end: String,
}

impl SessionInfo {
    fn end(&self) -> &'static str {
        if !self.errors.is_empty() {
            "failed"
        } else if self.completed {
            "executed"
        } else if self.method.is_some() {
            "decided, not executed"
        } else {
            "not decided"
        }
    }
}

/// The whole `urs info` report.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Info {
    /// File.
    pub path: String,
    /// File size.
    pub size_bytes: u64,
    /// First to last log time, seconds.
    pub duration_s: f64,
    /// Messages.
    pub messages: usize,
    /// MCAP channels.
    pub channels: usize,
    /// Messages the recorder dropped while writing the file, by reason (`urs.dropped`).
    pub dropped: Dropped,
    /// Sessions that never reached an end (executed or failed): `<session>: <what it reached>`.
    pub unfinished: Vec<String>,
    /// Channel groups.
    pub groups: Vec<ChannelGroup>,
    /// Metadata records.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Sessions.
    pub sessions: Vec<SessionInfo>,
    /// The configurations the nodes published, in recording order (none in recordings made
    /// before nodes published them).
    pub configs: Vec<NodeInfo>,
}

/// A node's recorded configuration.
#[derive(Debug, Clone, Default, Serialize)]
pub struct NodeInfo {
    /// Cell.
    pub cell: String,
    /// Role (`arm-bridge`, `inference-worker`, ...).
    pub role: String,
    /// Node id.
    pub id: String,
    /// urs version it ran.
    pub version: String,
    /// Its configuration, JSON.
    pub config_json: String,
}

/// The key pattern a topic belongs to: numbers and ids of the varying segments replaced by `*`.
fn pattern_of(topic: &str) -> String {
    match Key::parse(topic) {
        Ok(Key::Frame { cell, .. }) => format!("urs/{cell}/session/*/frame/*/*/*"),
        // Keys of recordings made before they named the worker have one segment less.
        Ok(Key::Features {
            cell, worker: None, ..
        }) => format!("urs/{cell}/session/*/features/*/*"),
        Ok(Key::Features { cell, .. }) => format!("urs/{cell}/session/*/features/*/*/*"),
        Ok(Key::FrameRejected {
            cell, worker: None, ..
        }) => format!("urs/{cell}/session/*/rejected/*/*"),
        Ok(Key::FrameRejected { cell, .. }) => format!("urs/{cell}/session/*/rejected/*/*/*"),
        Ok(Key::Accepted { cell, .. }) => format!("urs/{cell}/session/*/accepted/*/*"),
        Ok(Key::Manifest { cell, .. }) => format!("urs/{cell}/session/*/manifest"),
        Ok(Key::Decision { cell, .. }) => format!("urs/{cell}/session/*/decision"),
        Ok(Key::SessionError { cell, .. }) => format!("urs/{cell}/session/*/error"),
        Ok(Key::NodeConfig { cell, .. }) => format!("urs/{cell}/config/*/*"),
        _ => topic.to_string(),
    }
}

/// Builds an [`Info`] message by message (bounded memory: per group and per session, never per
/// message).
#[derive(Default)]
pub struct InfoBuilder {
    first: Option<u64>,
    last: u64,
    messages: usize,
    groups: BTreeMap<(String, String, String), (ChannelGroup, BTreeSet<String>)>,
    sessions: BTreeMap<String, SessionInfo>,
    configs: Vec<NodeInfo>,
}

impl InfoBuilder {
    /// Adds one message.
    pub fn add(&mut self, m: &RecordedMessage) {
        self.messages += 1;
        self.first = Some(self.first.map_or(m.log_time_ns, |f| f.min(m.log_time_ns)));
        self.last = self.last.max(m.log_time_ns);
        let schema = m.schema.clone().unwrap_or_default();
        let pattern = pattern_of(&m.topic);
        let entry = self
            .groups
            .entry((pattern.clone(), schema.clone(), m.encoding.clone()))
            .or_insert_with(|| {
                (
                    ChannelGroup {
                        pattern,
                        schema,
                        encoding: m.encoding.clone(),
                        ..ChannelGroup::default()
                    },
                    Default::default(),
                )
            });
        entry.0.messages += 1;
        entry.0.bytes += m.data.len() as u64;
        if !entry.1.contains(&m.channel) {
            entry.1.insert(m.channel.clone());
        }
        // urs messages only (the viewable copies repeat them), each through `decode_keyed`.
        if !m.is_urs() {
            return;
        }
        let Ok((_, message)) = m.decode() else {
            return;
        };
        let sessions = &mut self.sessions;
        match message {
            Inbound::Manifest(man) => {
                let s = sessions.entry(man.session.clone()).or_default();
                s.session = man.session.clone();
                s.cell = man.cell.clone();
                s.objects = man.objects.len();
                s.views = man.frame_count();
                s.bins = man.bins;
            }
            Inbound::Decision(d) => {
                let s = sessions.entry(d.session.clone()).or_default();
                s.session = d.session.clone();
                s.method = Some(d.method.to_string());
                s.bins_by_object = d.assignments.iter().map(|a| a.bin).collect();
            }
            Inbound::ArmStatus(a) => {
                let s = sessions.entry(a.session.clone()).or_default();
                s.session = a.session.clone();
                match a.state {
                    urs_protocol::ArmState::Done => s.picks_done += 1,
                    urs_protocol::ArmState::Rejected => s.picks_rejected += 1,
                    urs_protocol::ArmState::SessionComplete => s.completed = true,
                    _ => {}
                }
            }
            Inbound::SessionError(e) => {
                let s = sessions.entry(e.session.clone()).or_default();
                s.session = e.session.clone();
                s.errors
                    .push(format!("{}: {:?}: {}", e.stage, e.code, e.reason));
            }
            Inbound::NodeConfig(c) => self.configs.push(NodeInfo {
                cell: c.cell,
                role: c.role,
                id: c.id,
                version: c.version,
                config_json: c.config_json,
            }),
            _ => {}
        }
    }

    /// The report, with the file's path, size and metadata records.
    pub fn finish(
        self,
        path: &Path,
        size_bytes: u64,
        metadata: BTreeMap<String, BTreeMap<String, String>>,
    ) -> Info {
        let first = self.first.unwrap_or(0);
        let duration_s = (self.last.saturating_sub(first)) as f64 / 1e9;
        let channels = self
            .groups
            .values()
            .flat_map(|(_, t)| t.iter())
            .collect::<BTreeSet<_>>()
            .len();
        let dropped = metadata
            .get(Dropped::RECORD)
            .map(Dropped::from_metadata)
            .unwrap_or_default();
        let sessions: Vec<SessionInfo> = self
            .sessions
            .into_values()
            .map(|mut s| {
                s.end = s.end().to_string();
                s
            })
            .collect();
        let unfinished = sessions
            .iter()
            .filter(|s| s.end != "executed" && s.end != "failed")
            .map(|s| format!("{}: {}", s.session, s.end))
            .collect();
        Info {
            path: path.display().to_string(),
            size_bytes,
            duration_s,
            messages: self.messages,
            channels,
            dropped,
            unfinished,
            groups: self
                .groups
                .into_values()
                .map(|(mut g, topics)| {
                    g.channels = topics.len();
                    g.rate_hz = if duration_s > 0.0 {
                        g.messages as f64 / duration_s
                    } else {
                        0.0
                    };
                    g
                })
                .collect(),
            metadata,
            sessions,
            configs: self.configs,
        }
    }
}

/// Summarises a recording in memory.
pub fn info(rec: &Recording) -> Info {
    let mut b = InfoBuilder::default();
    for m in &rec.messages {
        b.add(m);
    }
    b.finish(&rec.path, rec.size_bytes, rec.metadata.clone())
}

/// Summarises a recording file, streaming it (memory holds one chunk, the groups and the
/// sessions, whatever the file's size).
pub fn info_file(path: &Path) -> Result<Info, RecordingError> {
    let mut reader = Recording::stream(path)?;
    let mut b = InfoBuilder::default();
    for m in reader.by_ref() {
        b.add(&m?);
    }
    let size = reader.size_bytes();
    Ok(b.finish(path, size, reader.take_metadata()))
}

/// Prints the report for a person.
pub fn print(info: &Info) {
    println!(
        "file:     {} ({:.1} MB)",
        info.path,
        info.size_bytes as f64 / 1e6
    );
    println!(
        "duration: {:.3} s, {} messages on {} channels",
        info.duration_s, info.messages, info.channels
    );
    let d = &info.dropped;
    println!(
        "dropped:  {} messages (queue full {}, oversized {}, write error {})",
        d.total(),
        d.queue_full,
        d.oversized,
        d.write_error
    );
    for (name, meta) in &info.metadata {
        let fields: Vec<String> = meta.iter().map(|(k, v)| format!("{k}={v}")).collect();
        println!("metadata {name}: {}", fields.join(", "));
    }
    println!();
    println!(
        "{:<48} {:<26} {:>5} {:>6} {:>10} {:>9}",
        "channels", "schema", "count", "msgs", "bytes", "rate/s"
    );
    for g in &info.groups {
        println!(
            "{:<48} {:<26} {:>5} {:>6} {:>10} {:>9.1}",
            g.pattern, g.schema, g.channels, g.messages, g.bytes, g.rate_hz
        );
    }
    for c in &info.configs {
        println!(
            "config {}/{} (cell {}, urs {}): {}",
            c.role, c.id, c.cell, c.version, c.config_json
        );
    }
    println!();
    for s in &info.sessions {
        println!(
            "session {} (cell {}): {} objects, {} views, {} bins; {}; picks done {}, rejected {}; {}",
            s.session,
            s.cell,
            s.objects,
            s.views,
            s.bins,
            s.method
                .as_deref()
                .map_or("not decided".to_string(), |m| format!("decided by {m}")),
            s.picks_done,
            s.picks_rejected,
            s.end
        );
        if !s.bins_by_object.is_empty() {
            let bins: Vec<String> = s.bins_by_object.iter().map(u32::to_string).collect();
            println!("  bins by object: {}", bins.join(" "));
        }
        for e in &s.errors {
            println!("  error: {e}");
        }
    }
    if !info.unfinished.is_empty() {
        println!();
        println!("sessions that never reached an end (executed or failed):");
        for u in &info.unfinished {
            println!("  {u}");
        }
    }
}
