//! The session table in simulated time: no test sleeps.

use std::sync::Arc;
use std::time::Duration;

use urs_core::{Counters, ManualClock};
use urs_decide::{
    counters, refused_reuse, Action, Finished, Outcome, SessionLimits, SessionTable, TableConfig,
    REUSED_ID_PREFIX,
};
use urs_protocol::{
    ClusteringSpec, ErrorCode, Features, FrameRejected, ObjectSpec, Pose, SessionManifest,
    ViewAccepted, ViewRef,
};

const CELL: &str = "cell0";

fn manifest(session: &str, views: &[u32]) -> SessionManifest {
    SessionManifest {
        session: session.into(),
        cell: CELL.into(),
        created_ns: 1,
        source: "test".into(),
        bins: 2,
        seed: 7,
        clustering: ClusteringSpec::default(),
        objects: views
            .iter()
            .enumerate()
            .map(|(i, &views)| ObjectSpec {
                id: i as u32,
                views,
                pose: Pose::default(),
                label: None,
            })
            .collect(),
        feature_space: None,
    }
}

fn features(session: &str, object: u32, view: u32, values: Vec<f32>) -> Features {
    Features {
        session: session.into(),
        object,
        view,
        model_id: "m".into(),
        model_sha256: "ab".into(),
        dim: values.len() as u32,
        values,
        worker: "w0".into(),
        capture_ns: 0,
        compute_us: 0,
    }
}

fn rejected(session: &str, object: u32, view: u32) -> FrameRejected {
    FrameRejected {
        session: session.into(),
        object,
        view,
        worker: "w0".into(),
        reason: "blurred".into(),
    }
}

/// What camera-edge says when it takes `worker`'s answer for a view.
fn accepted(session: &str, object: u32, view: u32, worker: &str, rejected: bool) -> ViewAccepted {
    ViewAccepted {
        session: session.into(),
        object,
        view,
        worker: worker.into(),
        rejected,
    }
}

/// A worker's features, then camera-edge's acceptance of them: how a view comes in.
fn answer(table: &mut SessionTable, f: Features) -> Option<Action> {
    let a = accepted(&f.session, f.object, f.view, &f.worker, false);
    let first = table.on_features(f);
    first.or_else(|| table.on_accepted(a))
}

/// A worker's rejection as camera-edge takes it: the view is in, without features.
fn reject(table: &mut SessionTable, r: FrameRejected) -> Option<Action> {
    table.on_accepted(accepted(&r.session, r.object, r.view, &r.worker, true))
}

struct Fixture {
    clock: Arc<ManualClock>,
    counters: Counters,
    table: SessionTable,
}

/// The fixture's orphan byte bound: 8 small vectors' worth.
const ORPHAN_BYTES: usize = 8 * 300;
/// The fixture's byte bound of all features.
const FEATURE_BYTES: usize = 1 << 20;

fn fixture(requery: Option<Duration>) -> Fixture {
    let clock = Arc::new(ManualClock::new(1_000));
    let counters = Counters::default();
    let table = SessionTable::new(
        CELL,
        TableConfig {
            session_timeout: Duration::from_secs(120),
            orphan_timeout: Duration::from_secs(30),
            requery,
            max_sessions: 4,
            limits: SessionLimits::default(),
            max_orphan_bytes: ORPHAN_BYTES,
            max_feature_bytes: FEATURE_BYTES,
        },
        clock.clone(),
        counters.clone(),
    );
    Fixture {
        clock,
        counters,
        table,
    }
}

#[test]
fn a_complete_session_is_decided_once_whatever_the_order() {
    let mut f = fixture(None);
    // Features before the manifest are kept and checked when it comes.
    assert_eq!(
        answer(&mut f.table, features("s", 1, 0, vec![1.0, 0.0])),
        None
    );
    assert_eq!(f.table.on_manifest(manifest("s", &[1, 2])), None);
    assert_eq!(
        f.table.missing("s"),
        vec![
            ViewRef { object: 0, view: 0 },
            ViewRef { object: 1, view: 1 }
        ]
    );
    assert_eq!(reject(&mut f.table, rejected("s", 1, 1)), None);
    // A retried frame: counted, the first kept.
    assert_eq!(
        answer(&mut f.table, features("s", 1, 0, vec![9.0, 9.0])),
        None
    );
    assert_eq!(f.counters.get(counters::DUPLICATE), 1);
    let Some(Action::Decide(ready)) = answer(&mut f.table, features("s", 0, 0, vec![0.0, 1.0]))
    else {
        panic!("the last view completes the session");
    };
    assert_eq!(ready.manifest, manifest("s", &[1, 2]));
    assert_eq!(ready.features.len(), 2, "the rejected view is absent");
    assert_eq!(
        ready.features[&ViewRef { object: 1, view: 0 }].values,
        vec![1.0, 0.0]
    );
    assert!(f.table.is_finished("s"));
    assert_eq!(f.table.open_sessions(), 0);
    urs_decide::decide(&ready.manifest, &ready.features).expect("decides");
}

