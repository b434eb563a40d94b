//! Property tests of the decoders (part of the normal test run, with a fixed seed so a run is
//! repeatable): arbitrary bytes, and valid encodings with bytes flipped, cut or grown, never make a
//! decoder panic or allocate without bound; whatever decodes is valid; and any message that
//! validates round-trips bit for bit.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use urs_protocol::*;

fn config() -> Config {
    Config {
        cases: 2000,
        rng_seed: RngSeed::Fixed(0x5552_5321),
        failure_persistence: None,
        ..Config::default()
    }
}

/// Decodes `bytes` as every message kind; a success must be a valid message.
fn decode_all(bytes: &[u8]) {
    fn one<M: Message>(bytes: &[u8]) {
        if let Ok(m) = decode::<M>(bytes) {
            assert!(m.validate().is_ok(), "decoded an invalid {:?}", M::KIND);
        }
    }
    one::<SessionManifest>(bytes);
    one::<Frame>(bytes);
    one::<Features>(bytes);
    one::<Decision>(bytes);
    one::<SessionError>(bytes);
    one::<ArmCommand>(bytes);
    one::<ArmStatus>(bytes);
    one::<FrameRejected>(bytes);
    one::<EStop>(bytes);
    one::<ViewRequest>(bytes);
    one::<ViewReply>(bytes);
    let _ = peek_header(bytes);
}

fn ident() -> impl Strategy<Value = String> {
    "[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"
}

fn features() -> impl Strategy<Value = Features> {
    (
        ident(),
        any::<u32>(),
        0u32..64,
        ident(),
        proptest::collection::vec(-1e6f32..1e6, 1..300),
        any::<u64>(),
    )
        .prop_map(|(session, object, view, worker, values, t)| Features {
            session,
            object,
            view,
            model_id: "efficientnet_lite0".into(),
            model_sha256: "ab".repeat(32),
            dim: values.len() as u32,
            values,
            worker,
            capture_ns: t,
            compute_us: t % 1_000_000,
        })
}

fn pose() -> impl Strategy<Value = Pose> {
    (
        -1.0f64..1.0,
        -1.0f64..1.0,
        0.0f64..0.5,
        -std::f64::consts::PI..std::f64::consts::PI,
    )
        .prop_map(|(x, y, z, w)| Pose {
            x_m: x,
            y_m: y,
            z_m: z,
            yaw_rad: w,
        })
}

fn manifest() -> impl Strategy<Value = SessionManifest> {
    (
        ident(),
        ident(),
        proptest::collection::vec((1u32..8, pose()), 1..40),
        any::<u64>(),
    )
        .prop_map(|(session, cell, objects, seed)| {
            let n = objects.len() as u32;
            SessionManifest {
                session,
                cell,
                created_ns: seed / 3,
                source: "property".into(),
                bins: 1 + seed as u32 % n,
                seed,
                clustering: ClusteringSpec::default(),
                objects: objects
                    .into_iter()
                    .enumerate()
                    .map(|(i, (views, pose))| ObjectSpec {
                        id: i as u32,
                        views,
                        pose,
                        label: None,
                    })
                    .collect(),
                feature_space: None,
            }
        })
}

/// A valid encoding changed in one of the ways a broken link or a hostile peer would.
#[derive(Debug, Clone)]
enum Damage {
    Flip { at: usize, xor: u8 },
    Cut { at: usize },
    Grow { at: usize, bytes: Vec<u8> },
    Huge { at: usize },
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        (any::<usize>(), 1u8..=255).prop_map(|(at, xor)| Damage::Flip { at, xor }),
        any::<usize>().prop_map(|at| Damage::Cut { at }),
        (
            any::<usize>(),
            proptest::collection::vec(any::<u8>(), 1..16)
        )
            .prop_map(|(at, bytes)| Damage::Grow { at, bytes }),
        any::<usize>().prop_map(|at| Damage::Huge { at }),
    ]
}

fn apply(mut bytes: Vec<u8>, d: &Damage) -> Vec<u8> {
    let n = bytes.len().max(1);
    match d {
        Damage::Flip { at, xor } => {
            let i = at % n;
            if let Some(b) = bytes.get_mut(i) {
                *b ^= xor;
            }
        }
        Damage::Cut { at } => bytes.truncate(at % n),
        Damage::Grow { at, bytes: extra } => {
            let i = at % n;
            bytes.splice(i..i, extra.iter().copied());
        }
        // A varint length prefix claiming 2^64 - 1 bytes, in the middle of the body.
        Damage::Huge { at } => {
            let i = at % n;
            let huge = [0xffu8, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff];
            bytes.splice(i..i, [0xfdu8].into_iter().chain(huge.into_iter().take(8)));
        }
    }
    bytes
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        decode_all(&bytes);
        // With a valid header in front, the body decoders see the garbage too.
        for kind in 1u8..=11 {
            let mut framed = b"URS".to_vec();
            framed.push(urs_protocol::FORMAT_VERSION);
            framed.push(kind);
            framed.extend_from_slice(&bytes);
            decode_all(&framed);
        }
    }

    #[test]
    fn features_round_trip_and_survive_damage(f in features(), d in damage()) {
        let bytes = encode(&f).unwrap();
        prop_assert_eq!(&decode::<Features>(&bytes).unwrap(), &f);
        decode_all(&apply(bytes, &d));
    }

    #[test]
    fn manifests_round_trip_and_survive_damage(m in manifest(), d in damage()) {
        let bytes = encode(&m).unwrap();
        prop_assert_eq!(&decode::<SessionManifest>(&bytes).unwrap(), &m);
        decode_all(&apply(bytes, &d));
    }

    #[test]
    fn non_finite_features_never_pass(f in features(), at in any::<usize>(), bad in prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY)]) {
        let mut f = f;
        let i = at % f.values.len();
        f.values[i] = bad;
        prop_assert!(encode(&f).is_err(), "the sender refuses it");
        // And a receiver refuses the same bytes from a sender that did not check.
        let mut good = f.clone();
        good.values[i] = 12345.0;
        let mut bytes = encode(&good).unwrap();
        let pos = bytes.windows(4).rposition(|w| w == 12345.0f32.to_le_bytes()).unwrap();
        bytes[pos..pos + 4].copy_from_slice(&bad.to_le_bytes());
        prop_assert!(decode::<Features>(&bytes).is_err());
    }
}
