//! The decision itself, a pure function of the manifest and the features: what replay re-runs.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::AtomicBool;

use urs_cluster::{agglomerative, mvec_cancellable, ClusterError, MvecConfig};
use urs_protocol::{Assignment, Decision, ErrorCode, Features, Method, SessionManifest, ViewRef};

/// Why a session could not be decided.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DecideError {
    /// The features cannot be used together.
    #[error("invalid input: {0}")]
    InvalidInput(#[from] InvalidInput),
    /// The clustering refused its input (or was cancelled).
    #[error("clustering failed: {0}")]
    Clustering(#[source] ClusterError),
}

/// Features that cannot be clustered together.
#[derive(Debug, Clone, thiserror::Error, PartialEq, Eq)]
pub enum InvalidInput {
    /// The features come from several models.
    #[error("features come from {models} different models")]
    MixedModels {
        /// How many distinct model hashes.
        models: usize,
    },
    /// The features have several lengths.
    #[error("features of different dimensions {dims:?}")]
    MixedDimensions {
        /// Every length seen, sorted.
        dims: BTreeSet<usize>,
    },
    /// An object has no features at all (every view rejected).
    #[error("object {object} has no usable view")]
    NoUsableView {
        /// The object's id.
        object: u32,
    },
}

impl DecideError {
    /// The code of the session error that reports this failure.
    pub fn code(&self) -> ErrorCode {
        match self {
            DecideError::InvalidInput(_) => ErrorCode::InvalidInput,
            DecideError::Clustering(_) => ErrorCode::ClusteringFailed,
        }
    }

    /// Whether the decision was given up because its caller asked (a node stopping).
    pub fn is_cancelled(&self) -> bool {
        matches!(self, DecideError::Clustering(ClusterError::Cancelled))
    }
}

/// Decides the bin of every object of a session from its features.
///
/// Views that were rejected are simply absent from `features`; each object needs at least one.
/// The result depends only on the manifest and the feature values, never on arrival order or
/// time, so a replay decides bit for bit the same.
pub fn decide(
    manifest: &SessionManifest,
    features: &BTreeMap<ViewRef, Features>,
) -> Result<Decision, DecideError> {
    decide_cancellable(manifest, features, &AtomicBool::new(false))
}

/// [`decide`] that gives up (with [`DecideError::is_cancelled`]) soon after `cancel` is set: the
/// MVEC ensemble reads it before each partition. Its decisions are [`decide`]'s.
pub fn decide_cancellable(
    manifest: &SessionManifest,
    features: &BTreeMap<ViewRef, Features>,
    cancel: &AtomicBool,
) -> Result<Decision, DecideError> {
    let (per_object, model) = gather(manifest, features)?;
    // More bins than objects (a small batch): every object may have a bin of its own.
    let k = (manifest.bins as usize).min(per_object.len());
    let method = manifest.resolved_method();
    let (labels, confidence) = match method {
        Method::Mvec => {
            let cfg = MvecConfig {
                partitions: manifest.clustering.partitions as usize,
                view_linkage: manifest.clustering.linkage,
                consensus_linkage: manifest.clustering.consensus_linkage,
                seed: manifest.seed,
            };
            let result =
                mvec_cancellable(&per_object, k, &cfg, cancel).map_err(DecideError::Clustering)?;
            (result.labels, result.confidence)
        }
        // Single view: the first usable view of each object.
        Method::SingleView | Method::Auto => {
            let first: Vec<&[f32]> = per_object.iter().map(|views| views[0]).collect();
            let labels = agglomerative(&first, k, manifest.clustering.linkage)
                .map_err(DecideError::Clustering)?;
            let n = labels.len();
            (labels, vec![1.0; n])
        }
    };
    Ok(assemble(
        manifest,
        method,
        model,
        features.len(),
        &labels,
        &confidence,
    ))
}

/// Each object's views' feature vectors, in manifest order.
pub(crate) type ObjectViews<'a> = Vec<Vec<&'a [f32]>>;

/// Each object's usable views' feature vectors, in manifest order, and the one model they come
/// from (checked: one model, one dimension, a view for every object).
pub(crate) fn gather<'a>(
    manifest: &SessionManifest,
    features: &'a BTreeMap<ViewRef, Features>,
) -> Result<(ObjectViews<'a>, String), DecideError> {
    let mut models = BTreeSet::new();
    let mut dims = BTreeSet::new();
    for f in features.values() {
        models.insert(f.model_sha256.as_str());
        dims.insert(f.values.len());
    }
    if models.len() > 1 {
        return Err(InvalidInput::MixedModels {
            models: models.len(),
        }
        .into());
    }
    if dims.len() > 1 {
        return Err(InvalidInput::MixedDimensions { dims }.into());
    }
    let mut per_object: Vec<Vec<&[f32]>> = Vec::with_capacity(manifest.objects.len());
    for o in &manifest.objects {
        let views: Vec<&[f32]> = (0..o.views)
            .filter_map(|view| features.get(&ViewRef { object: o.id, view }))
            .map(|f| f.values.as_slice())
            .collect();
        if views.is_empty() {
            return Err(InvalidInput::NoUsableView { object: o.id }.into());
        }
        per_object.push(views);
    }
    let model = models.into_iter().next().unwrap_or_default().to_string();
    Ok((per_object, model))
}

/// The decision message of labels and confidences in manifest order.
pub(crate) fn assemble(
    manifest: &SessionManifest,
    method: Method,
    model_sha256: String,
    features_used: usize,
    labels: &[usize],
    confidence: &[f64],
) -> Decision {
    let assignments = manifest
        .objects
        .iter()
        .zip(labels.iter().zip(confidence))
        .map(|(o, (&bin, &confidence))| Assignment {
            object: o.id,
            bin: bin as u32,
            confidence: confidence.clamp(0.0, 1.0),
        })
        .collect();
    Decision {
        memory: None,
        session: manifest.session.clone(),
        cell: manifest.cell.clone(),
        method,
        clustering: manifest.clustering,
        bins: manifest.bins,
        seed: manifest.seed,
        model_sha256,
        features_used: features_used as u32,
        assignments,
    }
}
