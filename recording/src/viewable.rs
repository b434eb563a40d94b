//! Viewable copies of urs messages, in the robotics ecosystem's own types, so that Foxglove, Rerun
//! and Python read a recording (or the live view, `urs view`) without knowing urs's bincode.
//!
//! For each decoded urs message ([`urs_protocol::decode_keyed`]) [`Viewables::copies`] gives the
//! messages to write beside it, each on a topic per stream and cell (never per sample):
//!
//! | topic                      | schema (encoding)                          | from                          |
//! |----------------------------|--------------------------------------------|-------------------------------|
//! | `/urs/<cell>/camera`       | `foxglove.CompressedImage` (protobuf)      | every frame                   |
//! | `/urs/<cell>/tf`           | `foxglove.FrameTransform` (protobuf)       | arm status, view reply joints |
//! | `/urs/<cell>/scene`        | `foxglove.SceneUpdate` (protobuf)          | manifest, decision, command   |
//! | `/urs/<cell>/log`          | `foxglove.Log` (protobuf)                  | sessions, errors, e-stops     |
//! | `/urs/<cell>/<kind>`       | `urs.json.<Type>` (jsonschema, json)       | every message but frames      |
//!
//! In a file a frame's image is the frame itself ([`crate::frame_image`]: the urs frame rides in
//! two fields readers skip), so the sink writes no copy of it; the live view (`urs view`) sends
//! the image [`Viewables::copies`] gives.
//!
//! `<kind>` is [`json_topic_kind`] (`manifest`, `features`, `decision`, `arm_status`, ...). The
//! JSON copy is the message's serde form, and its schema is [`json_schema`] of its kind, generated
//! with `schemars` from the Rust type: a reader decodes it from the schema alone.
//!
//! The protobuf schemas are Foxglove's own `FileDescriptorSet`s (the files shipped in the
//! `foxglove` crate 0.30.3, MIT), and the messages are encoded with `prost` from structs carrying
//! Foxglove's field numbers: the bytes are those the `foxglove` crate writes. The crate itself is
//! not linked here: its server pulls tokio, and this crate is pure.
//!
//! Everything in the 3D scene is in the frame `base` (the arm's base frame, in which urs poses
//! are given); the tool is the frame `<arm>/tool`.

use std::borrow::Cow;
use std::collections::{BTreeMap, VecDeque};
use std::sync::OnceLock;

use urs_arm::UrKinematics;
use urs_protocol::{Inbound, Key, MessageKind, Pose, SessionManifest};

/// Schema encoding of the Foxglove types.
pub const PROTOBUF: &str = "protobuf";
/// Schema encoding of the JSON copies.
pub const JSONSCHEMA: &str = "jsonschema";
/// Message encoding of the JSON copies.
pub const JSON: &str = "json";
/// The frame every scene entity and transform is given in: the arm's base.
pub const BASE_FRAME: &str = "base";

/// Sessions whose manifest is kept to colour the pick poses of their decision.
const MANIFESTS_KEPT: usize = 64;
/// Diameter of an object's marker in the scene, metres.
const MARKER_M: f64 = 0.04;

/// The schema of a viewable copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ViewSchema {
    /// `foxglove.CompressedImage`, protobuf.
    CompressedImage,
    /// `foxglove.FrameTransform`, protobuf.
    FrameTransform,
    /// `foxglove.SceneUpdate`, protobuf.
    SceneUpdate,
    /// `foxglove.Log`, protobuf.
    Log,
    /// The JSON copy of a urs message of this kind ([`json_schema`]).
    Json(MessageKind),
}

impl ViewSchema {
    /// Schema name (`foxglove.CompressedImage`, `urs.json.Decision`, ...).
    pub fn name(self) -> Cow<'static, str> {
        match self {
            ViewSchema::CompressedImage => "foxglove.CompressedImage".into(),
            ViewSchema::FrameTransform => "foxglove.FrameTransform".into(),
            ViewSchema::SceneUpdate => "foxglove.SceneUpdate".into(),
            ViewSchema::Log => "foxglove.Log".into(),
            ViewSchema::Json(kind) => json_schema_name(kind).into(),
        }
    }

    /// Schema encoding: [`PROTOBUF`] or [`JSONSCHEMA`].
    pub fn encoding(self) -> &'static str {
        match self {
            ViewSchema::Json(_) => JSONSCHEMA,
            _ => PROTOBUF,
        }
    }

    /// Message encoding of the channel: `protobuf` or `json`.
    pub fn message_encoding(self) -> &'static str {
        match self {
            ViewSchema::Json(_) => JSON,
            _ => PROTOBUF,
        }
    }

    /// The schema itself: a binary `FileDescriptorSet` for protobuf, a JSON schema for JSON.
    pub fn data(self) -> &'static [u8] {
        match self {
            ViewSchema::CompressedImage => COMPRESSED_IMAGE_FDS,
            ViewSchema::FrameTransform => FRAME_TRANSFORM_FDS,
            ViewSchema::SceneUpdate => SCENE_UPDATE_FDS,
            ViewSchema::Log => LOG_FDS,
            ViewSchema::Json(kind) => json_schema(kind).as_bytes(),
        }
    }
}

