//! One typed decode of what arrives on the bus or out of a recording: a (key, payload) pair
//! becomes a [`Key`] and the message its key promises, and the identity the key carries (cell,
//! session, object, view, arm, node) is checked against the body. Every node, the recorder,
//! `urs watch`, `urs info` and `urs verify` read messages through [`decode_keyed`], so a message
//! that says one thing on its key and another in its body is refused the same way everywhere.

use crate::keys::Key;
use crate::{
    decode, ArmCommand, ArmStatus, BinMemoryState, BinsEmptied, Decision, EStop, Features, Frame,
    FrameRejected, MessageKind, NodeConfig, ProtocolError, SessionError, SessionManifest,
    ViewAccepted, ViewReply, ViewRequest,
};

/// A decoded, validated message of any kind.
#[derive(Debug, Clone, PartialEq)]
pub enum Inbound {
    /// A session's manifest.
    Manifest(SessionManifest),
    /// One view of one object.
    Frame(Frame),
    /// A feature vector.
    Features(Features),
    /// A frame a worker could not use.
    Rejected(FrameRejected),
    /// A session's decision.
    Decision(Decision),
    /// A session that failed.
    SessionError(SessionError),
    /// A command sent to an arm.
    ArmCommand(ArmCommand),
    /// An arm's progress.
    ArmStatus(ArmStatus),
    /// An emergency stop (engage or reset).
    EStop(EStop),
    /// A viewpoint request (a query payload on an arm's view key).
    ViewRequest(ViewRequest),
    /// A viewpoint reply (an answer on an arm's view key).
    ViewReply(ViewReply),
    /// A node's effective configuration.
    NodeConfig(NodeConfig),
    /// A version of the cell's bin memory.
    BinMemory(BinMemoryState),
    /// A bin (or every bin) emptied by the operator.
    BinsEmptied(BinsEmptied),
    /// The answer camera-edge took for a view.
    Accepted(ViewAccepted),
}

impl Inbound {
    /// The kind of the message.
    pub fn kind(&self) -> MessageKind {
        match self {
            Inbound::Manifest(_) => MessageKind::Manifest,
            Inbound::Frame(_) => MessageKind::Frame,
            Inbound::Features(_) => MessageKind::Features,
            Inbound::Rejected(_) => MessageKind::FrameRejected,
            Inbound::Decision(_) => MessageKind::Decision,
            Inbound::SessionError(_) => MessageKind::SessionError,
            Inbound::ArmCommand(_) => MessageKind::ArmCommand,
            Inbound::ArmStatus(_) => MessageKind::ArmStatus,
            Inbound::EStop(_) => MessageKind::EStop,
            Inbound::ViewRequest(_) => MessageKind::ViewRequest,
            Inbound::ViewReply(_) => MessageKind::ViewReply,
            Inbound::NodeConfig(_) => MessageKind::NodeConfig,
            Inbound::BinMemory(_) => MessageKind::BinMemory,
            Inbound::BinsEmptied(_) => MessageKind::BinsEmptied,
            Inbound::Accepted(_) => MessageKind::Accepted,
        }
    }
}

/// Why a (key, payload) pair was refused.
#[derive(Debug, thiserror::Error)]
pub enum InboundError {
    /// The key is not a urs key.
    #[error("key {key}: {source}")]
    Key {
        key: String,
        #[source]
        source: crate::KeyError,
    },
    /// The key is a liveliness token or a selector: no message travels on it.
    #[error("key {key} carries no message")]
    NoMessage { key: String },
    /// The payload does not decode as the key's message kind, or breaks its rules.
    #[error("message on {key}: {source}")]
    Decode {
        key: String,
        #[source]
        source: ProtocolError,
    },
    /// The body names another cell, session, object, view, arm or node than its key.
    #[error("message on {key}: its {field} is {body:?} but the key says {key_value:?}")]
    Mismatch {
        key: String,
        field: &'static str,
        body: String,
        key_value: String,
    },
}