#[test]
fn late_messages_after_a_decision_are_counted_and_dropped() {
    let mut f = fixture(None);
    f.table.on_manifest(manifest("s", &[1]));
    assert!(matches!(
        answer(&mut f.table, features("s", 0, 0, vec![1.0])),
        Some(Action::Decide(_))
    ));
    assert_eq!(f.table.on_features(features("s", 0, 0, vec![1.0])), None);
    assert_eq!(reject(&mut f.table, rejected("s", 0, 0)), None);
    assert_eq!(f.table.on_manifest(manifest("s", &[1])), None);
    assert_eq!(f.counters.get(counters::LATE), 3);
    assert_eq!(f.table.open_sessions(), 0, "a late message opens nothing");
    assert!(f.table.tick().is_empty());
}

#[test]
fn a_different_manifest_under_an_open_session_fails_it() {
    let mut f = fixture(None);
    assert_eq!(f.table.on_manifest(manifest("s", &[1, 1])), None);
    // The same manifest again (a recovery answer) is no news.
    assert_eq!(f.table.on_manifest(manifest("s", &[1, 1])), None);
    assert_eq!(f.counters.get(counters::MANIFEST_REFUSED), 0);
    answer(&mut f.table, features("s", 0, 0, vec![1.0]));
    // Another camera-edge under the same id: the features of the two cannot be told apart.
    let mut second = manifest("s", &[1]);
    second.created_ns = 2;
    let Some(Action::Fail(error)) = f.table.on_manifest(second) else {
        panic!("the open session fails");
    };
    assert_eq!(
        (error.stage.as_str(), error.code),
        ("consensus", ErrorCode::ConflictingManifest)
    );
    assert!(
        error.reason.contains("created_ns 1 and 2"),
        "{}",
        error.reason
    );
    assert_eq!(refused_reuse(&error), None, "it fails both, not a refusal");
    assert_eq!(f.counters.get(counters::REUSED_ID), 1);
    assert_eq!(
        f.table.finished("s").map(|r| r.outcome),
        Some(Outcome::Failed)
    );
    assert_eq!(f.table.open_sessions(), 0);
    assert_eq!(f.table.on_features(features("s", 1, 0, vec![2.0])), None);
    assert_eq!(f.counters.get(counters::LATE), 1);
    // Another cell's manifest is refused.
    let mut other = manifest("t", &[1]);
    other.cell = "cell9".into();
    assert_eq!(f.table.on_manifest(other), None);
    assert_eq!(f.counters.get(counters::MANIFEST_REFUSED), 2);
}

#[test]
fn a_reused_id_is_refused_at_once_and_the_decided_session_stands() {
    let mut f = fixture(None);
    f.table.on_manifest(manifest("s", &[1, 1]));
    answer(&mut f.table, features("s", 0, 0, vec![1.0]));
    assert!(matches!(
        answer(&mut f.table, features("s", 1, 0, vec![2.0])),
        Some(Action::Decide(_))
    ));
    let first = f.table.finished("s").cloned().expect("remembered");
    assert_eq!((first.outcome, first.created_ns), (Outcome::Decided, 1));
    f.clock.advance(Duration::from_secs(42));
    // The same manifest again (camera-edge re-announcing it, a state query): harmless.
    assert_eq!(f.table.on_manifest(manifest("s", &[1, 1])), None);
    assert_eq!(f.counters.get(counters::REUSED_ID), 0);
    // A new session under the same id: refused at once, with the first session's end.
    let mut second = manifest("s", &[1, 1, 1]);
    second.created_ns = 77;
    second.source = "folder:/b".into();
    let Some(Action::Refuse(error)) = f.table.on_manifest(second) else {
        panic!("a reused id is refused");
    };
    assert_eq!(
        (error.session.as_str(), error.stage.as_str(), error.code),
        ("s", "consensus", ErrorCode::InvalidInput)
    );
    assert!(
        error.reason.starts_with(REUSED_ID_PREFIX),
        "{}",
        error.reason
    );
    assert!(
        error.reason.contains("already decided at"),
        "{}",
        error.reason
    );
    assert!(error.reason.contains("(42 s ago)"), "{}", error.reason);
    assert!(error.reason.contains("created_ns 1,"), "{}", error.reason);
    assert!(error.reason.contains("folder:/b"), "{}", error.reason);
    // The refusal names the refused manifest: the first session's nodes can tell it is not theirs.
    assert_eq!(refused_reuse(&error), Some(77));
    assert_eq!(
        f.table.finished("s"),
        Some(&first),
        "the first session is untouched"
    );
    assert_eq!(f.counters.get(counters::REUSED_ID), 1);
    assert_eq!(f.counters.get(counters::FAILED), 0);
    assert_eq!(f.table.open_sessions(), 0);
    // A timeout or an arm error is no refusal.
    let mut timeout = error.clone();
    timeout.code = ErrorCode::Timeout;
    assert_eq!(refused_reuse(&timeout), None);
}