/// One viewable message to write beside a urs message.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewableCopy {
    /// Channel topic (`/urs/<cell>/camera`, ...).
    pub topic: String,
    /// Its schema and encodings.
    pub schema: ViewSchema,
    /// The encoded message.
    pub data: Vec<u8>,
}

const COMPRESSED_IMAGE_FDS: &[u8] = include_bytes!("foxglove/CompressedImage.bin");
const FRAME_TRANSFORM_FDS: &[u8] = include_bytes!("foxglove/FrameTransform.bin");
const SCENE_UPDATE_FDS: &[u8] = include_bytes!("foxglove/SceneUpdate.bin");
const LOG_FDS: &[u8] = include_bytes!("foxglove/Log.bin");

/// The topic word of a kind's JSON copy: `/urs/<cell>/<word>`.
pub fn json_topic_kind(kind: MessageKind) -> &'static str {
    match kind {
        MessageKind::Manifest => "manifest",
        MessageKind::Frame => "frame",
        MessageKind::Features => "features",
        MessageKind::Decision => "decision",
        MessageKind::SessionError => "session_error",
        MessageKind::ArmCommand => "arm_command",
        MessageKind::ArmStatus => "arm_status",
        MessageKind::FrameRejected => "frame_rejected",
        MessageKind::EStop => "estop",
        MessageKind::ViewRequest => "view_request",
        MessageKind::ViewReply => "view_reply",
        MessageKind::NodeConfig => "node_config",
        MessageKind::BinMemory => "bin_memory",
        MessageKind::BinsEmptied => "bins_emptied",
        MessageKind::Accepted => "view_accepted",
    }
}

/// Topic of a viewable stream of a cell: `/urs/<cell>/<stream>`.
pub fn view_topic(cell: &str, stream: &str) -> String {
    format!("/urs/{cell}/{stream}")
}

/// Name of the JSON schema of a kind: `urs.json.<Type>` (the bincode schema is `urs.<Type>`).
pub fn json_schema_name(kind: MessageKind) -> String {
    format!("urs.json.{}", kind.schema_name().trim_start_matches("urs."))
}

/// The JSON schema (draft 2020-12, generated by `schemars` from the Rust type) of a kind's serde
/// form: what its JSON copy is, and what the bincode body holds, field for field. Generated once.
pub fn json_schema(kind: MessageKind) -> &'static str {
    static SCHEMAS: OnceLock<Vec<(MessageKind, String)>> = OnceLock::new();
    let all = SCHEMAS.get_or_init(|| {
        MessageKind::ALL
            .into_iter()
            .map(|k| (k, generate_json_schema(k)))
            .collect()
    });
    all.iter()
        .find(|(k, _)| *k == kind)
        .map_or("{}", |(_, s)| s.as_str())
}

fn generate_json_schema(kind: MessageKind) -> String {
    use urs_protocol as p;
    let schema = match kind {
        MessageKind::Manifest => schemars::schema_for!(p::SessionManifest),
        MessageKind::Frame => schemars::schema_for!(p::Frame),
        MessageKind::Features => schemars::schema_for!(p::Features),
        MessageKind::Decision => schemars::schema_for!(p::Decision),
        MessageKind::SessionError => schemars::schema_for!(p::SessionError),
        MessageKind::ArmCommand => schemars::schema_for!(p::ArmCommand),
        MessageKind::ArmStatus => schemars::schema_for!(p::ArmStatus),
        MessageKind::FrameRejected => schemars::schema_for!(p::FrameRejected),
        MessageKind::EStop => schemars::schema_for!(p::EStop),
        MessageKind::ViewRequest => schemars::schema_for!(p::ViewRequest),
        MessageKind::ViewReply => schemars::schema_for!(p::ViewReply),
        MessageKind::NodeConfig => schemars::schema_for!(p::NodeConfig),
        MessageKind::BinMemory => schemars::schema_for!(p::BinMemoryState),
        MessageKind::BinsEmptied => schemars::schema_for!(p::BinsEmptied),
        MessageKind::Accepted => schemars::schema_for!(p::ViewAccepted),
    };
    let mut value = schema.to_value();
    if let Some(obj) = value.as_object_mut() {
        obj.insert(
            "title".into(),
            serde_json::Value::String(json_schema_name(kind)),
        );
    }
    value.to_string()
}

