//! The messages of a sorting cell. Every type is checked after decoding ([`crate::Message::validate`]).
//!
//! Times are nanoseconds since the Unix epoch read from the sender's clock (`*_ns`), or simulated
//! milliseconds (`sim_*_ms`). Decisions hold no wall-clock time at all, so that replaying a recording
//! reproduces them bit for bit.

use std::collections::BTreeSet;
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::codec::{Message, MessageKind};
use crate::invalid::Invalid;
use crate::keys::validate_id;
use crate::limits::*;

/// A position on the table in the arm's base frame, metres, and the gripper's yaw about z.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema, Default)]
pub struct Pose {
    /// Metres along the base x axis.
    pub x_m: f64,
    /// Metres along the base y axis.
    pub y_m: f64,
    /// Metres above the base.
    pub z_m: f64,
    /// Gripper yaw about z, radians.
    pub yaw_rad: f64,
}

impl Pose {
    /// Whether every coordinate is finite.
    pub fn is_finite(&self) -> bool {
        [self.x_m, self.y_m, self.z_m, self.yaw_rad]
            .iter()
            .all(|v| v.is_finite())
    }

    /// Checks that every coordinate is finite (`what` names the pose in the error).
    pub fn check(&self, what: &'static str) -> Result<(), Invalid> {
        if self.is_finite() {
            Ok(())
        } else {
            Err(Invalid::NonFinitePose { what, pose: *self })
        }
    }
}

/// Linkage criterion of agglomerative clustering: how the distance between two clusters is
/// derived from the distances between their members. The one linkage type of urs: on the wire
/// (manifests, decisions) and in the clustering crate (`urs_cluster::Linkage` is this type).
///
/// The variants' order is the wire layout (bincode writes the variant index): never reorder.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema, Default,
)]
#[serde(rename_all = "lowercase")]
pub enum Linkage {
    /// Minimum increase of within-cluster variance (scikit-learn's default; the default of every
    /// urs clustering).
    #[default]
    Ward,
    /// Mean distance over all cross-cluster pairs (UPGMA).
    Average,
    /// Maximum distance over all cross-cluster pairs.
    Complete,
    /// Minimum distance over all cross-cluster pairs.
    Single,
}

impl Linkage {
    /// All linkages, in declaration (wire) order.
    pub const ALL: [Linkage; 4] = [
        Linkage::Ward,
        Linkage::Average,
        Linkage::Complete,
        Linkage::Single,
    ];

    /// The lowercase name used by scikit-learn, SciPy, serde, the command line and `FromStr`.
    pub fn as_str(self) -> &'static str {
        match self {
            Linkage::Ward => "ward",
            Linkage::Average => "average",
            Linkage::Complete => "complete",
            Linkage::Single => "single",
        }
    }
}

impl fmt::Display for Linkage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A linkage or method name that is not one of urs's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UnknownName {
    /// Not a linkage name.
    #[error("unknown linkage '{0}': expected one of ward, average, complete, single")]
    Linkage(String),
    /// Not a clustering method name.
    #[error("unknown clustering method '{0}': expected one of auto, single-view, mvec")]
    Method(String),
}

impl std::str::FromStr for Linkage {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Linkage::ALL
            .into_iter()
            .find(|l| l.as_str() == s)
            .ok_or_else(|| UnknownName::Linkage(s.to_string()))
    }
}

/// How a session's objects are grouped.
///
/// The variants' order is the wire layout (bincode writes the variant index): never reorder.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema, Default,
)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// MVEC when any object has more than one view, single view otherwise.
    #[default]
    Auto,
    /// One view per object (the first), agglomerative clustering.
    SingleView,
    /// Multi-view ensemble clustering.
    Mvec,
}

impl Method {
    /// All methods, in declaration (wire) order.
    pub const ALL: [Method; 3] = [Method::Auto, Method::SingleView, Method::Mvec];

    /// The command-line spelling (`auto`, `single-view`, `mvec`); [`fmt::Display`] gives the
    /// serde one (`single_view`), and `FromStr` accepts both.
    pub fn arg_name(self) -> &'static str {
        match self {
            Method::Auto => "auto",
            Method::SingleView => "single-view",
            Method::Mvec => "mvec",
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Method::Auto => "auto",
            Method::SingleView => "single_view",
            Method::Mvec => "mvec",
        })
    }
}

impl std::str::FromStr for Method {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL
            .into_iter()
            .find(|m| m.arg_name() == s || m.to_string() == s)
            .ok_or_else(|| UnknownName::Method(s.to_string()))
    }
}

/// The clustering a manifest asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ClusteringSpec {
    /// Single view, MVEC, or chosen from the views.
    pub method: Method,
    /// Linkage of each single-view clustering.
    pub linkage: Linkage,
    /// Linkage of the MVEC consensus on 1 - co-association.
    pub consensus_linkage: Linkage,
    /// MVEC partitions (N).
    pub partitions: u32,
}

impl Default for ClusteringSpec {
    /// Auto, Ward for the views and for the MVEC consensus (the command line's defaults), N = 1000.
    fn default() -> Self {
        Self {
            method: Method::Auto,
            linkage: Linkage::Ward,
            consensus_linkage: Linkage::Ward,
            partitions: 1000,
        }
    }
}