#[test]
fn the_memory_of_finished_ids_survives_a_restart_through_its_record() {
    let mut f = fixture(None);
    f.table.on_manifest(manifest("s", &[1]));
    assert!(matches!(
        answer(&mut f.table, features("s", 0, 0, vec![1.0])),
        Some(Action::Decide(_))
    ));
    let line = f.table.finished("s").expect("remembered").to_line();
    assert!(line.starts_with("v1 decided s "), "{line}");
    // A new run: an empty table, given the record.
    let mut g = fixture(None);
    let restored = Finished::parse_line(&line).expect("parses");
    assert!(restored.restored);
    assert_eq!(
        Finished::parse_line(&line[..line.len() - 3]),
        None,
        "a torn line"
    );
    g.table.restore([restored]);
    assert!(g.table.is_finished("s"));
    let mut second = manifest("s", &[1, 1]);
    second.created_ns = 9;
    let Some(Action::Refuse(error)) = g.table.on_manifest(second) else {
        panic!("the reused id is still refused after a restart");
    };
    assert_eq!(refused_reuse(&error), Some(9));
    // Its own manifest, still served by camera-edge (not executed yet): decided again, the same,
    // so that the decision is served again.
    assert_eq!(g.table.on_manifest(manifest("s", &[1])), None);
    assert!(matches!(
        answer(&mut g.table, features("s", 0, 0, vec![1.0])),
        Some(Action::Decide(_))
    ));
    assert_eq!(g.table.on_manifest(manifest("s", &[1])), None, "once");
    assert_eq!(g.counters.get(counters::LATE), 1);
    assert_eq!(
        g.table
            .take_new_finished()
            .iter()
            .map(|r| r.outcome)
            .collect::<Vec<_>>(),
        vec![Outcome::Decided]
    );
    // Reopened but its features never come back: it stays decided, no error for it.
    let mut h = fixture(None);
    h.table.restore(Finished::parse_line(&line));
    assert_eq!(h.table.on_manifest(manifest("s", &[1])), None);
    assert_eq!(h.table.open_sessions(), 1);
    h.clock.advance(Duration::from_secs(121));
    assert!(h.table.tick().is_empty(), "a decided session never fails");
    assert_eq!(
        h.table.finished("s").map(|r| r.outcome),
        Some(Outcome::Decided)
    );
    assert_eq!(h.counters.get(counters::FAILED), 0);
}