fn same<T: PartialEq + ToString>(
    key: &str,
    field: &'static str,
    body: T,
    expected: T,
) -> Result<(), InboundError> {
    if body == expected {
        Ok(())
    } else {
        Err(InboundError::Mismatch {
            key: key.to_string(),
            field,
            body: body.to_string(),
            key_value: expected.to_string(),
        })
    }
}

/// Parses `key`, decodes `payload` as the message its key promises, and checks that the body's
/// identity agrees with the key. On an arm's view key a [`ViewReply`] is accepted as well as a
/// [`ViewRequest`] (the query and its answer share the key).
pub fn decode_keyed(key: &str, payload: &[u8]) -> Result<(Key, Inbound), InboundError> {
    let parsed = Key::parse(key).map_err(|source| InboundError::Key {
        key: key.to_string(),
        source,
    })?;
    let message = decode_for(&parsed, key, payload)?;
    check_identity(&parsed, key, &message)?;
    Ok((parsed, message))
}

fn decode_for(parsed: &Key, key: &str, payload: &[u8]) -> Result<Inbound, InboundError> {
    let err = |source| InboundError::Decode {
        key: key.to_string(),
        source,
    };
    Ok(match parsed {
        Key::Manifest { .. } => Inbound::Manifest(decode(payload).map_err(err)?),
        Key::Frame { .. } => Inbound::Frame(decode(payload).map_err(err)?),
        Key::Features { .. } => Inbound::Features(decode(payload).map_err(err)?),
        Key::FrameRejected { .. } => Inbound::Rejected(decode(payload).map_err(err)?),
        Key::Decision { .. } => Inbound::Decision(decode(payload).map_err(err)?),
        Key::SessionError { .. } => Inbound::SessionError(decode(payload).map_err(err)?),
        Key::ArmCommand { .. } => Inbound::ArmCommand(decode(payload).map_err(err)?),
        Key::ArmStatus { .. } => Inbound::ArmStatus(decode(payload).map_err(err)?),
        Key::EStop { .. } => Inbound::EStop(decode(payload).map_err(err)?),
        Key::ArmView { .. } => match crate::peek_header(payload).map(|h| h.kind) {
            Ok(MessageKind::ViewReply) => Inbound::ViewReply(decode(payload).map_err(err)?),
            _ => Inbound::ViewRequest(decode(payload).map_err(err)?),
        },
        Key::NodeConfig { .. } => Inbound::NodeConfig(decode(payload).map_err(err)?),
        Key::BinMemory { .. } => Inbound::BinMemory(decode(payload).map_err(err)?),
        Key::BinsEmptied { .. } => Inbound::BinsEmptied(decode(payload).map_err(err)?),
        Key::Accepted { .. } => Inbound::Accepted(decode(payload).map_err(err)?),
        Key::Node { .. } | Key::Worker { .. } => {
            return Err(InboundError::NoMessage {
                key: key.to_string(),
            })
        }
    })
}