/// One object of a session: how many views it has and where the arm picks it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ObjectSpec {
    /// Object number, unique in the session.
    pub id: u32,
    /// Number of views (frames) of this object: view numbers 0..views.
    pub views: u32,
    /// Where the gripper picks it.
    pub pose: Pose,
    /// The true class when known (bundled samples, evaluation); never used to decide.
    pub label: Option<String>,
}

/// The start of a sorting session: published by camera-edge before its frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SessionManifest {
    /// Session id, unique in the cell.
    pub session: String,
    /// Cell id.
    pub cell: String,
    /// When the session was opened (camera-edge's clock).
    pub created_ns: u64,
    /// Where the views come from (a folder, a camera, a sample).
    pub source: String,
    /// Number of bins k.
    pub bins: u32,
    /// Seed of every random choice made for this session.
    pub seed: u64,
    /// The clustering to run.
    pub clustering: ClusteringSpec,
    /// The objects, ordered by id.
    pub objects: Vec<ObjectSpec>,
    /// The feature space every feature of the session must be in (camera-edge's configuration);
    /// `None`: not declared, camera-edge takes the space of the first answer it accepts. On the
    /// wire a trailer after the fields above, present only when `Some`: a manifest without one
    /// keeps the bytes it always had, and recordings made before it existed decode as `None`.
    #[serde(default)]
    pub feature_space: Option<FeatureSpace>,
}

/// A session's feature space, as its manifest declares it: the model id with the worker's recipe
/// (what [`Features::model_id`] carries), and optionally the model file's hash and the
/// dimension. A vector of another space is not an answer for the session.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FeatureSpace {
    /// Model id and recipe (`efficientnet_lite2+flip+sqrt+l2`), compared exactly.
    pub model_id: String,
    /// sha256 of the model file, hex; `None`: any file of that id.
    pub model_sha256: Option<String>,
    /// Dimension; `None`: the model's, whatever it is.
    pub dim: Option<u32>,
}

impl FeatureSpace {
    /// Whether `f` is in this space.
    pub fn holds(&self, f: &Features) -> bool {
        f.model_id == self.model_id
            && self
                .model_sha256
                .as_ref()
                .is_none_or(|sha| *sha == f.model_sha256)
            && self.dim.is_none_or(|dim| dim as usize == f.values.len())
    }

    /// Whether `other` (every part named, as [`FeatureSpace::of`] gives it) is in this space:
    /// the parts this one names are equal.
    pub fn admits(&self, other: &FeatureSpace) -> bool {
        other.model_id == self.model_id
            && self
                .model_sha256
                .as_ref()
                .is_none_or(|sha| other.model_sha256.as_ref() == Some(sha))
            && self.dim.is_none_or(|dim| other.dim == Some(dim))
    }

    /// The space `f` is in, every part of it named.
    pub fn of(f: &Features) -> Self {
        FeatureSpace {
            model_id: f.model_id.clone(),
            model_sha256: Some(f.model_sha256.clone()),
            dim: Some(f.values.len() as u32),
        }
    }

    /// Checks its parts (ids, hash text, dimension bounds).
    pub fn validate(&self) -> Result<(), Invalid> {
        check_model_id(&self.model_id)?;
        if let Some(sha) = &self.model_sha256 {
            check_text("model sha256", sha)?;
        }
        if let Some(dim) = self.dim {
            if dim == 0 || dim as usize > MAX_FEATURE_DIM {
                return Err(Invalid::Dimension { dim: dim as usize });
            }
        }
        Ok(())
    }
}

impl std::fmt::Display for FeatureSpace {
    /// `model_id`, then `@sha256` and `/dim` where named.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.model_id)?;
        if let Some(sha) = &self.model_sha256 {
            write!(f, "@{sha}")?;
        }
        if let Some(dim) = self.dim {
            write!(f, "/{dim}")?;
        }
        Ok(())
    }
}

/// Appends an optional trailing field: nothing for `None`, so a message without it keeps the
/// bytes it had before the field existed; `Some(value)` otherwise.
fn encode_trailer<T: Serialize>(
    value: Option<&T>,
    out: &mut Vec<u8>,
) -> Result<(), bincode::error::EncodeError> {
    if let Some(value) = value {
        bincode::serde::encode_into_std_write(Some(value), out, crate::codec::bincode_config())?;
    }
    Ok(())
}

/// Reads the trailer [`encode_trailer`] wrote after `body[..*used]`, if any, moving `used` past
/// it. It is only ever written as `Some`: a `None` there is left unread, to be refused as
/// trailing bytes (one value, one encoding).
fn decode_trailer<T: serde::de::DeserializeOwned>(
    body: &[u8],
    used: &mut usize,
) -> Result<Option<T>, bincode::error::DecodeError> {
    let Some(rest) = body.get(*used..).filter(|r| !r.is_empty()) else {
        return Ok(None);
    };
    let (value, more): (Option<T>, usize) =
        bincode::serde::decode_from_slice(rest, crate::codec::bincode_config())?;
    if value.is_some() {
        *used += more;
    }
    Ok(value)
}

