//! Properties of MVEC, edge cases and every error path.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use urs_cluster::{
    adjusted_rand_index, agglomerative, agglomerative_precomputed, canonical_labels,
    condensed_index, mvec, nmi, purity, ClusterError, Linkage, Location, MvecConfig, MvecResult,
};

/// `n` objects around `k` centres, each with 1..=max_views noisy views.
fn multi_view_data(
    seed: u64,
    n: usize,
    k: usize,
    dim: usize,
    max_views: usize,
    noise: f32,
) -> Vec<Vec<Vec<f32>>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centers: Vec<Vec<f32>> = (0..k)
        .map(|_| (0..dim).map(|_| rng.random_range(-3.0f32..3.0)).collect())
        .collect();
    (0..n)
        .map(|i| {
            let views = rng.random_range(1..=max_views);
            (0..views)
                .map(|_| {
                    centers[i % k]
                        .iter()
                        .map(|c| c + rng.random_range(-noise..noise))
                        .collect()
                })
                .collect()
        })
        .collect()
}

fn as_refs(data: &[Vec<Vec<f32>>]) -> Vec<Vec<&[f32]>> {
    data.iter()
        .map(|views| views.iter().map(Vec::as_slice).collect())
        .collect()
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn assert_bit_identical(a: &MvecResult, b: &MvecResult) {
    assert_eq!(a.labels, b.labels);
    assert_eq!(bits(&a.coassociation), bits(&b.coassociation));
    assert_eq!(bits(&a.confidence), bits(&b.confidence));
}

#[test]
fn mvec_same_seed_is_bit_identical() {
    let data = multi_view_data(1, 20, 4, 16, 5, 4.0);
    let objects = as_refs(&data);
    for consensus_linkage in Linkage::ALL {
        let cfg = MvecConfig {
            partitions: 200,
            seed: 7,
            consensus_linkage,
            ..MvecConfig::default()
        };
        let a = mvec(&objects, 4, &cfg).unwrap();
        let b = mvec(&objects, 4, &cfg).unwrap();
        assert_bit_identical(&a, &b);
    }
}

#[test]
fn mvec_seed_changes_the_draws() {
    let data = multi_view_data(2, 20, 4, 16, 5, 6.0);
    let objects = as_refs(&data);
    let a = mvec(
        &objects,
        4,
        &MvecConfig {
            partitions: 100,
            seed: 1,
            ..MvecConfig::default()
        },
    )
    .unwrap();
    let b = mvec(
        &objects,
        4,
        &MvecConfig {
            partitions: 100,
            seed: 2,
            ..MvecConfig::default()
        },
    )
    .unwrap();
    assert_ne!(bits(&a.coassociation), bits(&b.coassociation));
}

#[test]
fn mvec_with_one_view_per_object_is_single_view_ward() {
    let data = multi_view_data(3, 25, 5, 12, 1, 5.0);
    let objects = as_refs(&data);
    let single: Vec<&[f32]> = objects.iter().map(|v| v[0]).collect();
    for k in [1, 2, 3, 5, 8, 25] {
        let ward = agglomerative(&single, k, Linkage::Ward).unwrap();
        let cfg = MvecConfig {
            partitions: 10,
            ..MvecConfig::default()
        };
        let result = mvec(&objects, k, &cfg).unwrap();
        assert_eq!(result.labels, ward, "k = {k}");
        assert!(result.coassociation.iter().all(|&c| c == 0.0 || c == 1.0));
        assert!(result.confidence.iter().all(|&c| c == 1.0));
    }
}

#[test]
fn coassociation_and_confidence_are_well_formed() {
    let data = multi_view_data(4, 18, 3, 8, 4, 5.0);
    let objects = as_refs(&data);
    let n = objects.len();
    let partitions = 64;
    for consensus_linkage in Linkage::ALL {
        let cfg = MvecConfig {
            partitions,
            consensus_linkage,
            seed: 11,
            ..MvecConfig::default()
        };
        let r = mvec(&objects, 3, &cfg).unwrap();
        assert_eq!(r.labels.len(), n);
        assert_eq!(r.coassociation.len(), n * n);
        assert_eq!(r.labels, canonical_labels(&r.labels));
        assert_eq!(r.labels.iter().max(), Some(&2), "exactly k clusters");
        for p in 0..n {
            assert_eq!(r.coassociation[p * n + p], 1.0);
            for q in 0..n {
                let c = r.coassociation[p * n + q];
                assert_eq!(c.to_bits(), r.coassociation[q * n + p].to_bits());
                assert!((0.0..=1.0).contains(&c));
                let count = c * partitions as f64;
                assert!(
                    (count - count.round()).abs() < 1e-9,
                    "CA is a multiple of 1/N"
                );
            }
        }
        for (p, &conf) in r.confidence.iter().enumerate() {
            assert!((0.0..=1.0).contains(&conf), "confidence {conf}");
            let others: Vec<usize> = (0..n)
                .filter(|&q| q != p && r.labels[q] == r.labels[p])
                .collect();
            let expected = if others.is_empty() {
                1.0
            } else {
                others
                    .iter()
                    .map(|&q| r.coassociation[p * n + q])
                    .sum::<f64>()
                    / others.len() as f64
            };
            assert!((conf - expected).abs() < 1e-12);
        }
    }
}

#[test]
fn singleton_consensus_clusters_have_full_confidence() {
    let data = multi_view_data(5, 6, 2, 4, 3, 1.0);
    let objects = as_refs(&data);
    let r = mvec(
        &objects,
        6,
        &MvecConfig {
            partitions: 20,
            ..MvecConfig::default()
        },
    )
    .unwrap();
    assert_eq!(r.labels, vec![0, 1, 2, 3, 4, 5]);
    assert!(r.confidence.iter().all(|&c| c == 1.0));
}

/// Pins the documented draw order: for t in 0..N, for i in 0..n,
/// `rng.random_range(0..m_i)`. Object 2's view decides whether it joins
/// object 0 or object 1, so CA[0][2] counts exactly the draws made for it.
#[test]
fn view_draw_order_is_the_documented_one() {
    let near_zero: [&[f32]; 3] = [&[0.0], &[0.1], &[0.2]];
    let near_ten: [&[f32]; 2] = [&[10.0], &[10.1]];
    let swinging: [&[f32]; 4] = [&[0.5], &[9.5], &[0.6], &[9.6]];
    let objects = vec![near_zero.to_vec(), near_ten.to_vec(), swinging.to_vec()];
    let cfg = MvecConfig {
        partitions: 1000,
        seed: 1234,
        ..MvecConfig::default()
    };
    let r = mvec(&objects, 2, &cfg).unwrap();

    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut joined_zero = 0usize;
    for _ in 0..cfg.partitions {
        let _ = rng.random_range(0..3usize);
        let _ = rng.random_range(0..2usize);
        joined_zero += usize::from(rng.random_range(0..4usize) % 2 == 0);
    }
    assert_eq!(r.coassociation[2], joined_zero as f64 / 1000.0);
    assert_eq!(r.coassociation[3 + 2], 1.0 - joined_zero as f64 / 1000.0);
    // A golden value: replays must keep deciding identically, so a rand or
    // rand_chacha upgrade that changes the stream has to fail here, loudly.
    assert_eq!(joined_zero, GOLDEN_JOINED_ZERO);
}

const GOLDEN_JOINED_ZERO: usize = 503;

#[test]
fn agglomerative_extremes_of_k() {
    let rows: Vec<Vec<f32>> = (0..7).map(|i| vec![i as f32, (i * i) as f32]).collect();
    let features: Vec<&[f32]> = rows.iter().map(Vec::as_slice).collect();
    for linkage in Linkage::ALL {
        assert_eq!(agglomerative(&features, 1, linkage).unwrap(), vec![0; 7]);
        assert_eq!(
            agglomerative(&features, 7, linkage).unwrap(),
            (0..7).collect::<Vec<_>>()
        );
        let two = agglomerative(&features, 2, linkage).unwrap();
        assert_eq!(two[0], 0);
        assert_eq!(two.iter().max(), Some(&1));
    }
    assert_eq!(
        agglomerative(&[&[1.0, 2.0]], 1, Linkage::Ward).unwrap(),
        vec![0]
    );
}

#[test]
fn precomputed_ward_on_euclidean_distances_equals_feature_ward() {
    let data = multi_view_data(6, 15, 3, 6, 1, 4.0);
    let rows: Vec<&[f32]> = data.iter().map(|v| v[0].as_slice()).collect();
    let n = rows.len();
    let mut condensed = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            let d: f64 = rows[i]
                .iter()
                .zip(rows[j])
                .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
                .sum();
            condensed.push(d.sqrt());
            assert_eq!(condensed.len() - 1, condensed_index(n, i, j));
        }
    }
    for k in [2, 3, 4] {
        assert_eq!(
            agglomerative_precomputed(&condensed, n, k, Linkage::Ward).unwrap(),
            agglomerative(&rows, k, Linkage::Ward).unwrap()
        );
    }
}