#[test]
fn a_manifest_over_the_limits_fails_up_front_with_the_numbers() {
    let mut f = fixture(None);
    let mut heavy = manifest("heavy", &vec![2; 2000]);
    heavy.clustering.partitions = 100_000;
    let Some(Action::Fail(error)) = f.table.on_manifest(heavy) else {
        panic!("refused up front");
    };
    assert_eq!(error.code, ErrorCode::InvalidInput);
    assert!(
        error
            .reason
            .contains("2000 objects x 100000 partitions = 2.0e8 object-partitions"),
        "{}",
        error.reason
    );
    assert!(
        error.reason.contains("over this cell's limit of 2.0e9"),
        "{}",
        error.reason
    );
    assert_eq!(f.counters.get(counters::OVER_LIMITS), 1);
    assert!(f.table.is_finished("heavy"));
    assert_eq!(
        answer(&mut f.table, features("heavy", 0, 0, vec![1.0])),
        None
    );
    // The sample (28 x 4, N = 1000) and a COIL-20-sized session (1440 x 1) are accepted.
    assert_eq!(f.table.on_manifest(manifest("sample", &[4; 28])), None);
    assert_eq!(f.table.on_manifest(manifest("coil", &vec![1; 1440])), None);
    assert_eq!(f.table.open_sessions(), 2);
    // Each limit names itself.
    let limits = SessionLimits {
        max_objects: 10,
        ..SessionLimits::default()
    };
    let err = limits.check(&manifest("x", &[1; 11])).unwrap_err();
    assert_eq!(
        err.to_string(),
        "11 objects, over this cell's limit of 10 per session (consensus --max-objects)"
    );
    let err = SessionLimits::default()
        .check(&manifest("x", &vec![64; 200]))
        .unwrap_err();
    assert!(err.to_string().starts_with("12800 views in all"), "{err}");
}

#[test]
fn a_session_timeout_publishes_the_error_with_the_missing_views() {
    let mut f = fixture(None);
    f.table.on_manifest(manifest("s", &[2, 1]));
    answer(&mut f.table, features("s", 0, 1, vec![1.0]));
    f.clock.advance(Duration::from_secs(120));
    assert!(f.table.tick().is_empty(), "not past the timeout yet");
    f.clock.advance(Duration::from_millis(1));
    let actions = f.table.tick();
    let [Action::Fail(error)] = actions.as_slice() else {
        panic!("one error: {actions:?}");
    };
    assert_eq!(error.session, "s");
    assert_eq!(error.cell, CELL);
    assert_eq!(error.stage, "consensus");
    assert_eq!(error.code, ErrorCode::Timeout);
    assert_eq!(
        error.missing,
        vec![
            ViewRef { object: 0, view: 0 },
            ViewRef { object: 1, view: 0 }
        ]
    );
    assert_eq!(error.reason, "2 of 3 views never arrived within 120000 ms");
    assert_eq!(f.counters.get(counters::FAILED), 1);
    assert!(f.table.is_finished("s"));
    assert!(f.table.tick().is_empty(), "failed once");
    assert_eq!(f.table.on_features(features("s", 0, 0, vec![1.0])), None);
    assert_eq!(f.counters.get(counters::LATE), 1);
}

#[test]
fn orphan_features_are_dropped_after_the_orphan_timeout() {
    let mut f = fixture(None);
    answer(&mut f.table, features("o", 0, 0, vec![1.0]));
    answer(&mut f.table, features("o", 1, 0, vec![1.0]));
    f.clock.advance(Duration::from_secs(30));
    assert!(f.table.tick().is_empty());
    assert_eq!(f.table.open_sessions(), 1, "kept until the orphan timeout");
    f.clock.advance(Duration::from_millis(1));
    assert!(f.table.tick().is_empty(), "no error without a manifest");
    assert_eq!(f.table.open_sessions(), 0);
    assert_eq!(f.counters.get(counters::UNKNOWN_SESSION), 2);
    assert_eq!(f.counters.get(counters::FAILED), 0);
    // Its manifest, if it ever comes, is late.
    assert_eq!(f.table.on_manifest(manifest("o", &[1, 1])), None);
    assert_eq!(f.counters.get(counters::LATE), 1);
}

#[test]
fn a_stalled_session_is_asked_again_once_per_requery_interval() {
    let mut f = fixture(Some(Duration::from_secs(5)));
    f.table.on_manifest(manifest("s", &[1, 1]));
    // A session without its manifest is never asked for: camera-edge would not know it.
    answer(&mut f.table, features("orphan", 0, 0, vec![1.0]));
    f.clock.advance(Duration::from_secs(5));
    assert!(f.table.tick().is_empty(), "quiet for exactly 5 s: not yet");
    f.clock.advance(Duration::from_millis(1));
    assert_eq!(
        f.table.tick(),
        vec![Action::Requery {
            session: "s".into()
        }]
    );
    assert!(f.table.tick().is_empty(), "once per interval");
    f.clock.advance(Duration::from_secs(3));
    assert!(f.table.tick().is_empty());
    // Input restarts the interval.
    answer(&mut f.table, features("s", 0, 0, vec![1.0]));
    f.clock.advance(Duration::from_secs(5));
    assert!(f.table.tick().is_empty());
    f.clock.advance(Duration::from_millis(1));
    assert_eq!(
        f.table.tick(),
        vec![Action::Requery {
            session: "s".into()
        }]
    );
    f.clock.advance(Duration::from_millis(5_001));
    assert_eq!(f.table.tick().len(), 1, "and again after another interval");
}