/// The wire fields of a [`SessionManifest`] before its feature-space trailer.
#[derive(Serialize)]
struct ManifestFields<'a> {
    session: &'a str,
    cell: &'a str,
    created_ns: u64,
    source: &'a str,
    bins: u32,
    seed: u64,
    clustering: ClusteringSpec,
    objects: &'a [ObjectSpec],
}

/// [`ManifestFields`], decoded.
#[derive(Deserialize)]
struct OwnedManifestFields {
    session: String,
    cell: String,
    created_ns: u64,
    source: String,
    bins: u32,
    seed: u64,
    clustering: ClusteringSpec,
    objects: Vec<ObjectSpec>,
}

impl SessionManifest {
    /// Total number of frames the session will carry.
    pub fn frame_count(&self) -> usize {
        self.objects.iter().map(|o| o.views as usize).sum()
    }

    /// The object with this id.
    pub fn object(&self, id: u32) -> Option<&ObjectSpec> {
        self.objects.iter().find(|o| o.id == id)
    }

    /// The method actually run: `Auto` resolved from the views.
    pub fn resolved_method(&self) -> Method {
        match self.clustering.method {
            Method::Auto if self.objects.iter().any(|o| o.views > 1) => Method::Mvec,
            Method::Auto => Method::SingleView,
            m => m,
        }
    }
}

fn check_text(what: &'static str, text: &str) -> Result<(), Invalid> {
    if text.len() > MAX_TEXT_LEN {
        Err(Invalid::TextTooLong {
            what,
            len: text.len(),
        })
    } else {
        Ok(())
    }
}

fn check_id(what: &'static str, id: &str) -> Result<(), Invalid> {
    Ok(validate_id(what, id)?)
}

/// A model id, then the `+`-separated steps of the worker's recipe
/// (`efficientnet_lite2+flip+sqrt+l2`).
fn check_model_id(model_id: &str) -> Result<(), Invalid> {
    for part in model_id.splitn(8, '+') {
        check_id("model id", part)?;
    }
    Ok(())
}

impl Message for SessionManifest {
    const KIND: MessageKind = MessageKind::Manifest;

    fn encode_body(&self, out: &mut Vec<u8>) -> Result<(), bincode::error::EncodeError> {
        let config = crate::codec::bincode_config();
        let fields = ManifestFields {
            session: &self.session,
            cell: &self.cell,
            created_ns: self.created_ns,
            source: &self.source,
            bins: self.bins,
            seed: self.seed,
            clustering: self.clustering,
            objects: &self.objects,
        };
        bincode::serde::encode_into_std_write(&fields, out, config)?;
        encode_trailer(self.feature_space.as_ref(), out)
    }

    fn decode_body(body: &[u8]) -> Result<(Self, usize), bincode::error::DecodeError> {
        let config = crate::codec::bincode_config();
        let (f, mut used): (OwnedManifestFields, usize) =
            bincode::serde::decode_from_slice(body, config)?;
        let mut manifest = SessionManifest {
            session: f.session,
            cell: f.cell,
            created_ns: f.created_ns,
            source: f.source,
            bins: f.bins,
            seed: f.seed,
            clustering: f.clustering,
            objects: f.objects,
            feature_space: None,
        };
        manifest.feature_space = decode_trailer(body, &mut used)?;
        Ok((manifest, used))
    }

    fn validate(&self) -> Result<(), Invalid> {
        if let Some(space) = &self.feature_space {
            space.validate()?;
        }
        check_id("session", &self.session)?;
        check_id("cell", &self.cell)?;
        check_text("source", &self.source)?;
        if self.objects.is_empty() || self.objects.len() > MAX_OBJECTS {
            return Err(Invalid::ObjectCount {
                count: self.objects.len(),
            });
        }
        if self.bins == 0 || self.bins > MAX_BINS {
            return Err(Invalid::ManifestBins {
                bins: self.bins,
                objects: self.objects.len(),
            });
        }
        if self.clustering.partitions == 0 || self.clustering.partitions > MAX_PARTITIONS {
            return Err(Invalid::Partitions {
                partitions: self.clustering.partitions,
            });
        }
        let mut ids = BTreeSet::new();
        for o in &self.objects {
            if !ids.insert(o.id) {
                return Err(Invalid::DuplicateObject { object: o.id });
            }
            if o.views == 0 || o.views > MAX_VIEWS {
                return Err(Invalid::ViewCount {
                    object: o.id,
                    views: o.views,
                });
            }
            if !o.pose.is_finite() {
                return Err(Invalid::NonFiniteObjectPose {
                    object: o.id,
                    pose: o.pose,
                });
            }
            if let Some(label) = &o.label {
                check_text("label", label)?;
            }
        }
        Ok(())
    }
}

/// How the bytes of a frame are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum ImageEncoding {
    /// JPEG (baseline or progressive).
    Jpeg,
    /// PNG.
    Png,
}

impl ImageEncoding {
    /// MIME-less short name, as Foxglove's CompressedImage `format` expects.
    pub fn as_str(self) -> &'static str {
        match self {
            ImageEncoding::Jpeg => "jpeg",
            ImageEncoding::Png => "png",
        }
    }
}

