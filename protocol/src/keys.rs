//! Key expressions: the one place that builds and parses them.
//!
//! ```text
//! urs/<cell>/session/<session>/manifest                        SessionManifest  camera-edge -> all
//! urs/<cell>/session/<session>/frame/<worker>/<object>/<view>  Frame            camera-edge -> that worker
//! urs/<cell>/session/<session>/features/<worker>/<object>/<view> Features       worker -> consensus, camera-edge (ack)
//! urs/<cell>/session/<session>/rejected/<worker>/<object>/<view> FrameRejected  worker -> consensus, camera-edge (ack)
//! urs/<cell>/session/<session>/accepted/<object>/<view>        ViewAccepted     camera-edge -> consensus
//! urs/<cell>/session/<session>/decision                        Decision         consensus -> arm-bridge
//! urs/<cell>/session/<session>/error                           SessionError     any node -> all
//! urs/<cell>/arm/<arm>/command                                 ArmCommand       arm-bridge -> all (audit)
//! urs/<cell>/arm/<arm>/status                                  ArmStatus        arm-bridge -> all
//! urs/<cell>/arm/<arm>/estop                                   EStop            operator, safety PLC -> arm-bridge
//! urs/<cell>/arm/<arm>/view                                    queryable of the arm-bridge: ViewRequest -> ViewReply
//! urs/<cell>/worker/<worker>/<capacity>                        liveliness token of an inference worker
//! urs/<cell>/node/<role>/<id>                                  liveliness token of any node, declared once it listens
//! ```
//!
//! Frames carry the worker they are assigned to in their key: Zenoh has no work queue, so the
//! camera-edge dispatches each frame to one live worker and re-dispatches it when that worker dies.
//! Features and rejections carry the worker that made them, so that a router's ACL can bind the
//! key to the worker's certificate; camera-edge, which knows whom it sent each frame, names the
//! one answer it took for each view on `.../accepted/<object>/<view>`, and consensus uses no other.
//! Recordings made before keys named the worker hold `.../features/<object>/<view>` and
//! `.../rejected/<object>/<view>`: [`Key::parse`] still reads those (`worker: None`) for
//! `urs verify` and `urs info`; no node subscribes to them.

use std::fmt;

use crate::{limits::MAX_ID_LEN, MessageKind};

/// First segment of every urs key.
pub const ROOT: &str = "urs";

/// A key expression that could not be parsed or built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    /// An identifier is empty, too long or holds a character outside `[A-Za-z0-9_.-]`.
    #[error("invalid {what} {value:?}: use 1 to {MAX_ID_LEN} characters of A-Z a-z 0-9 _ . -")]
    BadId { what: &'static str, value: String },
    /// A numeric segment is not a number.
    #[error("invalid {what} {value:?}: not a number")]
    BadNumber { what: &'static str, value: String },
    /// The key does not follow any urs layout.
    #[error("{0:?} is not a urs key")]
    Unknown(String),
}

/// Checks an identifier that becomes a key segment (cell, session, worker, arm, model).
pub fn validate_id(what: &'static str, value: &str) -> Result<(), KeyError> {
    let ok = !value.is_empty()
        && value.len() <= MAX_ID_LEN
        && value
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
        && value != "."
        && value != "..";
    if ok {
        Ok(())
    } else {
        Err(KeyError::BadId {
            what,
            value: value.to_string(),
        })
    }
}

/// A parsed concrete urs key.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Key {
    /// The manifest of a session.
    Manifest { cell: String, session: String },
    /// One view of one object, assigned to a worker.
    Frame {
        cell: String,
        session: String,
        worker: String,
        object: u32,
        view: u32,
    },
    /// The feature vector of one view.
    Features {
        cell: String,
        session: String,
        /// The worker that answered (`None`: a key of a recording made before keys named it).
        worker: Option<String>,
        object: u32,
        view: u32,
    },
    /// A frame a worker could not use (corrupt image, ...).
    FrameRejected {
        cell: String,
        session: String,
        /// The worker that answered (`None`: a key of a recording made before keys named it).
        worker: Option<String>,
        object: u32,
        view: u32,
    },
    /// The answer camera-edge took for one view (the worker it sent the frame to).
    Accepted {
        cell: String,
        session: String,
        object: u32,
        view: u32,
    },
    /// The decision of a session.
    Decision { cell: String, session: String },
    /// A session that failed.
    SessionError { cell: String, session: String },
    /// A command the arm-bridge sent to its arm.
    ArmCommand { cell: String, arm: String },
    /// A status report of an arm.
    ArmStatus { cell: String, arm: String },
    /// The emergency stop of an arm (engage or reset).
    EStop { cell: String, arm: String },
    /// The viewpoint queryable of an arm carrying a camera.
    ArmView { cell: String, arm: String },
    /// Liveliness token of a node (consensus, arm-bridge, recorder, ...), declared once its
    /// subscriptions are in place: seeing it means messages published now will reach it.
    Node {
        cell: String,
        role: String,
        id: String,
    },
    /// The effective configuration of a node, published when it starts.
    NodeConfig {
        cell: String,
        role: String,
        id: String,
    },
    /// The bin memory of a cell, its latest version (consensus publishes and serves it).
    BinMemory { cell: String },
    /// The operator emptied a bin (`None`: every bin).
    BinsEmptied { cell: String, bin: Option<u32> },
    /// Liveliness token of an inference worker and how many frames it takes at once.
    Worker {
        cell: String,
        worker: String,
        capacity: u32,
    },
}