#[test]
fn requery_disabled_never_asks() {
    for requery in [None, Some(Duration::ZERO)] {
        let mut f = fixture(requery);
        f.table.on_manifest(manifest("s", &[1, 1]));
        f.clock.advance(Duration::from_secs(60));
        assert!(f.table.tick().is_empty());
    }
}

#[test]
fn bad_features_are_refused_and_counted() {
    let mut f = fixture(None);
    f.table.on_manifest(manifest("s", &[1, 1, 1]));
    answer(&mut f.table, features("s", 0, 0, vec![1.0, 2.0]));
    f.table.on_features(features("s", 1, 3, vec![1.0, 2.0]));
    f.table.on_features(features("s", 7, 0, vec![1.0, 2.0]));
    assert_eq!(f.counters.get(counters::UNKNOWN_VIEW), 2);
    // Camera-edge never takes an answer for them either; if it did, that would be refused too.
    f.table.on_accepted(accepted("s", 7, 0, "w0", false));
    assert_eq!(f.counters.get(counters::UNKNOWN_VIEW), 3);
    // Another dimension and another model each collect their own views: neither is refused
    // before the session is decided in the space that covers it.
    answer(&mut f.table, features("s", 1, 0, vec![1.0]));
    let mut other = features("s", 1, 0, vec![1.0, 2.0]);
    other.model_sha256 = "cd".into();
    answer(&mut f.table, other);
    assert_eq!(f.table.missing("s").len(), 2);
    answer(&mut f.table, features("s", 1, 0, vec![3.0, 4.0]));
    let Some(Action::Decide(ready)) = answer(&mut f.table, features("s", 2, 0, vec![5.0, 6.0]))
    else {
        panic!("decided in the 2-dim space of model ab");
    };
    assert_eq!(ready.features.len(), 3);
    assert!(ready
        .features
        .values()
        .all(|f| f.values.len() == 2 && f.model_sha256 == "ab"));
    assert_eq!(f.counters.get(counters::WRONG_DIM), 1);
    assert_eq!(f.counters.get(counters::MODEL_MISMATCH), 1);
}

#[test]
fn a_vector_of_another_dimension_sent_first_does_not_fix_the_sessions_dimension() {
    let mut f = fixture(None);
    // The forged 8-dim vector comes first, before the manifest and before any real one.
    answer(&mut f.table, features("s", 0, 0, vec![0.5; 8]));
    f.table.on_manifest(manifest("s", &[1, 1]));
    assert_eq!(
        answer(&mut f.table, features("s", 0, 0, vec![1.0; 32])),
        None
    );
    let Some(Action::Decide(ready)) = answer(&mut f.table, features("s", 1, 0, vec![2.0; 32]))
    else {
        panic!("the real features decide the session");
    };
    assert!(ready.features.values().all(|f| f.values.len() == 32));
    assert_eq!(
        f.counters.get(counters::WRONG_DIM),
        1,
        "the 8-dim one, counted"
    );
    // More spaces than a session holds are refused at once.
    let mut g = fixture(None);
    g.table.on_manifest(manifest("t", &[1, 1]));
    for dim in 1..=urs_decide::MAX_SPACES + 2 {
        answer(&mut g.table, features("t", 0, 0, vec![1.0; dim]));
    }
    assert_eq!(g.counters.get(counters::WRONG_DIM), 2);
}