/// One view of one object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Frame {
    /// Session id.
    pub session: String,
    /// Object id.
    pub object: u32,
    /// View number, 0-based.
    pub view: u32,
    /// Capture time (camera-edge's clock).
    pub capture_ns: u64,
    /// Encoding of `data`.
    pub encoding: ImageEncoding,
    /// Width as the camera reports it.
    pub width: u32,
    /// Height as the camera reports it.
    pub height: u32,
    /// The encoded image.
    #[serde(with = "serde_bytes")]
    #[schemars(with = "Vec<u8>")]
    pub data: Vec<u8>,
    /// The object's region in the image, as camera-edge's localisation found it: workers embed
    /// only this region. `None`: the whole image.
    pub roi: Option<Roi>,
}

/// A rectangle of an image, pixels: left, top, width, height.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Roi {
    /// Left column.
    pub x: u32,
    /// Top row.
    pub y: u32,
    /// Width, at least 1.
    pub width: u32,
    /// Height, at least 1.
    pub height: u32,
}

impl Roi {
    /// Whether the region is non-empty and lies inside a `width` x `height` image.
    pub fn fits(&self, width: u32, height: u32) -> bool {
        self.width > 0
            && self.height > 0
            && u64::from(self.x) + u64::from(self.width) <= u64::from(width)
            && u64::from(self.y) + u64::from(self.height) <= u64::from(height)
    }
}

impl Message for Frame {
    const KIND: MessageKind = MessageKind::Frame;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        if self.data.is_empty() || self.data.len() > MAX_IMAGE_BYTES {
            return Err(Invalid::ImageBytes {
                len: self.data.len(),
            });
        }
        if self.width == 0
            || self.height == 0
            || self.width > MAX_IMAGE_SIDE
            || self.height > MAX_IMAGE_SIDE
        {
            return Err(Invalid::ImageSize {
                width: self.width,
                height: self.height,
            });
        }
        if let Some(r) = self.roi {
            if !r.fits(self.width, self.height) {
                return Err(Invalid::RoiOutside {
                    roi: r,
                    width: self.width,
                    height: self.height,
                });
            }
        }
        Ok(())
    }
}

/// The feature vector of one view, computed by an inference worker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Features {
    /// Session id.
    pub session: String,
    /// Object id.
    pub object: u32,
    /// View number.
    pub view: u32,
    /// Feature space: the model id, then the worker's recipe (`efficientnet_lite2+flip+sqrt+l2`).
    pub model_id: String,
    /// sha256 of the model file, hex.
    pub model_sha256: String,
    /// Dimension; equals `values.len()`.
    pub dim: u32,
    /// The features.
    pub values: Vec<f32>,
    /// The worker that computed them.
    pub worker: String,
    /// Capture time of the frame they come from.
    pub capture_ns: u64,
    /// Decode + preprocess + inference time on the worker, microseconds.
    pub compute_us: u64,
}

impl Message for Features {
    const KIND: MessageKind = MessageKind::Features;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_model_id(&self.model_id)?;
        check_id("worker", &self.worker)?;
        check_text("model sha256", &self.model_sha256)?;
        if self.dim as usize != self.values.len() {
            return Err(Invalid::DimMismatch {
                dim: self.dim,
                values: self.values.len(),
            });
        }
        if self.values.is_empty() || self.values.len() > MAX_FEATURE_DIM {
            return Err(Invalid::Dimension {
                dim: self.values.len(),
            });
        }
        if let Some((index, &value)) = self.values.iter().enumerate().find(|(_, v)| !v.is_finite())
        {
            return Err(Invalid::NonFiniteValue { index, value });
        }
        Ok(())
    }
}

/// The bin chosen for one object.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Assignment {
    /// Object id.
    pub object: u32,
    /// Bin number, 0-based.
    pub bin: u32,
    /// Mean co-association with the other members of its cluster (1.0 for single view).
    pub confidence: f64,
}

/// The decision of a session: the bin of every object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Decision {
    /// Session id.
    pub session: String,
    /// Cell id.
    pub cell: String,
    /// The method that was run (never `Auto`).
    pub method: Method,
    /// The clustering parameters used.
    pub clustering: ClusteringSpec,
    /// Number of bins.
    pub bins: u32,
    /// Seed used.
    pub seed: u64,
    /// Model hash of the features used (all features of a session must come from one model).
    pub model_sha256: String,
    /// Number of feature vectors used.
    pub features_used: u32,
    /// One assignment per object, ordered by object id.
    pub assignments: Vec<Assignment>,
    /// The version of the cell's bin memory the session was decided with; `None` when the memory
    /// is off (each session on its own, the paper's protocol). On the wire a trailer after the
    /// fields above, present only when `Some`: a decision without memory keeps the bytes it always
    /// had, and recordings made before the memory existed decode as `None`.
    #[serde(default)]
    pub memory: Option<MemoryRef>,
}

/// The wire fields of a [`Decision`] before its memory trailer (its layout since format 2).
#[derive(Serialize)]
struct DecisionFields<'a> {
    session: &'a str,
    cell: &'a str,
    method: Method,
    clustering: ClusteringSpec,
    bins: u32,
    seed: u64,
    model_sha256: &'a str,
    features_used: u32,
    assignments: &'a [Assignment],
}

/// [`DecisionFields`], decoded.
#[derive(Deserialize)]
struct OwnedDecisionFields {
    session: String,
    cell: String,
    method: Method,
    clustering: ClusteringSpec,
    bins: u32,
    seed: u64,
    model_sha256: String,
    features_used: u32,
    assignments: Vec<Assignment>,
}