impl Key {
    /// The message kind that travels on this key (`None` for liveliness tokens).
    pub fn message_kind(&self) -> Option<MessageKind> {
        Some(match self {
            Key::Manifest { .. } => MessageKind::Manifest,
            Key::Frame { .. } => MessageKind::Frame,
            Key::Features { .. } => MessageKind::Features,
            Key::FrameRejected { .. } => MessageKind::FrameRejected,
            Key::Accepted { .. } => MessageKind::Accepted,
            Key::Decision { .. } => MessageKind::Decision,
            Key::SessionError { .. } => MessageKind::SessionError,
            Key::ArmCommand { .. } => MessageKind::ArmCommand,
            Key::ArmStatus { .. } => MessageKind::ArmStatus,
            Key::EStop { .. } => MessageKind::EStop,
            Key::ArmView { .. } => MessageKind::ViewRequest,
            Key::NodeConfig { .. } => MessageKind::NodeConfig,
            Key::BinMemory { .. } => MessageKind::BinMemory,
            Key::BinsEmptied { .. } => MessageKind::BinsEmptied,
            Key::Worker { .. } | Key::Node { .. } => return None,
        })
    }

    /// The cell the key belongs to.
    pub fn cell(&self) -> &str {
        match self {
            Key::Manifest { cell, .. }
            | Key::Frame { cell, .. }
            | Key::Features { cell, .. }
            | Key::FrameRejected { cell, .. }
            | Key::Accepted { cell, .. }
            | Key::Decision { cell, .. }
            | Key::SessionError { cell, .. }
            | Key::ArmCommand { cell, .. }
            | Key::ArmStatus { cell, .. }
            | Key::EStop { cell, .. }
            | Key::ArmView { cell, .. }
            | Key::Worker { cell, .. }
            | Key::NodeConfig { cell, .. }
            | Key::BinMemory { cell }
            | Key::BinsEmptied { cell, .. }
            | Key::Node { cell, .. } => cell,
        }
    }