/// Foxglove's message types (their protobuf field numbers), as far as urs fills them.
pub(crate) mod fox {
    /// `google.protobuf.Timestamp`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Timestamp {
        #[prost(int64, tag = "1")]
        pub seconds: i64,
        #[prost(int32, tag = "2")]
        pub nanos: i32,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct CompressedImage {
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        #[prost(string, tag = "4")]
        pub frame_id: String,
        #[prost(bytes = "vec", tag = "2")]
        pub data: Vec<u8>,
        #[prost(string, tag = "3")]
        pub format: String,
    }

    #[derive(Clone, Copy, PartialEq, prost::Message)]
    pub struct Vector3 {
        #[prost(double, tag = "1")]
        pub x: f64,
        #[prost(double, tag = "2")]
        pub y: f64,
        #[prost(double, tag = "3")]
        pub z: f64,
    }

    #[derive(Clone, Copy, PartialEq, prost::Message)]
    pub struct Quaternion {
        #[prost(double, tag = "1")]
        pub x: f64,
        #[prost(double, tag = "2")]
        pub y: f64,
        #[prost(double, tag = "3")]
        pub z: f64,
        #[prost(double, tag = "4")]
        pub w: f64,
    }

    #[derive(Clone, Copy, PartialEq, prost::Message)]
    pub struct Color {
        #[prost(double, tag = "1")]
        pub r: f64,
        #[prost(double, tag = "2")]
        pub g: f64,
        #[prost(double, tag = "3")]
        pub b: f64,
        #[prost(double, tag = "4")]
        pub a: f64,
    }