/// A manifest that declares its feature space has only that space's features used, even from
/// the worker camera-edge took the view's answer from: another space that covers the session
/// first (a worker sending two models' vectors, before and after the manifest) decides nothing,
/// and every vector of it is counted.
#[test]
fn a_declared_feature_space_is_the_only_one_used() {
    let mut f = fixture(None);
    let other = |object, view| Features {
        model_id: "m+flip".into(),
        ..features("s", object, view, vec![0.5; 32])
    };
    assert_eq!(f.table.on_features(other(0, 0)), None);
    let mut m = manifest("s", &[1, 1]);
    m.feature_space = Some(urs_protocol::FeatureSpace {
        model_id: "m".into(),
        model_sha256: Some("ab".into()),
        dim: None,
    });
    assert_eq!(f.table.on_manifest(m), None);
    assert_eq!(
        answer(&mut f.table, features("s", 0, 0, vec![1.0; 16])),
        None
    );
    // Without the declaration, the other space would cover the session now.
    assert_eq!(answer(&mut f.table, other(1, 0)), None, "not in the space");
    let forged = Features {
        model_sha256: "cd".into(),
        ..features("s", 1, 0, vec![0.5; 16])
    };
    assert_eq!(f.table.on_features(forged), None, "another model file");
    assert_eq!(f.counters.get(counters::MODEL_MISMATCH), 3);
    let Some(Action::Decide(ready)) = f.table.on_features(features("s", 1, 0, vec![2.0; 16]))
    else {
        panic!("the declared space's features decide the session");
    };
    assert!(ready
        .features
        .values()
        .all(|v| v.model_id == "m" && v.model_sha256 == "ab" && v.values.len() == 16));
    // A declared dimension: another one is counted as such.
    let mut g = fixture(None);
    let mut m = manifest("t", &[1]);
    m.feature_space = Some(urs_protocol::FeatureSpace {
        model_id: "m".into(),
        model_sha256: None,
        dim: Some(16),
    });
    g.table.on_manifest(m);
    assert_eq!(
        answer(&mut g.table, features("t", 0, 0, vec![1.0; 8])),
        None
    );
    assert_eq!(g.counters.get(counters::WRONG_DIM), 1);
    assert!(matches!(
        g.table.on_features(features("t", 0, 0, vec![1.0; 16])),
        Some(Action::Decide(_))
    ));
}

#[test]
fn orphan_features_are_bounded_in_bytes_and_shed_oldest_first() {
    let mut f = fixture(None);
    let size = urs_decide::feature_bytes(&features("o0", 0, 0, vec![1.0; 64]));
    assert!(3 * size < ORPHAN_BYTES && 8 * size > ORPHAN_BYTES);
    // A flood of features for sessions whose manifest never comes: 100 sessions of 2 each.
    for i in 0..100 {
        f.table
            .on_features(features(&format!("o{i}"), 0, 0, vec![1.0; 64]));
        f.table
            .on_features(features(&format!("o{i}"), 1, 0, vec![1.0; 64]));
        f.clock.advance(Duration::from_millis(1));
        assert!(
            f.table.orphan_bytes() <= ORPHAN_BYTES,
            "{}",
            f.table.orphan_bytes()
        );
    }
    assert!(f.table.orphan_bytes() > 0);
    assert!(f.counters.get(counters::ORPHANS_SHED) > 0);
    assert!(f.counters.get(counters::SHED) > 0);
    // The table also holds at most `max_sessions` (4) of them, and a real manifest still gets in
    // (the oldest orphan makes room), and its session is decided.
    assert!(f.table.open_sessions() <= 4);
    assert_eq!(f.table.on_manifest(manifest("real", &[1])), None);
    assert!(matches!(
        answer(&mut f.table, features("real", 0, 0, vec![1.0])),
        Some(Action::Decide(_))
    ));
}

#[test]
fn all_features_are_bounded_in_bytes() {
    let clock = Arc::new(ManualClock::new(1_000));
    let counters = Counters::default();
    let size = urs_decide::feature_bytes(&features("s", 0, 0, vec![1.0; 16]));
    let mut table = SessionTable::new(
        CELL,
        TableConfig {
            session_timeout: Duration::from_secs(120),
            orphan_timeout: Duration::from_secs(30),
            requery: None,
            max_sessions: 4,
            limits: SessionLimits::default(),
            max_orphan_bytes: ORPHAN_BYTES,
            max_feature_bytes: 3 * size,
        },
        clock,
        counters.clone(),
    );
    table.on_manifest(manifest("s", &[4, 1]));
    for view in 0..4 {
        table.on_features(features("s", 0, view, vec![1.0; 16]));
    }
    assert_eq!(table.feature_bytes(), 3 * size);
    assert_eq!(counters.get(counters::SHED), 1);
}

#[test]
fn too_many_sessions_are_refused() {
    let mut f = fixture(None);
    for i in 0..4 {
        f.table.on_manifest(manifest(&format!("s{i}"), &[1]));
    }
    assert_eq!(f.table.on_manifest(manifest("s4", &[1])), None);
    assert_eq!(f.table.on_features(features("s5", 0, 0, vec![1.0])), None);
    assert_eq!(f.table.open_sessions(), 4);
    assert_eq!(f.counters.get(counters::MANIFEST_REFUSED), 2);
    // A known session still gets its input.
    assert!(matches!(
        answer(&mut f.table, features("s0", 0, 0, vec![1.0])),
        Some(Action::Decide(_))
    ));
}

