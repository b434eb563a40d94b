//! Wire-format tests: round trips, and every malformed input rejected with the right error.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use urs_protocol::*;

fn manifest() -> SessionManifest {
    SessionManifest {
        session: "s1".into(),
        cell: "cell-a".into(),
        created_ns: 1_700_000_000_000_000_000,
        source: "test".into(),
        bins: 2,
        seed: 42,
        clustering: ClusteringSpec::default(),
        objects: (0..4)
            .map(|id| ObjectSpec {
                id,
                views: 2,
                pose: Pose {
                    x_m: 0.4,
                    y_m: 0.1 * id as f64,
                    z_m: 0.0,
                    yaw_rad: 0.0,
                },
                label: Some(format!("class{}", id % 2)),
            })
            .collect(),
        feature_space: None,
    }
}

fn features() -> Features {
    Features {
        session: "s1".into(),
        object: 1,
        view: 0,
        model_id: "efficientnet_lite0".into(),
        model_sha256: "ab".repeat(32),
        dim: 4,
        values: vec![0.0, 1.5, 2.0, 3.25],
        worker: "w0".into(),
        capture_ns: 5,
        compute_us: 9000,
    }
}

fn frame() -> Frame {
    Frame {
        session: "s1".into(),
        object: 0,
        view: 1,
        capture_ns: 7,
        encoding: ImageEncoding::Jpeg,
        width: 320,
        height: 240,
        data: vec![0xff, 0xd8, 0xff, 0xe0, 1, 2, 3],
        roi: None,
    }
}

#[test]
fn messages_round_trip() {
    let m = manifest();
    assert_eq!(decode::<SessionManifest>(&encode(&m).unwrap()).unwrap(), m);
    let f = features();
    assert_eq!(decode::<Features>(&encode(&f).unwrap()).unwrap(), f);
    let fr = frame();
    let bytes = encode(&fr).unwrap();
    // serde_bytes keeps the image as one length-prefixed blob, not one varint per byte.
    assert!(bytes.len() < fr.data.len() + 40, "{}", bytes.len());
    assert_eq!(decode::<Frame>(&bytes).unwrap(), fr);
    let d = Decision {
        memory: None,
        session: "s1".into(),
        cell: "cell-a".into(),
        method: Method::Mvec,
        clustering: ClusteringSpec::default(),
        bins: 2,
        seed: 42,
        model_sha256: "00".into(),
        features_used: 8,
        assignments: vec![
            Assignment {
                object: 0,
                bin: 0,
                confidence: 1.0,
            },
            Assignment {
                object: 1,
                bin: 1,
                confidence: 0.75,
            },
        ],
    };
    assert_eq!(decode::<Decision>(&encode(&d).unwrap()).unwrap(), d);
}

/// A decision made with the bin memory carries the memory's version as a trailer; one without
/// keeps the bytes decisions always had, so recordings made before the memory still decode (and
/// verify byte for byte), and a damaged trailer is refused, not ignored.
#[test]
fn the_memory_reference_is_a_trailer_only_when_present() {
    let bytes = |d: &Decision| encode(d).unwrap();
    let mut d = decode::<Decision>(&{
        let d = Decision {
            memory: None,
            session: "s1".into(),
            cell: "cell-a".into(),
            method: Method::SingleView,
            clustering: ClusteringSpec::default(),
            bins: 3,
            seed: 1,
            model_sha256: "00".into(),
            features_used: 1,
            assignments: vec![Assignment {
                object: 0,
                bin: 2,
                confidence: 1.0,
            }],
        };
        bytes(&d)
    })
    .unwrap();
    let plain = bytes(&d);
    // The bytes of a decision without memory: exactly the fields, nothing after them (the
    // layout before the memory existed: the last byte is the confidence's last byte).
    assert_eq!(&plain[plain.len() - 8..], &1.0f64.to_le_bytes());
    d.memory = Some(urs_protocol::MemoryRef {
        version: 12,
        digest: "ab".repeat(32),
    });
    let with = bytes(&d);
    assert_eq!(&with[..plain.len()], &plain[..]);
    assert!(with.len() > plain.len() + 64);
    assert_eq!(decode::<Decision>(&with).unwrap(), d);
    // A trailer cut short, or garbage after it, is an error.
    assert!(decode::<Decision>(&with[..with.len() - 1]).is_err());
    let mut extra = with.clone();
    extra.push(0);
    assert!(matches!(
        decode::<Decision>(&extra),
        Err(ProtocolError::TrailingBytes { .. })
    ));
    let mut bad_tag = plain.clone();
    bad_tag.push(7);
    assert!(decode::<Decision>(&bad_tag).is_err());
    // A trailer that says `None` is never written: refused, not a second encoding.
    let mut none = plain.clone();
    none.push(0);
    assert!(matches!(
        decode::<Decision>(&none),
        Err(ProtocolError::TrailingBytes { extra: 1, .. })
    ));
}

