//! What `urs eval` reports: per condition, per brightness level, per dataset, and the
//! co-association heatmap.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use urs_cluster::{Linkage, MvecResult};
use urs_embed::Crop;

use crate::features;
use crate::protocol::{MvecStats, Scores, SingleViewStats};

/// The model of a report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// Manifest id.
    pub name: String,
    /// sha256 of the ONNX file.
    pub sha256: String,
    /// Side of the square input.
    pub input_size: u32,
    /// Length of a feature vector.
    pub feature_dim: usize,
}

/// The settings a report was made with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Single-view linkage.
    pub linkage: Linkage,
    /// MVEC consensus linkage.
    pub consensus_linkage: Linkage,
    /// Preprocessing crop.
    pub crop: Crop,
    /// Test-time flip averaging.
    pub flip: bool,
    /// Object crop from camera-edge's localisation.
    #[serde(default)]
    pub locate: Option<features::LocateWith>,
    /// Power-normalised features (signed square root).
    #[serde(default)]
    pub sqrt: bool,
    /// L2-normalised features.
    pub l2: bool,
    /// Single-view problems.
    pub problems: usize,
    /// MVEC partitions.
    pub partitions: usize,
    /// MVEC seeds.
    pub seeds: usize,
    /// Base seed.
    pub seed: u64,
    /// KMeans restarts, when KMeans ran.
    pub kmeans_n_init: Option<usize>,
}

/// Results on one condition of the tool layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionReport {
    /// Objects.
    pub objects: usize,
    /// Images.
    pub views: usize,
    /// Bins k.
    pub k: usize,
    /// The single-view protocol with agglomerative clustering.
    pub single_view: SingleViewStats,
    /// MVEC.
    pub mvec: MvecStats,
    /// The single-view protocol with KMeans.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub single_view_kmeans: Option<SingleViewStats>,
    /// One clustering of the fused views.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fused: Option<Scores>,
    /// The stream study (`--stream`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stream: Option<crate::stream::StreamStats>,
}

/// One level of the brightness study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BrightnessLevel {
    /// Level name (`very_dark` .. `very_bright`).
    pub name: String,
    /// Factor on RGB.
    pub factor: f32,
    /// Single-view protocol.
    pub single_view: SingleViewStats,
    /// MVEC.
    pub mvec: MvecStats,
}

/// The brightness study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BrightnessReport {
    /// The condition it ran on.
    pub condition: String,
    /// The levels, darkest first.
    pub levels: Vec<BrightnessLevel>,
}

/// Report of the tool layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ToolReport {
    /// Dataset folder.
    pub dataset: String,
    /// Always `tool`.
    pub layout: String,
    /// The model.
    pub model: ModelInfo,
    /// Settings.
    pub config: EvalConfig,
    /// Per condition, by folder name.
    pub conditions: BTreeMap<String, ConditionReport>,
    /// The brightness study, unless skipped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub brightness: Option<BrightnessReport>,
    /// Wall time of feature extraction and of the protocols, ms.
    pub timings_ms: BTreeMap<String, u64>,
}

/// Report of the class-folder layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassReport {
    /// Dataset folder.
    pub dataset: String,
    /// Always `classes`.
    pub layout: String,
    /// The model.
    pub model: ModelInfo,
    /// Settings.
    pub config: EvalConfig,
    /// Images (= objects).
    pub images: usize,
    /// Clusters k = number of classes.
    pub k: usize,
    /// NMI of agglomerative clustering.
    pub nmi: f64,
    /// Purity.
    pub purity: f64,
    /// ARI.
    pub ari: f64,
    /// The same with KMeans.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kmeans: Option<Scores>,
    /// The stream study (`--stream`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stream: Option<crate::stream::StreamStats>,
    /// Wall time, ms.
    pub timings_ms: BTreeMap<String, u64>,
}

/// A report in either layout; serialises as the bare object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Report {
    /// Tool layout.
    Tool(ToolReport),
    /// Class-folder layout.
    Classes(ClassReport),
}

/// What the plots need beyond the report: one MVEC run with its objects' names and classes.
#[derive(Debug, Clone)]
pub struct Heatmap {
    /// Condition it belongs to.
    pub condition: String,
    /// The run (first seed).
    pub run: MvecResult,
    /// True class of each object.
    pub truth: Vec<usize>,
}