/// A version of a cell's bin memory, as a decision names it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct MemoryRef {
    /// Version: 0 is the empty memory, each applied session and each emptied bin adds one.
    pub version: u64,
    /// SHA-256 (hex) of the memory's canonical encoding at that version.
    pub digest: String,
}

impl Message for Decision {
    const KIND: MessageKind = MessageKind::Decision;

    fn encode_body(&self, out: &mut Vec<u8>) -> Result<(), bincode::error::EncodeError> {
        let config = crate::codec::bincode_config();
        let fields = DecisionFields {
            session: &self.session,
            cell: &self.cell,
            method: self.method,
            clustering: self.clustering,
            bins: self.bins,
            seed: self.seed,
            model_sha256: &self.model_sha256,
            features_used: self.features_used,
            assignments: &self.assignments,
        };
        bincode::serde::encode_into_std_write(&fields, out, config)?;
        encode_trailer(self.memory.as_ref(), out)
    }

    fn decode_body(body: &[u8]) -> Result<(Self, usize), bincode::error::DecodeError> {
        let config = crate::codec::bincode_config();
        let (f, mut used): (OwnedDecisionFields, usize) =
            bincode::serde::decode_from_slice(body, config)?;
        let mut decision = Decision {
            session: f.session,
            cell: f.cell,
            method: f.method,
            clustering: f.clustering,
            bins: f.bins,
            seed: f.seed,
            model_sha256: f.model_sha256,
            features_used: f.features_used,
            assignments: f.assignments,
            memory: None,
        };
        decision.memory = decode_trailer(body, &mut used)?;
        Ok((decision, used))
    }

    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_id("cell", &self.cell)?;
        check_text("model sha256", &self.model_sha256)?;
        if let Some(memory) = &self.memory {
            check_text("memory digest", &memory.digest)?;
        }
        if self.bins == 0 || self.bins > MAX_BINS {
            return Err(Invalid::DecisionBins { bins: self.bins });
        }
        if self.assignments.is_empty() || self.assignments.len() > MAX_OBJECTS {
            return Err(Invalid::AssignmentCount {
                count: self.assignments.len(),
            });
        }
        let mut seen = BTreeSet::new();
        for a in &self.assignments {
            if !seen.insert(a.object) {
                return Err(Invalid::DuplicateAssignment { object: a.object });
            }
            if a.bin >= self.bins {
                return Err(Invalid::BinOutOfRange {
                    object: a.object,
                    bin: a.bin,
                    bins: self.bins,
                });
            }
            if !(0.0..=1.0).contains(&a.confidence) {
                return Err(Invalid::Confidence {
                    object: a.object,
                    confidence: a.confidence,
                });
            }
        }
        Ok(())
    }
}

/// Why a session failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// Not every frame's features arrived in time.
    Timeout,
    /// Input that cannot be used (wrong dimensions, mixed models, a bad manifest).
    InvalidInput,
    /// The clustering itself failed.
    ClusteringFailed,
    /// The arm refused or failed a motion.
    ArmFailed,
    /// Two different manifests were published under the session's id while it was open (a
    /// forged or a broken camera-edge): the session fails in every node, and no node executes it.
    /// Last in the list: older recordings (variant indices 0 to 3) still decode.
    ConflictingManifest,
}

/// A (object, view) pair.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    schemars::JsonSchema,
)]
pub struct ViewRef {
    /// Object id.
    pub object: u32,
    /// View number.
    pub view: u32,
}

/// A session that could not be completed, published so that it is recorded and visible.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SessionError {
    /// Session id.
    pub session: String,
    /// Cell id.
    pub cell: String,
    /// The node that gave up (`consensus`, `arm-bridge`, ...).
    pub stage: String,
    /// The kind of failure.
    pub code: ErrorCode,
    /// Human-readable reason.
    pub reason: String,
    /// Views whose features never arrived (for timeouts).
    pub missing: Vec<ViewRef>,
}

/// The start of the reason of a [`SessionError`] with which consensus refuses a manifest reusing
/// the id of a finished session, followed by that manifest's `created_ns`: see
/// [`SessionError::refused_reuse`].
pub const REUSED_ID_PREFIX: &str = "session id reused: refused the manifest created_ns ";

impl SessionError {
    /// The `created_ns` of the manifest this error refuses for reusing a finished session's id,
    /// or `None` when it is not such a refusal (then it fails the session).
    ///
    /// Session ids are unique per cell. A manifest under the id of a session consensus already
    /// decided or failed is refused with an error on that id's error key, seen by every node,
    /// which must not end the first session: a node that holds a manifest of this id compares
    /// its `created_ns` with the one returned here; only the refused manifest's session is
    /// failed, and the arm-bridge still executes the first one. The one rule every node applies.
    pub fn refused_reuse(&self) -> Option<u64> {
        if self.stage != "consensus" || self.code != ErrorCode::InvalidInput {
            return None;
        }
        let rest = self.reason.strip_prefix(REUSED_ID_PREFIX)?;
        let digits = rest.split(|c: char| !c.is_ascii_digit()).next()?;
        digits.parse().ok()
    }