    /// Parses a concrete key; rejects anything that is not a urs key of a known layout.
    pub fn parse(key: &str) -> Result<Key, KeyError> {
        let unknown = || KeyError::Unknown(key.to_string());
        let parts: Vec<&str> = key.split('/').collect();
        if parts.len() < 3 || parts[0] != ROOT {
            return Err(unknown());
        }
        let cell = parts[1];
        validate_id("cell", cell)?;
        let cell = cell.to_string();
        // Numbers in canonical decimal only ("7", not "07" or "+7"): one key, one spelling, so that
        // two spellings can never name the same view (or slip past a rule written for one).
        let number = |what: &'static str, s: &str| {
            let bad = || KeyError::BadNumber {
                what,
                value: s.to_string(),
            };
            let canonical = !s.is_empty()
                && s.bytes().all(|b| b.is_ascii_digit())
                && (s == "0" || !s.starts_with('0'));
            if !canonical {
                return Err(bad());
            }
            s.parse::<u32>().map_err(|_| bad())
        };
        match &parts[2..] {
            ["session", session, rest @ ..] => {
                validate_id("session", session)?;
                let session = session.to_string();
                match rest {
                    ["manifest"] => Ok(Key::Manifest { cell, session }),
                    ["decision"] => Ok(Key::Decision { cell, session }),
                    ["error"] => Ok(Key::SessionError { cell, session }),
                    ["frame", worker, object, view] => {
                        validate_id("worker", worker)?;
                        Ok(Key::Frame {
                            cell,
                            session,
                            worker: worker.to_string(),
                            object: number("object", object)?,
                            view: number("view", view)?,
                        })
                    }
                    // A worker's answer: `<kind>/<worker>/<object>/<view>`, or the layout of
                    // recordings made before keys named the worker, `<kind>/<object>/<view>`.
                    [kind @ ("features" | "rejected"), answer @ ..]
                        if matches!(answer.len(), 2 | 3) =>
                    {
                        let (worker, object, view) = match answer {
                            [worker, object, view] => {
                                validate_id("worker", worker)?;
                                (Some(worker.to_string()), *object, *view)
                            }
                            [object, view] => (None, *object, *view),
                            _ => return Err(unknown()),
                        };
                        let (object, view) = (number("object", object)?, number("view", view)?);
                        Ok(if *kind == "features" {
                            Key::Features {
                                cell,
                                session,
                                worker,
                                object,
                                view,
                            }
                        } else {
                            Key::FrameRejected {
                                cell,
                                session,
                                worker,
                                object,
                                view,
                            }
                        })
                    }
                    ["accepted", object, view] => Ok(Key::Accepted {
                        cell,
                        session,
                        object: number("object", object)?,
                        view: number("view", view)?,
                    }),
                    _ => Err(unknown()),
                }
            }
            ["arm", arm, leaf] => {
                validate_id("arm", arm)?;
                let arm = arm.to_string();
                match *leaf {
                    "command" => Ok(Key::ArmCommand { cell, arm }),
                    "status" => Ok(Key::ArmStatus { cell, arm }),
                    "estop" => Ok(Key::EStop { cell, arm }),
                    "view" => Ok(Key::ArmView { cell, arm }),
                    _ => Err(unknown()),
                }
            }
            ["node", role, id] => {
                validate_id("role", role)?;
                validate_id("node id", id)?;
                Ok(Key::Node {
                    cell,
                    role: role.to_string(),
                    id: id.to_string(),
                })
            }
            ["config", role, id] => {
                validate_id("role", role)?;
                validate_id("node id", id)?;
                Ok(Key::NodeConfig {
                    cell,
                    role: role.to_string(),
                    id: id.to_string(),
                })
            }
            ["bins", "memory"] => Ok(Key::BinMemory { cell }),
            ["bins", "empty", "all"] => Ok(Key::BinsEmptied { cell, bin: None }),
            ["bins", "empty", bin] => Ok(Key::BinsEmptied {
                cell,
                bin: Some(number("bin", bin)?),
            }),
            ["worker", worker, capacity] => {
                validate_id("worker", worker)?;
                Ok(Key::Worker {
                    cell,
                    worker: worker.to_string(),
                    capacity: number("capacity", capacity)?,
                })
            }
            _ => Err(unknown()),
        }
    }
}

impl fmt::Display for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Key::Manifest { cell, session } => {
                write!(f, "{ROOT}/{cell}/session/{session}/manifest")
            }
            Key::Frame {
                cell,
                session,
                worker,
                object,
                view,
            } => write!(
                f,
                "{ROOT}/{cell}/session/{session}/frame/{worker}/{object}/{view}"
            ),
            Key::Features {
                cell,
                session,
                worker,
                object,
                view,
            }
            | Key::FrameRejected {
                cell,
                session,
                worker,
                object,
                view,
            } => {
                let kind = if matches!(self, Key::Features { .. }) {
                    "features"
                } else {
                    "rejected"
                };
                write!(f, "{ROOT}/{cell}/session/{session}/{kind}/")?;
                if let Some(w) = worker {
                    write!(f, "{w}/")?;
                }
                write!(f, "{object}/{view}")
            }
            Key::Accepted {
                cell,
                session,
                object,
                view,
            } => write!(
                f,
                "{ROOT}/{cell}/session/{session}/accepted/{object}/{view}"
            ),
            Key::Decision { cell, session } => {
                write!(f, "{ROOT}/{cell}/session/{session}/decision")
            }
            Key::SessionError { cell, session } => {
                write!(f, "{ROOT}/{cell}/session/{session}/error")
            }
            Key::ArmCommand { cell, arm } => write!(f, "{ROOT}/{cell}/arm/{arm}/command"),
            Key::ArmStatus { cell, arm } => write!(f, "{ROOT}/{cell}/arm/{arm}/status"),
            Key::EStop { cell, arm } => write!(f, "{ROOT}/{cell}/arm/{arm}/estop"),
            Key::ArmView { cell, arm } => write!(f, "{ROOT}/{cell}/arm/{arm}/view"),
            Key::Worker {
                cell,
                worker,
                capacity,
            } => write!(f, "{ROOT}/{cell}/worker/{worker}/{capacity}"),
            Key::Node { cell, role, id } => write!(f, "{ROOT}/{cell}/node/{role}/{id}"),
            Key::NodeConfig { cell, role, id } => write!(f, "{ROOT}/{cell}/config/{role}/{id}"),
            Key::BinMemory { cell } => write!(f, "{ROOT}/{cell}/bins/memory"),
            Key::BinsEmptied { cell, bin: None } => write!(f, "{ROOT}/{cell}/bins/empty/all"),
            Key::BinsEmptied {
                cell,
                bin: Some(bin),
            } => write!(f, "{ROOT}/{cell}/bins/empty/{bin}"),
        }
    }
}