fn check_identity(parsed: &Key, key: &str, message: &Inbound) -> Result<(), InboundError> {
    let (ks, ko, kv) = match parsed {
        Key::Frame {
            session,
            object,
            view,
            ..
        }
        | Key::Features {
            session,
            object,
            view,
            ..
        }
        | Key::FrameRejected {
            session,
            object,
            view,
            ..
        }
        | Key::Accepted {
            session,
            object,
            view,
            ..
        } => (Some(session.as_str()), Some(*object), Some(*view)),
        Key::Manifest { session, .. }
        | Key::Decision { session, .. }
        | Key::SessionError { session, .. } => (Some(session.as_str()), None, None),
        _ => (None, None, None),
    };
    let cell = parsed.cell();
    let check_sov = |s: &str, o: Option<u32>, v: Option<u32>| -> Result<(), InboundError> {
        if let Some(ks) = ks {
            same(key, "session", s, ks)?;
        }
        if let (Some(ko), Some(o)) = (ko, o) {
            same(key, "object", o, ko)?;
        }
        if let (Some(kv), Some(v)) = (kv, v) {
            same(key, "view", v, kv)?;
        }
        Ok(())
    };
    // The worker a features or rejection key names (a router's ACL binds it to the certificate)
    // is the one its body names; a recorded key of the older layout names none.
    let check_worker = |w: &str| -> Result<(), InboundError> {
        match parsed {
            Key::Features {
                worker: Some(kw), ..
            }
            | Key::FrameRejected {
                worker: Some(kw), ..
            } => same(key, "worker", w, kw.as_str()),
            _ => Ok(()),
        }
    };
    let arm_of = || match parsed {
        Key::ArmCommand { arm, .. }
        | Key::ArmStatus { arm, .. }
        | Key::EStop { arm, .. }
        | Key::ArmView { arm, .. } => Some(arm.as_str()),
        _ => None,
    };
    let check_arm = |a: &str| -> Result<(), InboundError> {
        match arm_of() {
            Some(ka) => same(key, "arm", a, ka),
            None => Ok(()),
        }
    };
    match message {
        Inbound::Manifest(m) => {
            same(key, "cell", m.cell.as_str(), cell)?;
            check_sov(&m.session, None, None)
        }
        Inbound::Frame(f) => check_sov(&f.session, Some(f.object), Some(f.view)),
        Inbound::Features(f) => {
            check_sov(&f.session, Some(f.object), Some(f.view))?;
            check_worker(&f.worker)
        }
        Inbound::Rejected(r) => {
            check_sov(&r.session, Some(r.object), Some(r.view))?;
            check_worker(&r.worker)
        }
        Inbound::Accepted(a) => check_sov(&a.session, Some(a.object), Some(a.view)),
        Inbound::Decision(d) => {
            same(key, "cell", d.cell.as_str(), cell)?;
            check_sov(&d.session, None, None)
        }
        Inbound::SessionError(e) => {
            same(key, "cell", e.cell.as_str(), cell)?;
            check_sov(&e.session, None, None)
        }
        Inbound::ArmCommand(c) => check_arm(&c.arm),
        Inbound::ArmStatus(s) => check_arm(&s.arm),
        Inbound::EStop(e) => check_arm(&e.arm),
        Inbound::ViewRequest(r) => check_arm(&r.arm),
        Inbound::ViewReply(r) => check_arm(&r.arm),
        Inbound::NodeConfig(c) => {
            same(key, "cell", c.cell.as_str(), cell)?;
            if let Key::NodeConfig { role, id, .. } = parsed {
                same(key, "role", c.role.as_str(), role.as_str())?;
                same(key, "node id", c.id.as_str(), id.as_str())?;
            }
            Ok(())
        }
        Inbound::BinMemory(m) => same(key, "cell", m.cell.as_str(), cell),
        Inbound::BinsEmptied(e) => {
            same(key, "cell", e.cell.as_str(), cell)?;
            if let Key::BinsEmptied { bin, .. } = parsed {
                same(key, "bin", BinKey(e.bin), BinKey(*bin))?;
            }
            Ok(())
        }
    }
}

/// A bin as its key names it (`all` for every bin).
#[derive(Debug, Clone, Copy, PartialEq)]
struct BinKey(Option<u32>);