    /// Whether this error fails the session of a manifest created at `created_ns` (every error
    /// does, except a reuse refusal of another manifest: see [`SessionError::refused_reuse`]).
    /// With `created_ns` unknown (`None`), a reuse refusal fails nothing.
    pub fn fails(&self, created_ns: Option<u64>) -> bool {
        match self.refused_reuse() {
            None => true,
            Some(refused) => Some(refused) == created_ns,
        }
    }
}

impl Message for SessionError {
    const KIND: MessageKind = MessageKind::SessionError;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_id("cell", &self.cell)?;
        check_id("stage", &self.stage)?;
        check_text("reason", &self.reason)?;
        if self.missing.len() > MAX_OBJECTS * MAX_VIEWS as usize {
            return Err(Invalid::MissingViews {
                count: self.missing.len(),
            });
        }
        Ok(())
    }
}

/// One pick-and-place motion the arm-bridge orders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ArmCommand {
    /// Session id.
    pub session: String,
    /// Arm id.
    pub arm: String,
    /// Order of this command in the session, 0-based.
    pub seq: u32,
    /// Object to move.
    pub object: u32,
    /// Destination bin.
    pub bin: u32,
    /// Where the object is picked.
    pub pick: Pose,
    /// Where it is released (above the bin).
    pub place: Pose,
    /// Joint targets of the planned moves, radians, in order (approach, descend, lift, travel,
    /// retreat): what the arm is told to do, so a recording shows it.
    pub joints: Vec<[f64; 6]>,
    /// Planned duration of the whole pick and place, milliseconds.
    pub motion_ms: u64,
}

/// Most joint targets one command may carry.
pub const MAX_COMMAND_WAYPOINTS: usize = 16;

impl Message for ArmCommand {
    const KIND: MessageKind = MessageKind::ArmCommand;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_id("arm", &self.arm)?;
        self.pick.check("pick pose")?;
        self.place.check("place pose")?;
        if self.joints.len() > MAX_COMMAND_WAYPOINTS {
            return Err(Invalid::Waypoints {
                count: self.joints.len(),
            });
        }
        if self.joints.iter().flatten().any(|q| !q.is_finite()) {
            return Err(Invalid::NonFiniteJoint {
                what: "joint target",
            });
        }
        Ok(())
    }
}

/// Progress of an arm command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ArmState {
    /// Accepted and started.
    Started,
    /// The object is in the gripper.
    Picked,
    /// The object is in its bin.
    Done,
    /// Refused before any motion (e.g. a pose out of reach).
    Rejected,
    /// Failed during motion.
    Failed,
    /// Every command of the session is done.
    SessionComplete,
    /// The emergency stop was engaged: motion halted, commands refused until a reset.
    EmergencyStop,
    /// The emergency stop was reset: commands are accepted again.
    Reset,
}

/// A status report of the arm, one per step of a command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ArmStatus {
    /// Session id.
    pub session: String,
    /// Arm id.
    pub arm: String,
    /// Sequence number of the command this is about.
    pub seq: u32,
    /// Object id.
    pub object: u32,
    /// State reached.
    pub state: ArmState,
    /// Simulated (or controller) time since the session's first motion, milliseconds.
    pub sim_time_ms: u64,
    /// Free text (why it was rejected, ...).
    pub detail: String,
    /// Joint angles of the arm when the report was made, radians.
    pub joints: [f64; 6],
}

/// The start of the `detail` of a `failed` [`ArmStatus`] with which an arm-bridge gives up a
/// session it had accepted, because a [`SessionError`] failed it while it executed (stopped at
/// rest between two commands; the rest not executed). Final for the session, unlike a `failed`
/// command (which resumes after a reset or a restart): see [`ArmStatus::abandoned`].
pub const ABANDONED_PREFIX: &str = "session failed: ";

/// The start of the `detail` of a `rejected` [`ArmStatus`] whose pick was refused because its
/// bin was full (the arm-bridge's `--bin-capacity`, counted in its journal since the operator
/// last emptied the bin): see [`ArmStatus::bin_full`].
pub const BIN_FULL_PREFIX: &str = "bin full: ";

impl ArmStatus {
    /// Whether this status is an arm-bridge giving up its session for good (`failed`, detail
    /// starting with [`ABANDONED_PREFIX`]).
    pub fn abandoned(&self) -> bool {
        self.state == ArmState::Failed && self.detail.starts_with(ABANDONED_PREFIX)
    }

    /// Whether this status is a pick refused because its bin was full (`rejected`, detail
    /// starting with [`BIN_FULL_PREFIX`]).
    pub fn bin_full(&self) -> bool {
        self.state == ArmState::Rejected && self.detail.starts_with(BIN_FULL_PREFIX)
    }
}

impl Message for ArmStatus {
    const KIND: MessageKind = MessageKind::ArmStatus;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_id("arm", &self.arm)?;
        if self.joints.iter().any(|q| !q.is_finite()) {
            return Err(Invalid::NonFiniteJoint {
                what: "joint angle",
            });
        }
        check_text("detail", &self.detail)
    }
}

/// The emergency stop of an arm: `engaged` halts motion at once and refuses commands until a
/// message with `engaged: false` resets it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct EStop {
    /// Arm id.
    pub arm: String,
    /// True to stop, false to reset.
    pub engaged: bool,
    /// Who or what pressed it, and why.
    pub reason: String,
    /// When it was sent, nanoseconds since the Unix epoch.
    pub sent_ns: u64,
}

