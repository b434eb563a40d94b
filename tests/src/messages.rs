//! The messages the integration tests build by hand (a peer that forges, floods or just plays a
//! node's part): one builder per type, so every suite writes the same manifest and decision.

use urs_protocol::{
    Assignment, ClusteringSpec, Decision, Frame, ImageEncoding, Method, ObjectSpec, Pose,
    SessionManifest, ViewAccepted,
};

/// A pose on the table (z 0, yaw 0).
pub fn table_pose(x: f64, y: f64) -> Pose {
    Pose {
        x_m: x,
        y_m: y,
        z_m: 0.0,
        yaw_rad: 0.0,
    }
}

/// A frame of `session`'s `object`/`view` holding the 8x8 PNG `png` whole, captured at 1 ns.
pub fn png_frame(session: &str, object: u32, view: u32, png: &[u8]) -> Frame {
    Frame {
        session: session.into(),
        object,
        view,
        capture_ns: 1,
        encoding: ImageEncoding::Png,
        width: 8,
        height: 8,
        data: png.to_vec(),
        roi: None,
    }
}

/// The manifest of a test session: object `i` lies at `poses[i]` with `views` views; created at
/// 1 ns, seed 3, the default clustering, no labels.
pub fn manifest(
    cell: &str,
    session: &str,
    source: &str,
    poses: &[Pose],
    views: u32,
    bins: u32,
) -> SessionManifest {
    SessionManifest {
        session: session.into(),
        cell: cell.into(),
        created_ns: 1,
        source: source.into(),
        bins,
        seed: 3,
        clustering: ClusteringSpec::default(),
        objects: poses
            .iter()
            .enumerate()
            .map(|(i, p)| ObjectSpec {
                id: i as u32,
                views,
                pose: *p,
                label: None,
            })
            .collect(),
        feature_space: None,
    }
}

/// Camera-edge's word that it took `worker`'s features as the answer of `object`/`view`.
pub fn accepted(session: &str, object: u32, view: u32, worker: &str) -> ViewAccepted {
    ViewAccepted {
        session: session.into(),
        object,
        view,
        worker: worker.into(),
        rejected: false,
    }
}

/// A single-view decision of `session` with `seed`: each `(object, bin)` of `assignments` at
/// confidence 1, one feature vector per object, features of the model `model_sha256`.
pub fn decision(
    cell: &str,
    session: &str,
    seed: u64,
    bins: u32,
    model_sha256: &str,
    assignments: impl IntoIterator<Item = (u32, u32)>,
) -> Decision {
    let assignments: Vec<Assignment> = assignments
        .into_iter()
        .map(|(object, bin)| Assignment {
            object,
            bin,
            confidence: 1.0,
        })
        .collect();
    Decision {
        memory: None,
        session: session.into(),
        cell: cell.into(),
        method: Method::SingleView,
        clustering: ClusteringSpec::default(),
        bins,
        seed,
        model_sha256: model_sha256.into(),
        features_used: assignments.len() as u32,
        assignments,
    }
}

/// [`decision`] for the objects of a manifest: object `o` in bin `bin_of(o)`.
pub fn decision_of(
    m: &SessionManifest,
    bins: u32,
    model_sha256: &str,
    bin_of: impl Fn(u32) -> u32,
) -> Decision {
    decision(
        &m.cell,
        &m.session,
        m.seed,
        bins,
        model_sha256,
        m.objects.iter().map(|o| (o.id, bin_of(o.id))),
    )
}