#[test]
fn extreme_but_finite_values_do_not_panic() {
    let big = vec![f32::MAX; 1280];
    let small = vec![f32::MIN; 1280];
    let zero = vec![0.0f32; 1280];
    let features: Vec<&[f32]> = vec![&big, &small, &zero, &big];
    for linkage in Linkage::ALL {
        let labels = agglomerative(&features, 2, linkage).unwrap();
        assert_eq!(labels[0], labels[3]);
    }
    let condensed = [1e100, 0.0, 1e100, 1e100, 0.0, 1e100];
    for linkage in Linkage::ALL {
        assert_eq!(
            agglomerative_precomputed(&condensed, 4, 2, linkage).unwrap(),
            vec![0, 1, 0, 1]
        );
    }
    // Identical points: every distance ties at zero.
    let same = vec![vec![1.5f32; 3]; 5];
    let same: Vec<&[f32]> = same.iter().map(Vec::as_slice).collect();
    for linkage in Linkage::ALL {
        let labels = agglomerative(&same, 3, linkage).unwrap();
        assert_eq!(labels.iter().max(), Some(&2));
    }
}

#[test]
fn config_serde_defaults() {
    let cfg: MvecConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(cfg, MvecConfig::default());
    assert_eq!(cfg.partitions, 1000);
    assert_eq!(cfg.view_linkage, Linkage::Ward);
    assert_eq!(cfg.consensus_linkage, Linkage::Ward);
    assert_eq!(cfg.seed, 0);
    let cfg: MvecConfig =
        serde_json::from_str(r#"{"consensus_linkage":"complete","seed":9}"#).unwrap();
    assert_eq!(cfg.consensus_linkage, Linkage::Complete);
    assert_eq!(cfg.seed, 9);
}

fn loc(object: usize, view: Option<usize>) -> Location {
    Location { object, view }
}

#[test]
fn agglomerative_errors() {
    let a = [1.0f32, 2.0, 3.0];
    let b = [4.0f32, 5.0];
    let nan = [1.0f32, 2.0, f32::NAN];
    let inf = [f32::NEG_INFINITY, 0.0, 0.0];
    assert!(matches!(
        agglomerative(&[], 1, Linkage::Ward),
        Err(ClusterError::EmptyInput { .. })
    ));
    assert_eq!(
        agglomerative(&[&a, &a], 0, Linkage::Ward),
        Err(ClusterError::InvalidK { k: 0, n: 2 })
    );
    assert_eq!(
        agglomerative(&[&a, &a], 3, Linkage::Ward),
        Err(ClusterError::InvalidK { k: 3, n: 2 })
    );
    let err = agglomerative(&[&a, &a, &b], 2, Linkage::Ward).unwrap_err();
    assert_eq!(
        err,
        ClusterError::DimensionMismatch {
            location: loc(2, None),
            expected: 3,
            found: 2
        }
    );
    assert_eq!(err.to_string(), "feature dimension mismatch at object 2: expected 3 (the dimension of the first feature vector), found 2");
    let err = agglomerative(&[&a, &nan], 1, Linkage::Average).unwrap_err();
    assert!(
        matches!(err, ClusterError::NonFinite { location, component: 2, value } if location == loc(1, None) && value.is_nan())
    );
    assert_eq!(
        err.to_string(),
        "non-finite feature value NaN at object 1, component 2"
    );
    let err = agglomerative(&[&inf, &a], 1, Linkage::Single).unwrap_err();
    assert_eq!(
        err,
        ClusterError::NonFinite {
            location: loc(0, None),
            component: 0,
            value: f32::NEG_INFINITY
        }
    );
    let empty: [f32; 0] = [];
    assert_eq!(
        agglomerative(&[&empty, &empty], 1, Linkage::Ward),
        Err(ClusterError::ZeroDimension {
            location: loc(0, None)
        })
    );
}

#[test]
fn precomputed_errors() {
    let d3 = [1.0, 2.0, 3.0];
    assert!(matches!(
        agglomerative_precomputed(&[], 0, 1, Linkage::Average),
        Err(ClusterError::EmptyInput { .. })
    ));
    assert_eq!(
        agglomerative_precomputed(&d3, 3, 0, Linkage::Average),
        Err(ClusterError::InvalidK { k: 0, n: 3 })
    );
    assert_eq!(
        agglomerative_precomputed(&d3, 3, 4, Linkage::Average),
        Err(ClusterError::InvalidK { k: 4, n: 3 })
    );
    assert_eq!(
        agglomerative_precomputed(&d3, 4, 2, Linkage::Average),
        Err(ClusterError::CondensedLength {
            len: 3,
            expected: 6,
            n: 4
        })
    );
    for (bad, idx, (i, j)) in [
        (f64::NAN, 1, (0, 2)),
        (f64::INFINITY, 2, (1, 2)),
        (-0.5, 0, (0, 1)),
        (1e101, 2, (1, 2)),
    ] {
        let mut d = d3;
        d[idx] = bad;
        match agglomerative_precomputed(&d, 3, 2, Linkage::Ward) {
            Err(ClusterError::InvalidDistance {
                i: ei,
                j: ej,
                value,
            }) => {
                assert_eq!((ei, ej), (i, j));
                assert_eq!(value.to_bits(), bad.to_bits());
            }
            other => panic!("{bad}: unexpected {other:?}"),
        }
    }
    assert_eq!(
        agglomerative_precomputed(&[], 1, 1, Linkage::Ward),
        Ok(vec![0])
    );
}

#[test]
fn mvec_errors() {
    let a = [1.0f32, 2.0];
    let b = [1.0f32, 2.0, 3.0];
    let nan = [f32::NAN, 0.0];
    let cfg = MvecConfig::default();
    assert!(matches!(
        mvec(&[], 1, &cfg),
        Err(ClusterError::EmptyInput { .. })
    ));
    let ok: Vec<Vec<&[f32]>> = vec![vec![&a], vec![&a, &a]];
    assert_eq!(
        mvec(&ok, 0, &cfg),
        Err(ClusterError::InvalidK { k: 0, n: 2 })
    );
    assert_eq!(
        mvec(&ok, 3, &cfg),
        Err(ClusterError::InvalidK { k: 3, n: 2 })
    );
    assert_eq!(
        mvec(
            &ok,
            1,
            &MvecConfig {
                partitions: 0,
                ..cfg.clone()
            }
        ),
        Err(ClusterError::ZeroPartitions)
    );
    let no_views: Vec<Vec<&[f32]>> = vec![vec![&a], vec![]];
    let err = mvec(&no_views, 1, &cfg).unwrap_err();
    assert_eq!(err, ClusterError::NoViews { object: 1 });
    assert_eq!(err.to_string(), "object 1 has no views");
    let mismatch: Vec<Vec<&[f32]>> = vec![vec![&a], vec![&a, &b]];
    let err = mvec(&mismatch, 1, &cfg).unwrap_err();
    assert_eq!(
        err,
        ClusterError::DimensionMismatch {
            location: loc(1, Some(1)),
            expected: 2,
            found: 3
        }
    );
    assert!(err.to_string().contains("object 1, view 1"), "{err}");
    let non_finite: Vec<Vec<&[f32]>> = vec![vec![&a, &nan], vec![&a]];
    let err = mvec(&non_finite, 1, &cfg).unwrap_err();
    assert!(
        matches!(err, ClusterError::NonFinite { location, component: 0, .. } if location == loc(0, Some(1)))
    );
    assert_eq!(
        err.to_string(),
        "non-finite feature value NaN at object 0, view 1, component 0"
    );
}

#[test]
fn metric_errors() {
    for f in [nmi, purity, adjusted_rand_index] {
        assert_eq!(
            f(&[0, 1], &[0]),
            Err(ClusterError::LabelLengthMismatch {
                true_len: 2,
                pred_len: 1
            })
        );
        assert!(matches!(f(&[], &[]), Err(ClusterError::EmptyInput { .. })));
    }
}

#[test]
fn linkage_parse_error() {
    let err = "median".parse::<Linkage>().unwrap_err();
    assert_eq!(
        err.to_string(),
        "unknown linkage 'median': expected one of ward, average, complete, single"
    );
}

#[test]
fn mvec_cancelled_gives_up_and_uncancelled_matches_mvec() {
    use std::sync::atomic::AtomicBool;
    let data = multi_view_data(6, 12, 3, 8, 3, 5.0);
    let objects = as_refs(&data);
    let cfg = MvecConfig {
        partitions: 50,
        ..MvecConfig::default()
    };
    assert_eq!(
        urs_cluster::mvec_cancellable(&objects, 3, &cfg, &AtomicBool::new(true)),
        Err(ClusterError::Cancelled)
    );
    let a = urs_cluster::mvec_cancellable(&objects, 3, &cfg, &AtomicBool::new(false)).unwrap();
    let b = mvec(&objects, 3, &cfg).unwrap();
    assert_bit_identical(&a, &b);
}