/// A manifest that declares its feature space carries it as a trailer; one that does not keeps
/// the bytes manifests always had (serde's layout of the fields before it), so recordings made
/// before the declaration decode, and digests of finished sessions kept on disk stay equal.
#[test]
fn the_feature_space_is_a_trailer_only_when_declared() {
    #[derive(serde::Serialize)]
    struct Before {
        session: String,
        cell: String,
        created_ns: u64,
        source: String,
        bins: u32,
        seed: u64,
        clustering: ClusteringSpec,
        objects: Vec<ObjectSpec>,
    }
    let mut m = manifest();
    let plain = encode(&m).unwrap();
    let before = Before {
        session: m.session.clone(),
        cell: m.cell.clone(),
        created_ns: m.created_ns,
        source: m.source.clone(),
        bins: m.bins,
        seed: m.seed,
        clustering: m.clustering,
        objects: m.objects.clone(),
    };
    let body = bincode::serde::encode_to_vec(&before, bincode::config::standard()).unwrap();
    assert_eq!(&plain[plain.len() - body.len()..], &body[..]);
    assert_eq!(decode::<SessionManifest>(&plain).unwrap(), m);

    m.feature_space = Some(FeatureSpace {
        model_id: "efficientnet_lite2_300+flip+sqrt+l2".into(),
        model_sha256: Some("ab".repeat(32)),
        dim: Some(1280),
    });
    let with = encode(&m).unwrap();
    assert_eq!(&with[..plain.len()], &plain[..]);
    assert_eq!(decode::<SessionManifest>(&with).unwrap(), m);
    // Cut short, or garbage after it: an error.
    assert!(decode::<SessionManifest>(&with[..with.len() - 1]).is_err());
    let mut extra = with.clone();
    extra.push(0);
    assert!(matches!(
        decode::<SessionManifest>(&extra),
        Err(ProtocolError::TrailingBytes { .. })
    ));
    // Only the parts it names are compared.
    let space = m.feature_space.clone().unwrap();
    let mut f = features();
    f.model_id = space.model_id.clone();
    f.model_sha256 = "ab".repeat(32);
    f.values = vec![0.5; 1280];
    f.dim = 1280;
    assert!(space.holds(&f));
    assert_eq!(FeatureSpace::of(&f), space);
    f.values.pop();
    assert!(!space.holds(&f));
    let loose = FeatureSpace {
        model_sha256: None,
        dim: None,
        ..space.clone()
    };
    assert!(loose.holds(&f));
    f.model_id = "efficientnet_lite0+flip+sqrt+l2".into();
    assert!(!loose.holds(&f));
    assert_eq!(
        space.to_string(),
        format!(
            "efficientnet_lite2_300+flip+sqrt+l2@{}/1280",
            "ab".repeat(32)
        )
    );
    // A declaration with a bad part is refused at both ends.
    for bad in [
        FeatureSpace {
            model_id: "a/b".into(),
            ..loose.clone()
        },
        FeatureSpace {
            dim: Some(0),
            ..loose.clone()
        },
        FeatureSpace {
            dim: Some(limits::MAX_FEATURE_DIM as u32 + 1),
            ..loose.clone()
        },
    ] {
        m.feature_space = Some(bad);
        assert!(encode(&m).is_err());
    }
}