#[test]
fn forged_manifests_cannot_hold_the_table() {
    let mut f = fixture(None);
    // A real session that has started (a feature in), then a flood of manifests that never
    // get any input.
    f.table.on_manifest(manifest("real", &[2]));
    assert_eq!(
        answer(&mut f.table, features("real", 0, 0, vec![1.0])),
        None
    );
    for i in 0..3 {
        f.table.on_manifest(manifest(&format!("forged{i}"), &[1]));
    }
    // Within the grace, a full table refuses a new manifest (a real session's first answer may
    // still come).
    assert_eq!(f.table.on_manifest(manifest("forged3", &[1])), None);
    assert_eq!(f.table.open_sessions(), 4);
    assert_eq!(f.counters.get(counters::IDLE_SHED), 0);
    // Past it, each new manifest pushes out the idle one whose manifest is oldest, never the
    // started session.
    f.clock
        .advance(urs_decide::IDLE_MANIFEST_GRACE + Duration::from_millis(1));
    for i in 4..40 {
        f.table.on_manifest(manifest(&format!("forged{i}"), &[1]));
        f.clock.advance(Duration::from_millis(400));
    }
    assert!(f.counters.get(counters::IDLE_SHED) > 0);
    assert_eq!(f.table.open_sessions(), 4);
    f.clock
        .advance(urs_decide::IDLE_MANIFEST_GRACE + Duration::from_millis(1));
    assert_eq!(f.table.on_manifest(manifest("late_real", &[1])), None);
    assert!(matches!(
        answer(&mut f.table, features("real", 0, 1, vec![1.0])),
        Some(Action::Decide(_))
    ));
    assert!(matches!(
        answer(&mut f.table, features("late_real", 0, 0, vec![1.0])),
        Some(Action::Decide(_))
    ));
}

#[test]
fn a_session_decided_elsewhere_is_closed_here() {
    let mut f = fixture(Some(Duration::from_secs(5)));
    f.table.on_manifest(manifest("s", &[1, 1]));
    f.table.on_decided("s");
    assert_eq!(f.table.open_sessions(), 0);
    assert!(f.table.is_finished("s"));
    f.clock.advance(Duration::from_secs(600));
    assert!(f.table.tick().is_empty(), "no requery, no timeout");
    // Known as decided before its manifest came back: the manifest is late.
    f.table.on_decided("t");
    assert_eq!(f.table.on_manifest(manifest("t", &[1])), None);
    assert_eq!(f.counters.get(counters::LATE), 1);
    assert_eq!(f.table.open_sessions(), 0);
}

#[test]
fn a_session_asked_for_and_unknown_is_queried_boundedly() {
    let mut f = fixture(None);
    // Unknown here (its manifest lost): asked once per interval.
    assert!(matches!(
        f.table.on_asked("lost"),
        Some(Action::Requery { session }) if session == "lost"
    ));
    assert_eq!(f.table.on_asked("lost"), None);
    f.clock.advance(urs_decide::ASKED_INTERVAL);
    assert!(f.table.on_asked("lost").is_some());
    // Known with its manifest, or decided: nothing to ask.
    f.table.on_manifest(manifest("open", &[2]));
    assert_eq!(f.table.on_asked("open"), None);
    f.table.on_decided("done");
    assert_eq!(f.table.on_asked("done"), None);
    // An orphan (features, no manifest) is asked for.
    answer(&mut f.table, features("orphan", 0, 0, vec![1.0]));
    assert!(f.table.on_asked("orphan").is_some());
    // Ever new ids: at most ASKED_PER_INTERVAL per interval.
    let asked = (0..100)
        .filter(|i| f.table.on_asked(&format!("x{i}")).is_some())
        .count();
    assert_eq!(asked, urs_decide::ASKED_PER_INTERVAL - 2);
    f.clock.advance(urs_decide::ASKED_INTERVAL);
    assert!(f.table.on_asked("x99").is_some());
}

/// A worker's features, as `worker` sends them.
fn features_of(worker: &str, session: &str, object: u32, view: u32, values: Vec<f32>) -> Features {
    Features {
        worker: worker.into(),
        ..features(session, object, view, values)
    }
}