impl Message for EStop {
    const KIND: MessageKind = MessageKind::EStop;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("arm", &self.arm)?;
        check_text("reason", &self.reason)
    }
}

/// Asks the arm to take a camera it carries to a viewpoint (arm-mounted capture plan): a query
/// from camera-edge on `urs/<cell>/arm/<arm>/view`, answered by a [`ViewReply`] once the arm is
/// there, at rest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ViewRequest {
    /// Session the view is for.
    pub session: String,
    /// Arm id.
    pub arm: String,
    /// Object the view is of.
    pub object: u32,
    /// View number.
    pub view: u32,
    /// Where the camera (the tool) must be: position in the base frame, looking straight down,
    /// turned by `yaw_rad`.
    pub camera: Pose,
}

impl Message for ViewRequest {
    const KIND: MessageKind = MessageKind::ViewRequest;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_id("arm", &self.arm)?;
        self.camera.check("camera pose")
    }
}

/// The arm's answer to a [`ViewRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ViewReply {
    /// Session of the request.
    pub session: String,
    /// Arm id.
    pub arm: String,
    /// Object of the request.
    pub object: u32,
    /// View of the request.
    pub view: u32,
    /// The arm is at the viewpoint, at rest: the camera may capture.
    pub reached: bool,
    /// Why not, when it is not.
    pub reason: String,
    /// Joint angles at the end of the move.
    pub joints: [f64; 6],
    /// Duration of the move, milliseconds.
    pub motion_ms: u64,
}

impl Message for ViewReply {
    const KIND: MessageKind = MessageKind::ViewReply;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_id("arm", &self.arm)?;
        check_text("reason", &self.reason)?;
        if self.joints.iter().any(|j| !j.is_finite()) {
            return Err(Invalid::NonFiniteJoint {
                what: "joint angle",
            });
        }
        Ok(())
    }
}

/// A frame a worker could not turn into features (a corrupt image, an unsupported encoding).
/// It acknowledges the frame, so it is not re-dispatched, and lets consensus decide without it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FrameRejected {
    /// Session id.
    pub session: String,
    /// Object id.
    pub object: u32,
    /// View number.
    pub view: u32,
    /// The worker that rejected it.
    pub worker: String,
    /// Why.
    pub reason: String,
}

impl Message for FrameRejected {
    const KIND: MessageKind = MessageKind::FrameRejected;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_id("worker", &self.worker)?;
        check_text("reason", &self.reason)
    }
}

/// The one answer camera-edge took for a view: the features or the rejection of `worker`, a worker
/// it sent that view's frame to. Published by camera-edge when it acknowledges the frame, and
/// served with the session's state; consensus uses a view's features only from the worker named
/// here, so a worker certificate cannot answer for views it was never sent (issue 14).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ViewAccepted {
    /// Session id.
    pub session: String,
    /// Object id.
    pub object: u32,
    /// View number.
    pub view: u32,
    /// The worker whose answer was taken (the worker segment of its features or rejection key).
    pub worker: String,
    /// The answer taken was a rejection ([`FrameRejected`]): the view is decided without it.
    pub rejected: bool,
}

impl Message for ViewAccepted {
    const KIND: MessageKind = MessageKind::Accepted;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("session", &self.session)?;
        check_id("worker", &self.worker)
    }
}

/// The effective configuration of a node, published once when it starts (and recorded), so that
/// `urs verify` re-runs a recording with what the cell really ran, not with today's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct NodeConfig {
    /// Cell id.
    pub cell: String,
    /// Role (`consensus`, `arm-bridge`, `inference-worker`, `camera-edge`, `recorder`).
    pub role: String,
    /// Node id within its role.
    pub id: String,
    /// When the node started, nanoseconds since the Unix epoch.
    pub started_ns: u64,
    /// The urs version that ran it.
    pub version: String,
    /// The node's configuration as JSON (its serde configuration struct, every default filled in).
    pub config_json: String,
}

impl Message for NodeConfig {
    const KIND: MessageKind = MessageKind::NodeConfig;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("cell", &self.cell)?;
        check_id("role", &self.role)?;
        check_id("node id", &self.id)?;
        check_text("version", &self.version)?;
        if self.config_json.len() > crate::limits::MAX_CONFIG_JSON_BYTES {
            return Err(Invalid::ConfigTooLarge {
                len: self.config_json.len(),
            });
        }
        Ok(())
    }
}

/// Items of the bin memory's centroids a [`BinMemoryState`] may carry (bins x dimensions).
pub const MAX_MEMORY_CENTROID_VALUES: usize = 2 * 1024 * 1024;
/// Session ids a [`BinSummary`] lists at most.
pub const MAX_BIN_SESSIONS: usize = 64;