#[test]
fn bin_memory_states_and_emptied_events_round_trip_and_are_checked() {
    use urs_protocol::{BinMemoryState, BinSummary, BinsEmptied, MemoryCause};
    let state = BinMemoryState {
        cell: "cell-a".into(),
        version: 3,
        digest: "cd".repeat(32),
        cause: MemoryCause::Session {
            session: "s3".into(),
            used_version: 2,
        },
        model_sha256: "00".into(),
        capacity: 64,
        seed: 0,
        bins: vec![
            BinSummary {
                placed: 5,
                items: 5,
                sessions: vec!["s1".into(), "s3".into()],
                centroid: vec![0.5, 0.25],
            },
            BinSummary {
                placed: 0,
                items: 0,
                sessions: vec![],
                centroid: vec![],
            },
        ],
    };
    assert_eq!(
        decode::<BinMemoryState>(&encode(&state).unwrap()).unwrap(),
        state
    );
    let mut bad = state.clone();
    bad.bins[1].centroid = vec![1.0, 2.0, 3.0];
    bad.bins[1].items = 1;
    assert!(encode(&bad).is_err(), "centroids of two sizes");
    let mut bad = state.clone();
    bad.bins[0].centroid[0] = f32::NAN;
    assert!(encode(&bad).is_err(), "a NaN centroid");
    let mut bad = state.clone();
    bad.bins.clear();
    assert!(encode(&bad).is_err(), "no bins");
    let e = BinsEmptied {
        cell: "cell-a".into(),
        bin: Some(1),
        event: "op-1".into(),
        operator: "station 2".into(),
        created_ns: 5,
    };
    assert_eq!(decode::<BinsEmptied>(&encode(&e).unwrap()).unwrap(), e);
    for (key, ok) in [
        ("urs/cell-a/bins/empty/1", true),
        ("urs/cell-a/bins/empty/2", false),
        ("urs/cell-a/bins/empty/all", false),
        ("urs/cell-b/bins/empty/1", false),
    ] {
        assert_eq!(
            urs_protocol::decode_keyed(key, &encode(&e).unwrap()).is_ok(),
            ok,
            "{key}"
        );
    }
    assert_eq!(
        urs_protocol::Key::parse("urs/c/bins/empty/all").unwrap(),
        urs_protocol::Key::BinsEmptied {
            cell: "c".into(),
            bin: None
        }
    );
    assert!(urs_protocol::Key::parse("urs/c/bins/empty/07").is_err());
    assert_eq!(
        urs_protocol::Key::parse("urs/c/bins/memory")
            .unwrap()
            .to_string(),
        "urs/c/bins/memory"
    );
}

#[test]
fn header_is_checked() {
    let bytes = encode(&features()).unwrap();
    assert_eq!(
        peek_header(&bytes).unwrap(),
        Header {
            version: FORMAT_VERSION,
            kind: MessageKind::Features
        }
    );
    assert!(matches!(
        decode::<Features>(&bytes[..3]),
        Err(ProtocolError::Truncated { .. })
    ));
    let mut other_version = bytes.clone();
    other_version[3] = FORMAT_VERSION + 1;
    let err = decode::<Features>(&other_version).unwrap_err();
    assert_eq!(
        err,
        ProtocolError::UnsupportedVersion {
            found: FORMAT_VERSION + 1,
            supported: FORMAT_VERSION
        }
    );
    assert!(err
        .to_string()
        .contains("unsupported message format version"));
    let mut bad_magic = bytes.clone();
    bad_magic[0] = b'X';
    assert!(matches!(
        decode::<Features>(&bad_magic),
        Err(ProtocolError::BadMagic { .. })
    ));
    let mut unknown_kind = bytes.clone();
    unknown_kind[4] = 200;
    assert_eq!(
        decode::<Features>(&unknown_kind),
        Err(ProtocolError::UnknownKind(200))
    );
    assert!(matches!(
        decode::<Frame>(&bytes),
        Err(ProtocolError::WrongKind { .. })
    ));
}

#[test]
fn every_truncation_is_an_error_not_a_panic() {
    let bytes = encode(&manifest()).unwrap();
    for len in 0..bytes.len() {
        assert!(
            decode::<SessionManifest>(&bytes[..len]).is_err(),
            "len {len}"
        );
    }
    let mut trailing = bytes.clone();
    trailing.push(0);
    assert!(matches!(
        decode::<SessionManifest>(&trailing),
        Err(ProtocolError::TrailingBytes { extra: 1, .. })
    ));
}

#[test]
fn lying_length_prefix_is_refused_without_allocating() {
    // Header, then a session string claiming u64::MAX bytes (bincode varint 0xFF + 8 bytes).
    let mut bytes = encode(&features()).unwrap()[..5].to_vec();
    bytes.push(0xff);
    bytes.extend_from_slice(&u64::MAX.to_le_bytes());
    assert!(matches!(
        decode::<Features>(&bytes),
        Err(ProtocolError::Malformed { .. })
    ));
}

