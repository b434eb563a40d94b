//! The first of verification's two passes over a recording: what it must know before it
//! streams the messages (the node configurations, the feature space, and where each session
//! begins and ends), gathered in one streaming read ([`Scanned::file`]) whose memory holds a few
//! numbers per session, never a message.
//!
//! With it the second pass ([`crate::verify()`]) holds a session's messages only from its first
//! to its last one and checks it there, so that verifying a shift takes the memory of its
//! largest session (plus the embedder), not of the file.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use urs_protocol::{decode_keyed, Inbound, Key, NodeConfig, ViewRef};
use urs_recording::{MessageReader, RecordedMessage, Recording, RecordingError};

/// Where a session lies in its file: the index (in file order, counting every message, the
/// viewable copies too) of its first and last message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Span {
    /// Index of the session's first message.
    pub first: u64,
    /// Index of its last message: past it, nothing in the file concerns the session.
    pub last: u64,
}

/// What verification needs to know of one recording before it streams it.
#[derive(Debug, Clone, Default)]
pub struct Scanned {
    /// The file (empty for a recording in memory that was not read from one).
    pub path: PathBuf,
    /// Size of the file.
    pub size_bytes: u64,
    /// Metadata records by name (a later record replaces an earlier one of the same name).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Messages in the file (every channel).
    pub message_count: u64,
    /// Earliest log time of a message, ns.
    pub min_log_ns: Option<u64>,
    /// Latest log time of a message, ns.
    pub max_log_ns: Option<u64>,
    /// The node configurations, in file order, with their log times.
    pub(crate) configs: Vec<(u64, NodeConfig)>,
    /// Per session that verification reports on: the model id of its features at its lowest
    /// (object, view), first recorded there.
    pub(crate) first_features: BTreeMap<String, (ViewRef, String)>,
    /// Per session that verification reports on (one with a manifest, frame, features,
    /// rejection, decision, error or arm command): where its messages lie, arm statuses
    /// naming it included.
    pub(crate) sessions: BTreeMap<String, Span>,
}

impl Scanned {
    /// Reads a recording file once, streaming (one chunk in memory at a time); a damaged file
    /// is an error, as for [`Recording::open`].
    pub fn file(path: &Path) -> Result<Self, RecordingError> {
        let mut reader = MessageReader::open(path)?;
        let mut scan = Scanner::default();
        for m in reader.by_ref() {
            scan.add(&m?);
        }
        Ok(scan.finish(
            path.to_path_buf(),
            reader.size_bytes(),
            reader.take_metadata(),
        ))
    }

    /// The same of a recording in memory.
    pub fn of(rec: &Recording) -> Self {
        let mut scan = Scanner::default();
        for m in &rec.messages {
            scan.add(m);
        }
        scan.finish(rec.path.clone(), rec.size_bytes, rec.metadata.clone())
    }

    /// The sessions verification reports on, with where their messages lie.
    pub fn sessions(&self) -> &BTreeMap<String, Span> {
        &self.sessions
    }

    /// The feature space (model id and recipe) of the features of the first session, by id,
    /// that holds any (its lowest object and view).
    pub fn feature_space(&self) -> Option<String> {
        self.first_features.values().next().map(|(_, m)| m.clone())
    }
}

#[derive(Default)]
struct Scanner {
    count: u64,
    min_log_ns: Option<u64>,
    max_log_ns: Option<u64>,
    configs: Vec<(u64, NodeConfig)>,
    first_features: BTreeMap<String, (ViewRef, String)>,
    /// Sessions with a message verification reports on.
    sessions: BTreeMap<String, Span>,
    /// Arm statuses of sessions not (yet) among `sessions`: where they lie, in case the
    /// session's other messages come later.
    statuses: BTreeMap<String, Span>,
}

fn extend(spans: &mut BTreeMap<String, Span>, session: &str, at: u64) {
    match spans.get_mut(session) {
        Some(s) => s.last = at,
        None => {
            spans.insert(
                session.to_string(),
                Span {
                    first: at,
                    last: at,
                },
            );
        }
    }
}