/// Why the bin memory has a new version.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum MemoryCause {
    /// A decided session was remembered; it was decided with version `used_version`.
    Session {
        /// The session.
        session: String,
        /// The version its decision used (this one minus one).
        used_version: u64,
    },
    /// The operator emptied a bin (`None`: all of them).
    Emptied {
        /// The bin.
        bin: Option<u32>,
        /// The event's id ([`BinsEmptied::event`]).
        event: String,
    },
    /// No change: the memory as a (re)started consensus holds it, published once at start.
    Restored,
    /// Objects of a remembered session that the arm did not place (rejected, or left when it
    /// gave the session up) were forgotten: the bins they were given lost them.
    Unplaced {
        /// The session.
        session: String,
        /// Their object ids, ascending.
        objects: Vec<u32>,
    },
}

/// What one bin holds, as published: enough to decide against it (its centroid and how many
/// items it stands for) and to show it (`urs bins`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BinSummary {
    /// Objects placed since the bin was last emptied.
    pub placed: u64,
    /// Items the memory keeps for it (at most its capacity).
    pub items: u32,
    /// The last sessions that placed something here, oldest first (at most [`MAX_BIN_SESSIONS`]).
    pub sessions: Vec<String>,
    /// Mean of the kept items' feature vectors (empty for an empty bin).
    pub centroid: Vec<f32>,
}

/// A version of a cell's bin memory, published by consensus on `urs/<cell>/bins/memory` after
/// every change (and once at start), so that it is recorded: `urs verify` decides a recorded
/// session against the version its decision names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BinMemoryState {
    /// Cell id.
    pub cell: String,
    /// Version (see [`MemoryRef::version`]).
    pub version: u64,
    /// SHA-256 (hex) of the full memory's canonical encoding ([`MemoryRef::digest`]).
    pub digest: String,
    /// What made this version.
    pub cause: MemoryCause,
    /// Model of the remembered features (empty while nothing is remembered).
    pub model_sha256: String,
    /// Items kept per bin at most.
    pub capacity: u32,
    /// Seed of the reservoir.
    pub seed: u64,
    /// One entry per bin.
    pub bins: Vec<BinSummary>,
}

impl Message for BinMemoryState {
    const KIND: MessageKind = MessageKind::BinMemory;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("cell", &self.cell)?;
        check_text("memory digest", &self.digest)?;
        check_text("model sha256", &self.model_sha256)?;
        match &self.cause {
            MemoryCause::Session { session, .. } => check_id("session", session)?,
            MemoryCause::Emptied { event, bin } => {
                check_id("event", event)?;
                if bin.is_some_and(|b| b as usize >= self.bins.len()) {
                    return Err(Invalid::MemoryBins {
                        bins: self.bins.len(),
                    });
                }
            }
            MemoryCause::Restored => {}
            MemoryCause::Unplaced { session, objects } => {
                check_id("session", session)?;
                if objects.len() > MAX_OBJECTS {
                    return Err(Invalid::ObjectCount {
                        count: objects.len(),
                    });
                }
            }
        }
        if self.bins.is_empty() || self.bins.len() > MAX_BINS as usize {
            return Err(Invalid::MemoryBins {
                bins: self.bins.len(),
            });
        }
        let mut dim = None;
        let mut values = 0usize;
        for (bin, b) in self.bins.iter().enumerate() {
            if b.sessions.len() > MAX_BIN_SESSIONS {
                return Err(Invalid::MemorySessions {
                    bin,
                    sessions: b.sessions.len(),
                });
            }
            for s in &b.sessions {
                check_id("session", s)?;
            }
            if b.centroid.is_empty() != (b.items == 0) {
                return Err(Invalid::MemoryCentroid {
                    bin,
                    dim: b.centroid.len(),
                });
            }
            if b.centroid.is_empty() {
                continue;
            }
            if *dim.get_or_insert(b.centroid.len()) != b.centroid.len()
                || b.centroid.len() > MAX_FEATURE_DIM
            {
                return Err(Invalid::MemoryCentroid {
                    bin,
                    dim: b.centroid.len(),
                });
            }
            if let Some((index, value)) =
                b.centroid.iter().enumerate().find(|(_, v)| !v.is_finite())
            {
                return Err(Invalid::NonFiniteValue {
                    index,
                    value: *value,
                });
            }
            values += b.centroid.len();
        }
        if values > MAX_MEMORY_CENTROID_VALUES {
            return Err(Invalid::MemoryTooLarge { values });
        }
        Ok(())
    }
}

/// The operator emptied one bin, or all of them: published on `urs/<cell>/bins/empty/<bin|all>`
/// (`urs bins empty`, the operator's role only under the ACL). Consensus forgets what the bin
/// held (a new memory version).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BinsEmptied {
    /// Cell id.
    pub cell: String,
    /// The bin, or `None` for every bin.
    pub bin: Option<u32>,
    /// A unique id of this event (the same event received twice is applied once).
    pub event: String,
    /// Who emptied it (free text: an operator's name or station).
    pub operator: String,
    /// When, nanoseconds since the Unix epoch.
    pub created_ns: u64,
}

impl Message for BinsEmptied {
    const KIND: MessageKind = MessageKind::BinsEmptied;
    fn validate(&self) -> Result<(), Invalid> {
        check_id("cell", &self.cell)?;
        check_id("event", &self.event)?;
        check_text("operator", &self.operator)?;
        if self.bin.is_some_and(|b| b >= MAX_BINS) {
            return Err(Invalid::DecisionBins {
                bins: self.bin.unwrap_or_default(),
            });
        }
        Ok(())
    }
}
