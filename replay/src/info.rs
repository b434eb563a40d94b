//! `urs info`: what a recording holds.

use std::collections::BTreeMap;

use serde::Serialize;
use urs_protocol::{Inbound, Key};
use urs_recording::Recording;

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
    /// Channels.
    pub channels: usize,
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
        Ok(Key::Features { cell, .. }) => format!("urs/{cell}/session/*/features/*/*"),
        Ok(Key::FrameRejected { cell, .. }) => format!("urs/{cell}/session/*/rejected/*/*"),
        Ok(Key::Manifest { cell, .. }) => format!("urs/{cell}/session/*/manifest"),
        Ok(Key::Decision { cell, .. }) => format!("urs/{cell}/session/*/decision"),
        Ok(Key::SessionError { cell, .. }) => format!("urs/{cell}/session/*/error"),
        Ok(Key::NodeConfig { cell, .. }) => format!("urs/{cell}/config/*/*"),
        _ => topic.to_string(),
    }
}

/// Summarises a recording.
pub fn info(rec: &Recording) -> Info {
    let first = rec
        .messages
        .iter()
        .map(|m| m.log_time_ns)
        .min()
        .unwrap_or(0);
    let last = rec
        .messages
        .iter()
        .map(|m| m.log_time_ns)
        .max()
        .unwrap_or(0);
    let duration_s = (last.saturating_sub(first)) as f64 / 1e9;
    let mut groups: BTreeMap<
        (String, String, String),
        (ChannelGroup, std::collections::BTreeSet<String>),
    > = BTreeMap::new();
    let mut sessions: BTreeMap<String, SessionInfo> = BTreeMap::new();
    let mut configs: Vec<NodeInfo> = Vec::new();
    for m in &rec.messages {
        let schema = m.schema.clone().unwrap_or_default();
        let entry = groups
            .entry((pattern_of(&m.topic), schema.clone(), m.encoding.clone()))
            .or_insert_with(|| {
                (
                    ChannelGroup {
                        pattern: pattern_of(&m.topic),
                        schema: schema.clone(),
                        encoding: m.encoding.clone(),
                        ..ChannelGroup::default()
                    },
                    Default::default(),
                )
            });
        entry.0.messages += 1;
        entry.0.bytes += m.data.len() as u64;
        entry.1.insert(m.topic.clone());
        // Raw channels only (the viewable copies repeat them), each through `decode_keyed`.
        if !m.is_urs() {
            continue;
        }
        let Ok((_, message)) = m.decode() else {
            continue;
        };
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
                    _ => {}
                }
            }
            Inbound::SessionError(e) => {
                let s = sessions.entry(e.session.clone()).or_default();
                s.session = e.session.clone();
                s.errors
                    .push(format!("{}: {:?}: {}", e.stage, e.code, e.reason));
            }
            Inbound::NodeConfig(c) => configs.push(NodeInfo {
                cell: c.cell,
                role: c.role,
                id: c.id,
                version: c.version,
                config_json: c.config_json,
            }),
            _ => {}
        }
    }
    let channels = groups.values().map(|(_, t)| t.len()).sum();
    Info {
        path: rec.path.display().to_string(),
        size_bytes: rec.size_bytes,
        duration_s,
        messages: rec.messages.len(),
        channels,
        groups: groups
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
        metadata: rec.metadata.clone(),
        sessions: sessions.into_values().collect(),
        configs,
    }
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
            "session {} (cell {}): {} objects, {} views, {} bins; {}; picks done {}, rejected {}",
            s.session,
            s.cell,
            s.objects,
            s.views,
            s.bins,
            s.method
                .as_deref()
                .map_or("not decided".to_string(), |m| format!("decided by {m}")),
            s.picks_done,
            s.picks_rejected
        );
        if !s.bins_by_object.is_empty() {
            let bins: Vec<String> = s.bins_by_object.iter().map(u32::to_string).collect();
            println!("  bins by object: {}", bins.join(" "));
        }
        for e in &s.errors {
            println!("  error: {e}");
        }
    }
}