impl Scanner {
    fn add(&mut self, m: &RecordedMessage) {
        let at = self.count;
        self.count += 1;
        self.min_log_ns = Some(
            self.min_log_ns
                .map_or(m.log_time_ns, |t| t.min(m.log_time_ns)),
        );
        self.max_log_ns = Some(
            self.max_log_ns
                .map_or(m.log_time_ns, |t| t.max(m.log_time_ns)),
        );
        if !m.is_urs() {
            return;
        }
        // The session a message belongs to, as verification groups them: by its key for the
        // session's own keys (a frame's body is not decoded here: a session counted for a frame
        // verification then refuses only ends later than it could), by its body for the arm's.
        let key_session = match Key::parse(&m.topic) {
            Ok(
                Key::Manifest { session, .. }
                | Key::Frame { session, .. }
                | Key::FrameRejected { session, .. }
                | Key::Decision { session, .. }
                | Key::SessionError { session, .. },
            ) => Some(session),
            Ok(Key::Features { .. } | Key::ArmCommand { .. } | Key::ArmStatus { .. })
            | Ok(Key::NodeConfig { .. }) => None,
            _ => return,
        };
        if let Some(session) = key_session {
            self.open(&session, at);
            return;
        }
        let Ok((key, message)) = decode_keyed(&m.topic, &m.data) else {
            return;
        };
        match (key, message) {
            (Key::Features { session, .. }, Inbound::Features(f)) => {
                let view = ViewRef {
                    object: f.object,
                    view: f.view,
                };
                match self.first_features.get_mut(&session) {
                    Some((v, model)) if view < *v => {
                        *v = view;
                        *model = f.model_id;
                    }
                    Some(_) => {}
                    None => {
                        self.first_features
                            .insert(session.clone(), (view, f.model_id));
                    }
                }
                self.open(&session, at);
            }
            (Key::ArmCommand { .. }, Inbound::ArmCommand(c)) => self.open(&c.session, at),
            (Key::ArmStatus { .. }, Inbound::ArmStatus(s)) => {
                if self.sessions.contains_key(&s.session) {
                    extend(&mut self.sessions, &s.session, at);
                } else {
                    extend(&mut self.statuses, &s.session, at);
                }
            }
            (_, Inbound::NodeConfig(c)) => self.configs.push((m.log_time_ns, c)),
            _ => {}
        }
    }

    /// A message of a session verification reports on: it begins at its first arm status, if
    /// one came before.
    fn open(&mut self, session: &str, at: u64) {
        if !self.sessions.contains_key(session) {
            if let Some(earlier) = self.statuses.remove(session) {
                self.sessions.insert(session.to_string(), earlier);
            }
        }
        extend(&mut self.sessions, session, at);
    }

    fn finish(
        self,
        path: PathBuf,
        size_bytes: u64,
        metadata: BTreeMap<String, BTreeMap<String, String>>,
    ) -> Scanned {
        Scanned {
            path,
            size_bytes,
            metadata,
            message_count: self.count,
            min_log_ns: self.min_log_ns,
            max_log_ns: self.max_log_ns,
            configs: self.configs,
            first_features: self.first_features,
            sessions: self.sessions,
        }
    }
}

/// Messages as a recording yields them: borrowed from one in memory, or read from a file.
pub type Messages<'a> =
    Box<dyn Iterator<Item = Result<Cow<'a, RecordedMessage>, RecordingError>> + 'a>;

/// A recording verification can read: a [`Recording`] in memory, or a file already
/// [`Scanned`] (streamed again to verify, so that memory does not grow with its size).
pub trait Source {
    /// The file.
    fn path(&self) -> &Path;
    /// What the first pass found.
    fn scan(&self) -> Cow<'_, Scanned>;
    /// The messages, in file order.
    fn messages(&self) -> Result<Messages<'_>, RecordingError>;
}

impl Source for Recording {
    fn path(&self) -> &Path {
        &self.path
    }

    fn scan(&self) -> Cow<'_, Scanned> {
        Cow::Owned(Scanned::of(self))
    }

    fn messages(&self) -> Result<Messages<'_>, RecordingError> {
        Ok(Box::new(self.messages.iter().map(|m| Ok(Cow::Borrowed(m)))))
    }
}

impl Source for Scanned {
    fn path(&self) -> &Path {
        &self.path
    }

    fn scan(&self) -> Cow<'_, Scanned> {
        Cow::Borrowed(self)
    }

    fn messages(&self) -> Result<Messages<'_>, RecordingError> {
        let reader = MessageReader::open(&self.path)?;
        Ok(Box::new(reader.map(|m| m.map(Cow::Owned))))
    }
}
