//! Agreement with scikit-learn 1.9 on the fixtures written by
//! `tools/gen_cluster_fixtures.py` (see its header for how they were made).
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::path::PathBuf;

use serde::Deserialize;
use urs_cluster::{
    adjusted_rand_index, agglomerative, agglomerative_blocked, agglomerative_precomputed,
    canonical_labels, nmi, purity, Linkage,
};

#[derive(Deserialize)]
struct Case {
    k: usize,
    linkage: Linkage,
    labels: Vec<usize>,
}

#[derive(Deserialize)]
struct FeatureDataset {
    name: String,
    /// Built with exact ties on purpose (see the generator's header).
    ties: bool,
    dim: usize,
    /// IEEE bit patterns, so the values are exactly those sklearn clustered.
    features_f32_bits: Vec<Vec<u32>>,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct FeatureFile {
    datasets: Vec<FeatureDataset>,
}

#[derive(Deserialize)]
struct PrecomputedDataset {
    name: String,
    /// Built with exact ties on purpose (see the generator's header).
    ties: bool,
    n: usize,
    condensed_f64_bits: Vec<u64>,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct PrecomputedFile {
    datasets: Vec<PrecomputedDataset>,
}

#[derive(Deserialize)]
struct MetricCase {
    name: String,
    labels_true: Vec<usize>,
    labels_pred: Vec<usize>,
    nmi: f64,
    ari: f64,
    purity: f64,
}

#[derive(Deserialize)]
struct MetricFile {
    cases: Vec<MetricCase>,
}

fn load<T: serde::de::DeserializeOwned>(name: &str) -> T {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Counts cases and collects every disagreement before failing, so one run
/// shows them all.
#[derive(Default)]
struct Tally {
    checked: usize,
    tied: usize,
    failures: Vec<String>,
}

impl Tally {
    fn labels(&mut self, what: String, ties: bool, got: Vec<usize>, sklearn: &[usize]) {
        self.checked += 1;
        self.tied += usize::from(ties);
        let want = canonical_labels(sklearn);
        if got != want {
            let kind = if ties { "tied" } else { "tie-free" };
            self.failures
                .push(format!("{what} ({kind}): got {got:?}, sklearn {want:?}"));
        }
    }

    fn finish(self, kind: &str, min_cases: usize) {
        println!(
            "{kind}: {} cases ({} tie-heavy) checked, {} disagree",
            self.checked,
            self.tied,
            self.failures.len()
        );
        assert!(
            self.checked >= min_cases,
            "{kind}: only {} cases",
            self.checked
        );
        assert!(
            self.failures.is_empty(),
            "{kind}: {} of {} cases disagree with sklearn:\n{}",
            self.failures.len(),
            self.checked,
            self.failures.join("\n")
        );
    }
}

#[test]
fn agglomerative_matches_sklearn() {
    let file: FeatureFile = load("agglomerative.json");
    let mut tally = Tally::default();
    for ds in &file.datasets {
        let rows: Vec<Vec<f32>> = ds
            .features_f32_bits
            .iter()
            .map(|r| r.iter().map(|&b| f32::from_bits(b)).collect())
            .collect();
        assert!(
            rows.iter().all(|r| r.len() == ds.dim),
            "{}: ragged features",
            ds.name
        );
        let features: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
        for case in &ds.cases {
            let got = agglomerative(&features, case.k, case.linkage).unwrap();
            tally.labels(
                format!("{} k={} {}", ds.name, case.k, case.linkage),
                ds.ties,
                got,
                &case.labels,
            );
        }
    }
    tally.finish("agglomerative", 100);
}

/// The blocked matrix-product distances give the exact path's labels on every committed
/// fixture, tie-heavy ones included (and so scikit-learn's).
#[test]
fn blocked_agglomerative_matches_sklearn() {
    let file: FeatureFile = load("agglomerative.json");
    let mut tally = Tally::default();
    for ds in &file.datasets {
        let rows: Vec<Vec<f32>> = ds
            .features_f32_bits
            .iter()
            .map(|r| r.iter().map(|&b| f32::from_bits(b)).collect())
            .collect();
        let features: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
        for case in &ds.cases {
            let got = agglomerative_blocked(&features, case.k, case.linkage).unwrap();
            assert_eq!(
                got,
                agglomerative(&features, case.k, case.linkage).unwrap(),
                "{} k={} {}: blocked and exact paths disagree",
                ds.name,
                case.k,
                case.linkage
            );
            tally.labels(
                format!("{} k={} {} (blocked)", ds.name, case.k, case.linkage),
                ds.ties,
                got,
                &case.labels,
            );
        }
    }
    tally.finish("agglomerative_blocked", 100);
}

#[test]
fn precomputed_matches_sklearn() {
    let file: PrecomputedFile = load("precomputed.json");
    let mut tally = Tally::default();
    for ds in &file.datasets {
        let condensed: Vec<f64> = ds
            .condensed_f64_bits
            .iter()
            .map(|&b| f64::from_bits(b))
            .collect();
        for case in &ds.cases {
            let got = agglomerative_precomputed(&condensed, ds.n, case.k, case.linkage).unwrap();
            tally.labels(
                format!("{} k={} {}", ds.name, case.k, case.linkage),
                ds.ties,
                got,
                &case.labels,
            );
        }
    }
    tally.finish("precomputed", 80);
}

#[test]
fn metrics_match_sklearn() {
    let file: MetricFile = load("metrics.json");
    let mut failures = Vec::new();
    for case in &file.cases {
        let (t, p) = (&case.labels_true, &case.labels_pred);
        let got = [
            ("nmi", nmi(t, p).unwrap(), case.nmi),
            ("ari", adjusted_rand_index(t, p).unwrap(), case.ari),
            ("purity", purity(t, p).unwrap(), case.purity),
        ];
        for (metric, ours, theirs) in got {
            if (ours - theirs).abs() > 1e-9 {
                failures.push(format!(
                    "{} {metric}: got {ours}, sklearn {theirs}",
                    case.name
                ));
            }
        }
    }
    println!(
        "metrics: {} label pairs x 3 metrics checked, {} disagree",
        file.cases.len(),
        failures.len()
    );
    assert!(file.cases.len() >= 16);
    assert!(
        failures.is_empty(),
        "metrics disagree with sklearn:\n{}",
        failures.join("\n")
    );
}
