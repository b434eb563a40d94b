//! The decision: deterministic, and its errors keep their source.

use std::collections::BTreeMap;
use std::error::Error;
use std::sync::atomic::AtomicBool;

use urs_cluster::ClusterError;
use urs_decide::{decide, decide_cancellable, DecideError, InvalidInput};
use urs_protocol::{
    ClusteringSpec, ErrorCode, Features, Method, ObjectSpec, Pose, SessionManifest, ViewRef,
};

fn manifest(views: u32, objects: u32, bins: u32, method: Method) -> SessionManifest {
    SessionManifest {
        session: "s".into(),
        cell: "cell0".into(),
        created_ns: 1,
        source: "test".into(),
        bins,
        seed: 3,
        clustering: ClusteringSpec {
            method,
            partitions: 50,
            ..ClusteringSpec::default()
        },
        objects: (0..objects)
            .map(|id| ObjectSpec {
                id,
                views,
                pose: Pose::default(),
                label: None,
            })
            .collect(),
        feature_space: None,
    }
}

/// Two well-separated groups: even objects near 0, odd ones near 10.
fn features(m: &SessionManifest) -> BTreeMap<ViewRef, Features> {
    let mut out = BTreeMap::new();
    for o in &m.objects {
        for view in 0..o.views {
            let base = if o.id % 2 == 0 { 0.0 } else { 10.0 };
            let values = vec![base + o.id as f32 * 0.01, base + view as f32 * 0.1, 1.0];
            out.insert(
                ViewRef { object: o.id, view },
                Features {
                    session: m.session.clone(),
                    object: o.id,
                    view,
                    model_id: "m".into(),
                    model_sha256: "ab".into(),
                    dim: 3,
                    values,
                    worker: "w".into(),
                    capture_ns: 0,
                    compute_us: 0,
                },
            );
        }
    }
    out
}

#[test]
fn decides_the_two_groups_deterministically() {
    for (views, method) in [(1, Method::SingleView), (3, Method::Mvec)] {
        let m = manifest(views, 8, 2, Method::Auto);
        let f = features(&m);
        let a = decide(&m, &f).unwrap();
        assert_eq!(a, decide(&m, &f).unwrap());
        assert_eq!(a.method, method);
        assert_eq!(a.features_used as usize, f.len());
        assert_eq!(a.model_sha256, "ab");
        for x in &a.assignments {
            assert_eq!(x.bin, a.assignments[(x.object % 2) as usize].bin);
        }
        assert_ne!(a.assignments[0].bin, a.assignments[1].bin);
        assert_eq!(
            a,
            decide_cancellable(&m, &f, &AtomicBool::new(false)).unwrap()
        );
    }
}

#[test]
fn invalid_input_is_reported_with_its_code() {
    let m = manifest(1, 4, 2, Method::Auto);
    let mut f = features(&m);
    f.remove(&ViewRef { object: 2, view: 0 });
    let err = decide(&m, &f).unwrap_err();
    assert_eq!(
        err,
        DecideError::InvalidInput(InvalidInput::NoUsableView { object: 2 })
    );
    assert_eq!(
        err.to_string(),
        "invalid input: object 2 has no usable view"
    );
    assert_eq!(err.code(), ErrorCode::InvalidInput);

    let mut f = features(&m);
    f.get_mut(&ViewRef { object: 1, view: 0 })
        .unwrap()
        .model_sha256 = "cd".into();
    assert_eq!(
        decide(&m, &f).unwrap_err().to_string(),
        "invalid input: features come from 2 different models"
    );
    let mut f = features(&m);
    f.get_mut(&ViewRef { object: 1, view: 0 })
        .unwrap()
        .values
        .push(0.0);
    assert_eq!(
        decide(&m, &f).unwrap_err().to_string(),
        "invalid input: features of different dimensions {3, 4}"
    );
}

#[test]
fn clustering_errors_keep_their_source() {
    let m = manifest(2, 4, 2, Method::Mvec);
    let err = decide_cancellable(&m, &features(&m), &AtomicBool::new(true)).unwrap_err();
    assert_eq!(err.code(), ErrorCode::ClusteringFailed);
    let source = err.source().expect("the clustering error is the source");
    assert_eq!(
        source.downcast_ref::<ClusterError>(),
        Some(&ClusterError::Cancelled)
    );
}

/// A small batch of a shift: more bins than objects puts every object in a bin of its own.
#[test]
fn more_bins_than_objects_gives_each_object_its_own_bin() {
    let m = manifest(1, 2, 5, Method::Auto);
    let d = decide(&m, &features(&m)).unwrap();
    assert_eq!(d.bins, 5);
    let mut bins: Vec<u32> = d.assignments.iter().map(|a| a.bin).collect();
    bins.dedup();
    assert_eq!(bins.len(), 2);
    assert!(bins.iter().all(|b| *b < 2));
}

#[test]
fn a_cancelled_mvec_decision_gives_up() {
    let m = manifest(3, 8, 2, Method::Mvec);
    let err = decide_cancellable(&m, &features(&m), &AtomicBool::new(true)).unwrap_err();
    assert!(err.is_cancelled(), "{err}");
}