    #[derive(Clone, Copy, PartialEq, prost::Message)]
    pub struct Pose {
        #[prost(message, optional, tag = "1")]
        pub position: Option<Vector3>,
        #[prost(message, optional, tag = "2")]
        pub orientation: Option<Quaternion>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct FrameTransform {
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        #[prost(string, tag = "2")]
        pub parent_frame_id: String,
        #[prost(string, tag = "3")]
        pub child_frame_id: String,
        #[prost(message, optional, tag = "4")]
        pub translation: Option<Vector3>,
        #[prost(message, optional, tag = "5")]
        pub rotation: Option<Quaternion>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct KeyValuePair {
        #[prost(string, tag = "1")]
        pub key: String,
        #[prost(string, tag = "2")]
        pub value: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SpherePrimitive {
        #[prost(message, optional, tag = "1")]
        pub pose: Option<Pose>,
        #[prost(message, optional, tag = "2")]
        pub size: Option<Vector3>,
        #[prost(message, optional, tag = "3")]
        pub color: Option<Color>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TextPrimitive {
        #[prost(message, optional, tag = "1")]
        pub pose: Option<Pose>,
        #[prost(bool, tag = "2")]
        pub billboard: bool,
        #[prost(double, tag = "3")]
        pub font_size: f64,
        #[prost(bool, tag = "4")]
        pub scale_invariant: bool,
        #[prost(message, optional, tag = "5")]
        pub color: Option<Color>,
        #[prost(string, tag = "6")]
        pub text: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SceneEntity {
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        #[prost(string, tag = "2")]
        pub frame_id: String,
        #[prost(string, tag = "3")]
        pub id: String,
        #[prost(bool, tag = "5")]
        pub frame_locked: bool,
        #[prost(message, repeated, tag = "6")]
        pub metadata: Vec<KeyValuePair>,
        #[prost(message, repeated, tag = "9")]
        pub spheres: Vec<SpherePrimitive>,
        #[prost(message, repeated, tag = "13")]
        pub texts: Vec<TextPrimitive>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SceneEntityDeletion {
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        /// 0: the entity `id`; 1: all entities.
        #[prost(int32, tag = "2")]
        pub r#type: i32,
        #[prost(string, tag = "3")]
        pub id: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SceneUpdate {
        #[prost(message, repeated, tag = "1")]
        pub deletions: Vec<SceneEntityDeletion>,
        #[prost(message, repeated, tag = "2")]
        pub entities: Vec<SceneEntity>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Log {
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        /// 1 debug, 2 info, 3 warning, 4 error, 5 fatal.
        #[prost(int32, tag = "2")]
        pub level: i32,
        #[prost(string, tag = "3")]
        pub message: String,
        #[prost(string, tag = "4")]
        pub name: String,
        #[prost(string, tag = "5")]
        pub file: String,
        #[prost(fixed32, tag = "6")]
        pub line: u32,
    }
}

/// Level of a `foxglove.Log`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Level {
    Info = 2,
    Warning = 3,
    Error = 4,
}

pub(crate) fn stamp(ns: u64) -> Option<fox::Timestamp> {
    Some(fox::Timestamp {
        seconds: i64::try_from(ns / 1_000_000_000).unwrap_or(i64::MAX),
        // Below 10^9: always fits.
        nanos: i32::try_from(ns % 1_000_000_000).unwrap_or(0),
    })
}

/// Colour of a bin: the ten colours of matplotlib's `tab10`, in turn.
pub fn bin_color(bin: u32) -> [f64; 4] {
    const TAB10: [[u8; 3]; 10] = [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ];
    let [r, g, b] = TAB10[bin as usize % TAB10.len()];
    [
        f64::from(r) / 255.0,
        f64::from(g) / 255.0,
        f64::from(b) / 255.0,
        1.0,
    ]
}

/// Colour of an object whose bin is not known yet.
const PENDING: [f64; 4] = [0.8, 0.8, 0.8, 0.6];

fn color(c: [f64; 4]) -> Option<fox::Color> {
    Some(fox::Color {
        r: c[0],
        g: c[1],
        b: c[2],
        a: c[3],
    })
}

fn yaw_quaternion(yaw: f64) -> fox::Quaternion {
    let (s, c) = (yaw / 2.0).sin_cos();
    fox::Quaternion {
        x: 0.0,
        y: 0.0,
        z: s,
        w: c,
    }
}

/// The quaternion of the rotation part of a row-major homogeneous transform.
fn matrix_quaternion(m: &[[f64; 4]; 4]) -> fox::Quaternion {
    let trace = m[0][0] + m[1][1] + m[2][2];
    let (x, y, z, w);
    if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        w = 0.25 * s;
        x = (m[2][1] - m[1][2]) / s;
        y = (m[0][2] - m[2][0]) / s;
        z = (m[1][0] - m[0][1]) / s;
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        w = (m[2][1] - m[1][2]) / s;
        x = 0.25 * s;
        y = (m[0][1] + m[1][0]) / s;
        z = (m[0][2] + m[2][0]) / s;
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        w = (m[0][2] - m[2][0]) / s;
        x = (m[0][1] + m[1][0]) / s;
        y = 0.25 * s;
        z = (m[1][2] + m[2][1]) / s;
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        w = (m[1][0] - m[0][1]) / s;
        x = (m[0][2] + m[2][0]) / s;
        y = (m[1][2] + m[2][1]) / s;
        z = 0.25 * s;
    }
    fox::Quaternion { x, y, z, w }
}

/// The marker of one object at its pick pose: a sphere coloured by its bin (grey while none)
/// and its label.
fn object_entity(
    time_ns: u64,
    session: &str,
    object: u32,
    pose: &Pose,
    bin: Option<u32>,
) -> fox::SceneEntity {
    let at = fox::Pose {
        position: Some(fox::Vector3 {
            x: pose.x_m,
            y: pose.y_m,
            z: pose.z_m,
        }),
        orientation: Some(yaw_quaternion(pose.yaw_rad)),
    };
    let above = fox::Pose {
        position: Some(fox::Vector3 {
            x: pose.x_m,
            y: pose.y_m,
            z: pose.z_m + MARKER_M,
        }),
        orientation: Some(yaw_quaternion(0.0)),
    };
    let text = match bin {
        Some(b) => format!("{object} → bin {b}"),
        None => format!("{object}"),
    };
    let mut metadata = vec![
        fox::KeyValuePair {
            key: "session".into(),
            value: session.into(),
        },
        fox::KeyValuePair {
            key: "object".into(),
            value: object.to_string(),
        },
    ];
    if let Some(b) = bin {
        metadata.push(fox::KeyValuePair {
            key: "bin".into(),
            value: b.to_string(),
        });
    }
    fox::SceneEntity {
        timestamp: stamp(time_ns),
        frame_id: BASE_FRAME.into(),
        id: format!("object-{object}"),
        frame_locked: true,
        metadata,
        spheres: vec![fox::SpherePrimitive {
            pose: Some(at),
            size: Some(fox::Vector3 {
                x: MARKER_M,
                y: MARKER_M,
                z: MARKER_M,
            }),
            color: color(bin.map_or(PENDING, bin_color)),
        }],
        texts: vec![fox::TextPrimitive {
            pose: Some(above),
            billboard: true,
            font_size: 14.0,
            scale_invariant: true,
            color: color([1.0, 1.0, 1.0, 1.0]),
            text,
        }],
    }
}

/// Turns decoded urs messages into their viewable copies. It keeps the manifests of the last
/// sessions (64), so a decision's pick poses come from its manifest; all else comes from the
/// message alone. Deterministic: the same messages in the same order give the same bytes.
#[derive(Debug, Clone)]
pub struct Viewables {
    manifests: BTreeMap<(String, String), SessionManifest>,
    order: VecDeque<(String, String)>,
    kinematics: UrKinematics,
    skipped: u64,
}

impl Default for Viewables {
    fn default() -> Self {
        Self::new()
    }
}

impl Viewables {
    /// A converter for the default arm (a UR5e with the default tool of `urs_arm::ArmConfig`).
    pub fn new() -> Self {
        Self::with_kinematics(UrKinematics::ur5e(urs_arm::ArmConfig::default().tool_m))
    }

    /// A converter computing the tool pose with these kinematics.
    pub fn with_kinematics(kinematics: UrKinematics) -> Self {
        Self {
            manifests: BTreeMap::new(),
            order: VecDeque::new(),
            kinematics,
            skipped: 0,
        }
    }

    /// JSON copies that could not be serialised (none for validated messages).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    fn remember(&mut self, m: &SessionManifest) {
        let id = (m.cell.clone(), m.session.clone());
        if self.manifests.insert(id.clone(), m.clone()).is_none() {
            self.order.push_back(id);
        }
        while self.order.len() > MANIFESTS_KEPT {
            if let Some(old) = self.order.pop_front() {
                self.manifests.remove(&old);
            }
        }
    }

    /// The viewable copies of one payload received on `key` (what a recorder writes beside it):
    /// none for a payload that does not decode as its key promises, or whose body its key
    /// disowns (`urs_protocol::decode_keyed`).
    pub fn copies_of_payload(
        &mut self,
        key: &str,
        payload: &[u8],
        log_time_ns: u64,
    ) -> Vec<ViewableCopy> {
        match urs_protocol::decode_keyed(key, payload) {
            Ok((parsed, message)) => self.copies(&parsed, &message, log_time_ns),
            Err(_) => Vec::new(),
        }
    }

    /// The viewable copies of one message received on `key` at `log_time_ns`, in the order to
    /// write them. A frame gives its image only (no JSON copy: the bytes are in the image).
    pub fn copies(&mut self, key: &Key, message: &Inbound, log_time_ns: u64) -> Vec<ViewableCopy> {
        let cell = key.cell().to_string();
        let mut out = Vec::new();
        if !matches!(message, Inbound::Frame(_)) {
            match json_of(message) {
                Ok(data) => out.push(ViewableCopy {
                    topic: view_topic(&cell, json_topic_kind(message.kind())),
                    schema: ViewSchema::Json(message.kind()),
                    data,
                }),
                Err(_) => self.skipped += 1,
            }
        }
        let proto = |out: &mut Vec<ViewableCopy>, stream: &str, schema, data| {
            out.push(ViewableCopy {
                topic: view_topic(&cell, stream),
                schema,
                data,
            })
        };
        let log = |out: &mut Vec<ViewableCopy>, level: Level, name: &str, text: String| {
            let msg = fox::Log {
                timestamp: stamp(log_time_ns),
                level: level as i32,
                message: text,
                name: name.to_string(),
                file: String::new(),
                line: 0,
            };
            proto(
                out,
                "log",
                ViewSchema::Log,
                prost::Message::encode_to_vec(&msg),
            );
        };
        match message {
            Inbound::Frame(f) => {
                let img = fox::CompressedImage {
                    timestamp: stamp(f.capture_ns),
                    frame_id: format!("{}/object-{}/view-{}", f.session, f.object, f.view),
                    data: f.data.clone(),
                    format: f.encoding.as_str().into(),
                };
                proto(
                    &mut out,
                    "camera",
                    ViewSchema::CompressedImage,
                    prost::Message::encode_to_vec(&img),
                );
            }
            Inbound::Manifest(m) => {
                self.remember(m);
                let update = fox::SceneUpdate {
                    deletions: vec![fox::SceneEntityDeletion {
                        timestamp: stamp(log_time_ns),
                        r#type: 1,
                        id: String::new(),
                    }],
                    entities: m
                        .objects
                        .iter()
                        .map(|o| object_entity(log_time_ns, &m.session, o.id, &o.pose, None))
                        .collect(),
                };
                proto(
                    &mut out,
                    "scene",
                    ViewSchema::SceneUpdate,
                    prost::Message::encode_to_vec(&update),
                );
                log(
                    &mut out,
                    Level::Info,
                    "camera-edge",
                    format!(
                        "session {} opened: {} objects, {} frames, {} bins ({})",
                        m.session,
                        m.objects.len(),
                        m.frame_count(),
                        m.bins,
                        m.source
                    ),
                );
            }
            Inbound::Decision(d) => {
                if let Some(m) = self.manifests.get(&(d.cell.clone(), d.session.clone())) {
                    let update = fox::SceneUpdate {
                        deletions: Vec::new(),
                        entities: d
                            .assignments
                            .iter()
                            .filter_map(|a| {
                                m.object(a.object).map(|o| {
                                    object_entity(
                                        log_time_ns,
                                        &d.session,
                                        a.object,
                                        &o.pose,
                                        Some(a.bin),
                                    )
                                })
                            })
                            .collect(),
                    };
                    proto(
                        &mut out,
                        "scene",
                        ViewSchema::SceneUpdate,
                        prost::Message::encode_to_vec(&update),
                    );
                }
                let mut sizes = vec![0u32; d.bins as usize];
                for a in &d.assignments {
                    if let Some(s) = sizes.get_mut(a.bin as usize) {
                        *s += 1;
                    }
                }
                log(
                    &mut out,
                    Level::Info,
                    "consensus",
                    format!(
                        "session {} decided ({}, {} features): bin sizes {:?}",
                        d.session, d.method, d.features_used, sizes
                    ),
                );
            }
            Inbound::SessionError(e) => log(
                &mut out,
                Level::Error,
                &e.stage,
                format!(
                    "session {} failed ({:?}): {}{}",
                    e.session,
                    e.code,
                    e.reason,
                    if e.missing.is_empty() {
                        String::new()
                    } else {
                        format!(" ({} views missing)", e.missing.len())
                    }
                ),
            ),
            Inbound::Rejected(r) => log(
                &mut out,
                Level::Warning,
                &r.worker,
                format!(
                    "session {} object {} view {} rejected: {}",
                    r.session, r.object, r.view, r.reason
                ),
            ),
            Inbound::ArmCommand(c) => {
                let update = fox::SceneUpdate {
                    deletions: Vec::new(),
                    entities: vec![object_entity(
                        log_time_ns,
                        &c.session,
                        c.object,
                        &c.pick,
                        Some(c.bin),
                    )],
                };
                proto(
                    &mut out,
                    "scene",
                    ViewSchema::SceneUpdate,
                    prost::Message::encode_to_vec(&update),
                );
            }
            Inbound::ArmStatus(s) => {
                let tf = self.tool_transform(&s.arm, &s.joints, log_time_ns);
                proto(
                    &mut out,
                    "tf",
                    ViewSchema::FrameTransform,
                    prost::Message::encode_to_vec(&tf),
                );
                let level = match s.state {
                    urs_protocol::ArmState::Rejected | urs_protocol::ArmState::Failed => {
                        Some(Level::Error)
                    }
                    urs_protocol::ArmState::EmergencyStop => Some(Level::Warning),
                    urs_protocol::ArmState::SessionComplete | urs_protocol::ArmState::Reset => {
                        Some(Level::Info)
                    }
                    _ => None,
                };
                if let Some(level) = level {
                    log(
                        &mut out,
                        level,
                        &s.arm,
                        format!(
                            "session {} command {} object {}: {:?} {}",
                            s.session, s.seq, s.object, s.state, s.detail
                        ),
                    );
                }
            }
            Inbound::ViewReply(r) => {
                let tf = self.tool_transform(&r.arm, &r.joints, log_time_ns);
                proto(
                    &mut out,
                    "tf",
                    ViewSchema::FrameTransform,
                    prost::Message::encode_to_vec(&tf),
                );
            }
            Inbound::EStop(e) => log(
                &mut out,
                if e.engaged { Level::Error } else { Level::Info },
                &e.arm,
                format!(
                    "emergency stop {}: {}",
                    if e.engaged { "engaged" } else { "reset" },
                    e.reason
                ),
            ),
            Inbound::Features(_)
            | Inbound::ViewRequest(_)
            | Inbound::NodeConfig(_)
            | Inbound::BinMemory(_)
            | Inbound::BinsEmptied(_)
            | Inbound::Accepted(_) => {}
        }
        out
    }

    fn tool_transform(&self, arm: &str, joints: &[f64; 6], time_ns: u64) -> fox::FrameTransform {
        let t = self.kinematics.forward(joints);
        fox::FrameTransform {
            timestamp: stamp(time_ns),
            parent_frame_id: BASE_FRAME.into(),
            child_frame_id: format!("{arm}/tool"),
            translation: Some(fox::Vector3 {
                x: t[0][3],
                y: t[1][3],
                z: t[2][3],
            }),
            rotation: Some(matrix_quaternion(&t)),
        }
    }
}

/// The serde JSON of a message (what [`json_schema`] describes).
fn json_of(message: &Inbound) -> Result<Vec<u8>, serde_json::Error> {
    match message {
        Inbound::Manifest(m) => serde_json::to_vec(m),
        Inbound::Frame(m) => serde_json::to_vec(m),
        Inbound::Features(m) => serde_json::to_vec(m),
        Inbound::Rejected(m) => serde_json::to_vec(m),
        Inbound::Decision(m) => serde_json::to_vec(m),
        Inbound::SessionError(m) => serde_json::to_vec(m),
        Inbound::ArmCommand(m) => serde_json::to_vec(m),
        Inbound::ArmStatus(m) => serde_json::to_vec(m),
        Inbound::EStop(m) => serde_json::to_vec(m),
        Inbound::ViewRequest(m) => serde_json::to_vec(m),
        Inbound::ViewReply(m) => serde_json::to_vec(m),
        Inbound::NodeConfig(m) => serde_json::to_vec(m),
        Inbound::BinMemory(m) => serde_json::to_vec(m),
        Inbound::BinsEmptied(m) => serde_json::to_vec(m),
        Inbound::Accepted(m) => serde_json::to_vec(m),
    }
}

/// Every viewable schema a recording of `kinds` can hold, for a reader that wants them up front.
pub fn all_schemas() -> Vec<ViewSchema> {
    let mut v = vec![
        ViewSchema::CompressedImage,
        ViewSchema::FrameTransform,
        ViewSchema::SceneUpdate,
        ViewSchema::Log,
    ];
    v.extend(
        MessageKind::ALL
            .into_iter()
            .filter(|k| *k != MessageKind::Frame)
            .map(ViewSchema::Json),
    );
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message as _;
    use urs_protocol::{
        encode, ArmState, ArmStatus, Assignment, ClusteringSpec, Decision, Frame, ImageEncoding,
        Method, ObjectSpec,
    };

    fn manifest() -> SessionManifest {
        SessionManifest {
            session: "s1".into(),
            cell: "c1".into(),
            created_ns: 1,
            source: "test".into(),
            bins: 2,
            seed: 7,
            clustering: ClusteringSpec::default(),
            objects: (0..3)
                .map(|id| ObjectSpec {
                    id,
                    views: 1,
                    pose: Pose {
                        x_m: 0.3 + f64::from(id) * 0.05,
                        y_m: -0.2,
                        z_m: 0.0,
                        yaw_rad: 0.0,
                    },
                    label: None,
                })
                .collect(),
            feature_space: None,
        }
    }

    fn decoded<M: urs_protocol::Message>(key: &str, m: &M) -> (Key, Inbound) {
        let bytes = encode(m).expect("encodes");
        urs_protocol::decode_keyed(key, &bytes).expect("decodes")
    }

    #[test]
    fn a_frame_becomes_a_protobuf_compressed_image_on_the_cell_camera_topic() {
        let f = Frame {
            session: "s1".into(),
            object: 2,
            view: 1,
            capture_ns: 3_000_000_007,
            encoding: ImageEncoding::Jpeg,
            width: 4,
            height: 4,
            data: vec![0xff, 0xd8, 1, 2, 3],
            roi: None,
        };
        let (key, msg) = decoded("urs/c1/session/s1/frame/w1/2/1", &f);
        let copies = Viewables::new().copies(&key, &msg, 9);
        assert_eq!(copies.len(), 1);
        assert_eq!(copies[0].topic, "/urs/c1/camera");
        assert_eq!(copies[0].schema, ViewSchema::CompressedImage);
        let img = fox::CompressedImage::decode(copies[0].data.as_slice()).expect("protobuf");
        assert_eq!(img.data, f.data);
        assert_eq!(img.format, "jpeg");
        assert_eq!(img.frame_id, "s1/object-2/view-1");
        assert_eq!(
            img.timestamp,
            Some(fox::Timestamp {
                seconds: 3,
                nanos: 7
            })
        );
    }

    #[test]
    fn a_decision_colours_the_pick_poses_of_its_manifest_by_bin() {
        let mut v = Viewables::new();
        let m = manifest();
        let (key, msg) = decoded("urs/c1/session/s1/manifest", &m);
        let copies = v.copies(&key, &msg, 1);
        let topics: Vec<_> = copies.iter().map(|c| c.topic.as_str()).collect();
        assert_eq!(topics, ["/urs/c1/manifest", "/urs/c1/scene", "/urs/c1/log"]);
        let d = Decision {
            memory: None,
            session: "s1".into(),
            cell: "c1".into(),
            method: Method::SingleView,
            clustering: ClusteringSpec::default(),
            bins: 2,
            seed: 7,
            model_sha256: "x".into(),
            features_used: 3,
            assignments: (0..3)
                .map(|object| Assignment {
                    object,
                    bin: object % 2,
                    confidence: 1.0,
                })
                .collect(),
        };
        let (key, msg) = decoded("urs/c1/session/s1/decision", &d);
        let copies = v.copies(&key, &msg, 2);
        let json: serde_json::Value = serde_json::from_slice(&copies[0].data).expect("JSON copy");
        assert_eq!(json["assignments"][1]["bin"], 1);
        let scene = copies
            .iter()
            .find(|c| c.schema == ViewSchema::SceneUpdate)
            .expect("a scene update");
        let update = fox::SceneUpdate::decode(scene.data.as_slice()).expect("protobuf");
        assert_eq!(update.entities.len(), 3);
        let e1 = &update.entities[1];
        assert_eq!(e1.id, "object-1");
        assert_eq!(e1.spheres[0].color, color(bin_color(1)));
        let x = e1.spheres[0].pose.and_then(|p| p.position).map(|p| p.x);
        assert_eq!(x, Some(0.35));
        assert_ne!(update.entities[0].spheres[0].color, e1.spheres[0].color);
    }

    #[test]
    fn an_arm_status_gives_the_tool_pose_from_the_joints() {
        let s = ArmStatus {
            session: "s1".into(),
            arm: "a1".into(),
            seq: 0,
            object: 0,
            state: ArmState::Done,
            sim_time_ms: 5,
            detail: String::new(),
            joints: [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
        };
        let (key, msg) = decoded("urs/c1/arm/a1/status", &s);
        let copies = Viewables::new().copies(&key, &msg, 3);
        let tf = copies
            .iter()
            .find(|c| c.topic == "/urs/c1/tf")
            .expect("a transform");
        let tf = fox::FrameTransform::decode(tf.data.as_slice()).expect("protobuf");
        assert_eq!(tf.child_frame_id, "a1/tool");
        let k = UrKinematics::ur5e(0.15).forward(&s.joints);
        let t = tf.translation.expect("translation");
        assert!((t.x - k[0][3]).abs() < 1e-12 && (t.z - k[2][3]).abs() < 1e-12);
        let q = tf.rotation.expect("rotation");
        let norm = q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w;
        assert!((norm - 1.0).abs() < 1e-9, "unit quaternion, got {norm}");
    }

    #[test]
    fn every_kind_has_a_json_schema_naming_its_fields() {
        for kind in MessageKind::ALL {
            let s: serde_json::Value =
                serde_json::from_str(json_schema(kind)).expect("a JSON schema");
            assert_eq!(s["title"], json_schema_name(kind).as_str());
            assert!(s["properties"].is_object(), "{kind}: {s}");
        }
        let d: serde_json::Value =
            serde_json::from_str(json_schema(MessageKind::Decision)).expect("JSON");
        assert!(d["properties"]["assignments"].is_object());
        assert!(d["required"]
            .as_array()
            .is_some_and(|r| r.iter().any(|f| f == "model_sha256")));
    }

    #[test]
    fn the_protobuf_schemas_are_foxglove_descriptor_sets_naming_their_type() {
        for s in all_schemas() {
            if s.encoding() == PROTOBUF {
                let name = s.name();
                let short = name.trim_start_matches("foxglove.");
                let data = s.data();
                assert!(
                    data.windows(short.len()).any(|w| w == short.as_bytes()),
                    "{name}"
                );
            }
        }
    }
}