impl std::fmt::Display for BinKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            Some(b) => write!(f, "{b}"),
            None => f.write_str("all"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{encode, ErrorCode};

    fn rejected(session: &str, object: u32, view: u32) -> FrameRejected {
        FrameRejected {
            session: session.into(),
            object,
            view,
            worker: "w0".into(),
            reason: "corrupt".into(),
        }
    }

    #[test]
    fn a_message_that_agrees_with_its_key_decodes() {
        let bytes = encode(&rejected("s1", 3, 1)).expect("encode");
        let (key, msg) = decode_keyed("urs/c/session/s1/rejected/w0/3/1", &bytes).expect("decodes");
        assert!(matches!(key, Key::FrameRejected { .. }));
        assert_eq!(msg, Inbound::Rejected(rejected("s1", 3, 1)));
        // A recorded key of the layout before keys named the worker.
        let (key, _) = decode_keyed("urs/c/session/s1/rejected/3/1", &bytes).expect("decodes");
        assert!(matches!(key, Key::FrameRejected { worker: None, .. }));
    }

    #[test]
    fn a_body_that_names_another_worker_than_its_key_is_refused() {
        let bytes = encode(&rejected("s1", 3, 1)).expect("encode");
        assert!(matches!(
            decode_keyed("urs/c/session/s1/rejected/w1/3/1", &bytes),
            Err(InboundError::Mismatch {
                field: "worker",
                ..
            })
        ));
    }

    #[test]
    fn a_body_that_names_another_view_is_refused() {
        let bytes = encode(&rejected("s1", 3, 1)).expect("encode");
        for key in [
            "urs/c/session/s2/rejected/w0/3/1",
            "urs/c/session/s1/rejected/w0/4/1",
            "urs/c/session/s1/rejected/w0/3/0",
        ] {
            assert!(
                matches!(
                    decode_keyed(key, &bytes),
                    Err(InboundError::Mismatch { .. })
                ),
                "{key}"
            );
        }
    }

    #[test]
    fn the_wrong_kind_for_the_key_is_refused() {
        let bytes = encode(&rejected("s1", 3, 1)).expect("encode");
        assert!(matches!(
            decode_keyed("urs/c/session/s1/decision", &bytes),
            Err(InboundError::Decode { .. })
        ));
        assert!(matches!(
            decode_keyed("urs/c/worker/w0/4", &bytes),
            Err(InboundError::NoMessage { .. })
        ));
        assert!(matches!(
            decode_keyed("not/a/key", &bytes),
            Err(InboundError::Key { .. })
        ));
    }

    #[test]
    fn cell_and_arm_are_checked() {
        let e = SessionError {
            session: "s".into(),
            cell: "other".into(),
            stage: "consensus".into(),
            code: ErrorCode::Timeout,
            reason: String::new(),
            missing: Vec::new(),
        };
        let bytes = encode(&e).expect("encode");
        assert!(matches!(
            decode_keyed("urs/c/session/s/error", &bytes),
            Err(InboundError::Mismatch { field: "cell", .. })
        ));
        let stop = EStop {
            arm: "arm1".into(),
            engaged: true,
            reason: "test".into(),
            sent_ns: 1,
        };
        let bytes = encode(&stop).expect("encode");
        assert!(decode_keyed("urs/c/arm/arm1/estop", &bytes).is_ok());
        assert!(matches!(
            decode_keyed("urs/c/arm/arm0/estop", &bytes),
            Err(InboundError::Mismatch { field: "arm", .. })
        ));
    }

    #[test]
    fn node_config_round_trips_on_its_key() {
        let c = NodeConfig {
            cell: "c".into(),
            role: "consensus".into(),
            id: "consensus-1".into(),
            started_ns: 5,
            version: "0.1.0".into(),
            config_json: "{}".into(),
        };
        let bytes = encode(&c).expect("encode");
        let key = Key::NodeConfig {
            cell: "c".into(),
            role: "consensus".into(),
            id: "consensus-1".into(),
        }
        .to_string();
        assert_eq!(key, "urs/c/config/consensus/consensus-1");
        let (_, msg) = decode_keyed(&key, &bytes).expect("decodes");
        assert_eq!(msg, Inbound::NodeConfig(c));
        assert!(decode_keyed("urs/c/config/consensus/other", &bytes).is_err());
    }
}