/// Wildcard selectors, for subscribers.
pub mod select {
    use super::ROOT;

    /// The bin memory of a cell (consensus's latest version).
    pub fn bin_memory(cell: &str) -> String {
        format!("{ROOT}/{cell}/bins/memory")
    }

    /// Every bin-emptied event of a cell.
    pub fn bins_emptied(cell: &str) -> String {
        format!("{ROOT}/{cell}/bins/empty/*")
    }

    /// Everything of one cell (`*` for every cell).
    pub fn cell(cell: &str) -> String {
        format!("{ROOT}/{cell}/**")
    }
    /// Every manifest of a cell.
    pub fn manifests(cell: &str) -> String {
        format!("{ROOT}/{cell}/session/*/manifest")
    }
    /// Frames assigned to one worker, over all sessions.
    pub fn frames_for_worker(cell: &str, worker: &str) -> String {
        format!("{ROOT}/{cell}/session/*/frame/{worker}/*/*")
    }
    /// Every feature vector of a cell (keys that name their worker).
    pub fn features(cell: &str) -> String {
        format!("{ROOT}/{cell}/session/*/features/*/*/*")
    }
    /// Feature vectors and rejections of one session: what acknowledges a frame.
    pub fn session_results(cell: &str, session: &str) -> [String; 2] {
        [
            format!("{ROOT}/{cell}/session/{session}/features/*/*/*"),
            format!("{ROOT}/{cell}/session/{session}/rejected/*/*/*"),
        ]
    }
    /// Every answer camera-edge took, for every view of every session of a cell.
    pub fn acceptances(cell: &str) -> String {
        format!("{ROOT}/{cell}/session/*/accepted/*/*")
    }
    /// What camera-edge serves (a queryable) of a session it runs, for a consensus that starts or
    /// restarts in the middle: the manifest, and the features and rejections received so far.
    pub fn session_state(cell: &str, session: &str) -> String {
        format!("{ROOT}/{cell}/session/{session}/**")
    }
    /// The query a (re)starting consensus sends: the state of every open session of a cell.
    pub fn open_sessions(cell: &str) -> String {
        format!("{ROOT}/{cell}/session/*/**")
    }
    /// The decision and the error of one session: either ends it.
    pub fn session_outcome(cell: &str, session: &str) -> [String; 2] {
        [
            format!("{ROOT}/{cell}/session/{session}/decision"),
            format!("{ROOT}/{cell}/session/{session}/error"),
        ]
    }
    /// Every frame rejection of a cell (keys that name their worker).
    pub fn rejections(cell: &str) -> String {
        format!("{ROOT}/{cell}/session/*/rejected/*/*/*")
    }
    /// Every decision of a cell.
    pub fn decisions(cell: &str) -> String {
        format!("{ROOT}/{cell}/session/*/decision")
    }
    /// Every session error of a cell.
    pub fn session_errors(cell: &str) -> String {
        format!("{ROOT}/{cell}/session/*/error")
    }
    /// Status of every arm of a cell.
    pub fn arm_status(cell: &str) -> String {
        format!("{ROOT}/{cell}/arm/*/status")
    }
    /// The emergency stop of one arm.
    pub fn estop(cell: &str, arm: &str) -> String {
        format!("{ROOT}/{cell}/arm/{arm}/estop")
    }
    /// The viewpoint queryable of one arm.
    pub fn arm_view(cell: &str, arm: &str) -> String {
        format!("{ROOT}/{cell}/arm/{arm}/view")
    }
    /// Liveliness tokens of the nodes of a cell.
    pub fn nodes(cell: &str) -> String {
        format!("{ROOT}/{cell}/node/*/*")
    }
    /// Liveliness tokens of the nodes of one role of a cell.
    pub fn nodes_of(cell: &str, role: &str) -> String {
        format!("{ROOT}/{cell}/node/{role}/*")
    }
    /// Configurations the nodes of a cell publish when they start.
    pub fn configs(cell: &str) -> String {
        format!("{ROOT}/{cell}/config/*/*")
    }
    /// Liveliness tokens of the workers of a cell.
    pub fn workers(cell: &str) -> String {
        format!("{ROOT}/{cell}/worker/*/*")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_have_one_spelling() {
        assert!(Key::parse("urs/c/session/s/features/w/1/0").is_ok());
        assert!(Key::parse("urs/c/session/s/features/1/0").is_ok());
        for bad in [
            "urs/c/session/s/features/w/01/0",
            "urs/c/session/s/features/01/0",
            "urs/c/session/s/features/+1/0",
            "urs/c/session/s/accepted/1/00",
            "urs/c/session/s/features/1/",
            "urs/c/worker/w/00000",
        ] {
            assert!(
                matches!(Key::parse(bad), Err(KeyError::BadNumber { .. })),
                "{bad}"
            );
        }
    }

    #[test]
    fn every_key_round_trips() {
        let keys = [
            Key::Manifest {
                cell: "c1".into(),
                session: "s-1".into(),
            },
            Key::Frame {
                cell: "c1".into(),
                session: "s-1".into(),
                worker: "w0".into(),
                object: 3,
                view: 2,
            },
            Key::Features {
                cell: "c1".into(),
                session: "s-1".into(),
                worker: Some("w0".into()),
                object: 27,
                view: 0,
            },
            Key::Features {
                cell: "c1".into(),
                session: "s-1".into(),
                worker: None,
                object: 27,
                view: 0,
            },
            Key::Accepted {
                cell: "c1".into(),
                session: "s-1".into(),
                object: 27,
                view: 1,
            },
            Key::Decision {
                cell: "c1".into(),
                session: "s-1".into(),
            },
            Key::FrameRejected {
                cell: "c1".into(),
                session: "s-1".into(),
                worker: Some("w.1".into()),
                object: 2,
                view: 3,
            },
            Key::FrameRejected {
                cell: "c1".into(),
                session: "s-1".into(),
                worker: None,
                object: 2,
                view: 3,
            },
            Key::SessionError {
                cell: "c1".into(),
                session: "s-1".into(),
            },
            Key::ArmCommand {
                cell: "c1".into(),
                arm: "arm0".into(),
            },
            Key::ArmStatus {
                cell: "c1".into(),
                arm: "arm0".into(),
            },
            Key::EStop {
                cell: "c1".into(),
                arm: "arm0".into(),
            },
            Key::ArmView {
                cell: "c1".into(),
                arm: "arm0".into(),
            },
            Key::Worker {
                cell: "c1".into(),
                worker: "w.1".into(),
                capacity: 4,
            },
            Key::Node {
                cell: "c1".into(),
                role: "consensus".into(),
                id: "c-1".into(),
            },
        ];
        for key in keys {
            let text = key.to_string();
            assert_eq!(Key::parse(&text).unwrap(), key, "{text}");
        }
    }

    #[test]
    fn bad_keys_are_rejected() {
        for bad in [
            "",
            "urs",
            "ros/c/session/s/manifest",
            "urs/c/session/s/manifesto",
            "urs/c/session/s/features/x/1",
            "urs/c/session/s/features/1",
            "urs/c*/session/s/manifest",
            "urs/c/session/s$/decision",
            "urs/c/worker/w/-1",
            "urs/c/arm/a/estop/now",
            "urs/c/arm/a*/estop",
        ] {
            assert!(Key::parse(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn ids_are_checked() {
        assert!(validate_id("session", "2026-12-13T10.00_a").is_ok());
        assert!(validate_id("session", "").is_err());
        assert!(validate_id("session", "a/b").is_err());
        assert!(validate_id("session", "**").is_err());
        assert!(validate_id("session", &"x".repeat(65)).is_err());
    }
}