#[test]
fn only_the_answer_camera_edge_took_counts_whatever_the_order() {
    let mut f = fixture(None);
    f.table.on_manifest(manifest("s", &[2]));
    // A worker certificate answers first for both views, which were sent to w0.
    assert_eq!(
        f.table
            .on_features(features_of("ghost", "s", 0, 0, vec![9.0, 9.0])),
        None
    );
    assert_eq!(
        f.table
            .on_features(features_of("ghost", "s", 0, 1, vec![9.0, 9.0])),
        None
    );
    assert_eq!(f.table.missing("s").len(), 2, "no view is in on its word");
    // View 0: w0's features, then camera-edge names w0.
    assert_eq!(
        f.table.on_features(features("s", 0, 0, vec![1.0, 0.0])),
        None
    );
    assert_eq!(f.table.on_accepted(accepted("s", 0, 0, "w0", false)), None);
    assert_eq!(f.counters.get(counters::NOT_ACCEPTED), 1, "ghost's view 0");
    // View 1: camera-edge names w0 before w0's features come; ghost's again is refused at once.
    assert_eq!(f.table.on_accepted(accepted("s", 0, 1, "w0", false)), None);
    assert_eq!(f.counters.get(counters::NOT_ACCEPTED), 2, "ghost's view 1");
    assert_eq!(
        f.table
            .on_features(features_of("ghost", "s", 0, 1, vec![9.0, 9.0])),
        None
    );
    assert_eq!(f.counters.get(counters::NOT_ACCEPTED), 3);
    // A second acceptance naming another worker (a forged one) changes nothing.
    assert_eq!(
        f.table.on_accepted(accepted("s", 0, 1, "ghost", false)),
        None
    );
    assert_eq!(f.counters.get(counters::CONFLICTING_ACCEPTANCE), 1);
    let Some(Action::Decide(ready)) = f.table.on_features(features("s", 0, 1, vec![0.0, 1.0]))
    else {
        panic!("w0's last view completes the session");
    };
    assert!(ready.features.values().all(|v| v.worker == "w0"));
    assert_eq!(
        ready.features[&ViewRef { object: 0, view: 1 }].values,
        vec![0.0, 1.0]
    );
}

#[test]
fn a_workers_rejection_counts_only_as_camera_edge_takes_it() {
    let mut f = fixture(None);
    f.table.on_manifest(manifest("s", &[1, 1]));
    // A rejection on the bus is not an answer: only an acceptance that says so ends a view.
    assert_eq!(
        f.table
            .on_inbound(urs_protocol::Inbound::Rejected(rejected("s", 0, 0))),
        None
    );
    assert_eq!(f.table.missing("s").len(), 2);
    assert_eq!(answer(&mut f.table, features("s", 1, 0, vec![1.0])), None);
    // Camera-edge took ghost's rejection of view 0/0 (it sent ghost the frame): w0's features
    // for it are not used, and the session is decided without the view.
    f.table.on_features(features("s", 0, 0, vec![2.0]));
    let Some(Action::Decide(ready)) = f.table.on_accepted(accepted("s", 0, 0, "ghost", true))
    else {
        panic!("the rejection completes the session");
    };
    assert_eq!(ready.features.len(), 1);
    assert_eq!(f.counters.get(counters::NOT_ACCEPTED), 1);
}

#[test]
fn features_waiting_for_their_acceptance_are_bounded_per_view() {
    let mut f = fixture(None);
    f.table.on_manifest(manifest("s", &[1]));
    let n = urs_decide::MAX_CANDIDATES;
    for i in 0..n + 3 {
        f.table
            .on_features(features_of(&format!("w{}", i + 1), "s", 0, 0, vec![1.0]));
    }
    assert_eq!(f.counters.get(counters::SHED), 3);
    let size = urs_decide::feature_bytes(&features_of("w1", "s", 0, 0, vec![1.0]));
    assert_eq!(f.table.feature_bytes(), n * size);
    // The real worker's came too late to wait: the acceptance names it, and its features come
    // again (a state query's answer from camera-edge), and are taken then.
    f.table.on_accepted(accepted("s", 0, 0, "w0", false));
    assert_eq!(f.counters.get(counters::NOT_ACCEPTED), n as u64);
    assert_eq!(f.table.feature_bytes(), 0, "the others' bytes are freed");
    assert!(matches!(
        f.table.on_features(features("s", 0, 0, vec![1.0])),
        Some(Action::Decide(_))
    ));
}