#[test]
fn oversized_messages_are_refused() {
    let mut f = features();
    f.values = vec![0.5; 100_000];
    f.dim = 100_000;
    assert!(encode(&f).is_err());
    let mut huge = encode(&features()).unwrap();
    huge.resize(MessageKind::Features.size_limit() + 1, 0);
    assert!(matches!(
        decode::<Features>(&huge),
        Err(ProtocolError::TooLarge { .. })
    ));
}

#[test]
fn invalid_features_are_refused_by_both_ends() {
    let mut nan = features();
    nan.values[2] = f32::NAN;
    let err = encode(&nan).unwrap_err().to_string();
    assert!(err.contains("value 2 is not finite"), "{err}");
    let mut inf = features();
    inf.values[0] = f32::INFINITY;
    assert!(encode(&inf).is_err());
    let mut wrong_dim = features();
    wrong_dim.dim = 5;
    assert!(encode(&wrong_dim)
        .unwrap_err()
        .to_string()
        .contains("dim says 5"));
    // A peer that skips validation still cannot get NaN past a reader: bypass `encode` by
    // patching the bytes of a valid message (1.5f32 -> NaN).
    let bytes = encode(&features()).unwrap();
    let pos = bytes
        .windows(4)
        .position(|w| w == 1.5f32.to_le_bytes())
        .unwrap();
    let mut patched = bytes.clone();
    patched[pos..pos + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let err = decode::<Features>(&patched).unwrap_err();
    assert!(
        matches!(
            err,
            ProtocolError::Invalid {
                kind: MessageKind::Features,
                reason: urs_protocol::Invalid::NonFiniteValue { index: 1, .. },
            }
        ),
        "{err:?}"
    );
    // The typed reason is the error's source, with the same text as the message's tail.
    let source = std::error::Error::source(&err).expect("a source");
    assert_eq!(source.to_string(), "value 1 is not finite (NaN)");
    assert_eq!(
        err.to_string(),
        "invalid Features message: value 1 is not finite (NaN)"
    );
}

#[test]
fn invalid_manifests_are_refused() {
    let mut m = manifest();
    m.bins = 0;
    assert!(encode(&m).is_err());
    m.bins = urs_protocol::limits::MAX_BINS + 1;
    assert!(encode(&m).is_err());
    // More bins than objects: a small batch of a shift into the cell's bins.
    m.bins = 5;
    assert!(encode(&m).is_ok());
    let mut m = manifest();
    m.objects[1].id = 0;
    assert!(encode(&m).unwrap_err().to_string().contains("listed twice"));
    assert!(matches!(
        encode(&m),
        Err(ProtocolError::Invalid {
            reason: urs_protocol::Invalid::DuplicateObject { object: 0 },
            ..
        })
    ));
    let mut m = manifest();
    m.session = "a/b".into();
    assert!(encode(&m).is_err());
    let mut m = manifest();
    m.objects[0].pose.x_m = f64::NAN;
    assert!(encode(&m).is_err());
    let mut m = manifest();
    m.objects[0].views = 0;
    assert!(encode(&m).is_err());
}

#[test]
fn resolved_method_follows_views() {
    let mut m = manifest();
    assert_eq!(m.resolved_method(), Method::Mvec);
    for o in &mut m.objects {
        o.views = 1;
    }
    assert_eq!(m.resolved_method(), Method::SingleView);
    m.clustering.method = Method::Mvec;
    assert_eq!(m.resolved_method(), Method::Mvec);
    assert_eq!(m.frame_count(), 4);
}

#[test]
fn a_frame_region_must_lie_inside_the_image() {
    let mut f = frame();
    f.roi = Some(Roi {
        x: 10,
        y: 20,
        width: 100,
        height: 100,
    });
    assert_eq!(decode::<Frame>(&encode(&f).unwrap()).unwrap(), f);
    for bad in [
        Roi {
            x: 0,
            y: 0,
            width: 0,
            height: 10,
        },
        Roi {
            x: 300,
            y: 0,
            width: 21,
            height: 10,
        },
        Roi {
            x: 0,
            y: u32::MAX,
            width: 1,
            height: 1,
        },
    ] {
        f.roi = Some(bad);
        let err = encode(&f).unwrap_err().to_string();
        assert!(err.contains("region"), "{err}");
    }
}
