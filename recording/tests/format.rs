//! The recording format: what is written reads back, the same input gives the same bytes (the
//! committed recordings are reproduced exactly), files split, damaged files recover.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use urs_protocol::{
    encode, Assignment, ClusteringSpec, Decision, Features, Frame, ImageEncoding, Inbound, Key,
    Method, NodeConfig,
};
use urs_recording::{
    recover, split_path, viz_camera_topic, McapSink, Recording, RecordingError, SplitPolicy,
    SplitWriter,
};

fn frame(session: &str, object: u32, data: Vec<u8>) -> Frame {
    Frame {
        session: session.into(),
        object,
        view: 0,
        capture_ns: 1_500_000_000 + u64::from(object),
        encoding: ImageEncoding::Jpeg,
        width: 4,
        height: 4,
        data,
        roi: None,
    }
}

fn frame_key(cell: &str, session: &str, object: u32) -> String {
    Key::Frame {
        cell: cell.into(),
        session: session.into(),
        worker: "w".into(),
        object,
        view: 0,
    }
    .to_string()
}

fn committed(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../recordings")
        .join(name)
}

#[test]
fn messages_read_back_with_their_schemas_and_viewable_copies() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub/a.mcap");
    let mut sink = McapSink::create(&path, BTreeMap::from([("k".into(), "v".into())])).unwrap();
    let f = frame("s", 0, vec![1, 2, 3]);
    let kind = sink
        .write(&frame_key("c", "s", 0), &encode(&f).unwrap(), 10, 9)
        .unwrap();
    assert_eq!(kind, Some(urs_protocol::MessageKind::Frame));
    // A frame whose key names another object is recorded raw, without a viewable copy.
    let kind = sink
        .write(&frame_key("c", "s", 7), &encode(&f).unwrap(), 11, 11)
        .unwrap();
    assert_eq!(kind, Some(urs_protocol::MessageKind::Frame));
    let d = Decision {
        session: "s".into(),
        cell: "c".into(),
        method: Method::SingleView,
        clustering: ClusteringSpec::default(),
        bins: 2,
        seed: 1,
        model_sha256: "ab".into(),
        features_used: 1,
        assignments: vec![Assignment {
            object: 0,
            bin: 1,
            confidence: 1.0,
        }],
    };
    let dkey = Key::Decision {
        cell: "c".into(),
        session: "s".into(),
    }
    .to_string();
    sink.write(&dkey, &encode(&d).unwrap(), 12, 12).unwrap();
    assert_eq!(sink.write("other/key", b"not urs", 13, 13).unwrap(), None);
    let summary = sink.finish().unwrap();
    // 2 frames + 1 frame copy + decision + decision copy + the raw payload.
    assert_eq!(summary.messages, 6);

    let rec = Recording::open(&path).unwrap();
    assert_eq!(rec.messages.len(), 6);
    assert_eq!(rec.metadata["urs"]["k"], "v");
    assert_eq!(
        rec.metadata["urs"]["format_version"],
        urs_protocol::FORMAT_VERSION.to_string()
    );
    let copies: Vec<_> = rec
        .messages
        .iter()
        .filter(|m| m.topic == viz_camera_topic("c"))
        .collect();
    assert_eq!(copies.len(), 1);
    assert_eq!(
        copies[0].schema.as_deref(),
        Some("foxglove.CompressedImage")
    );
    let doc: serde_json::Value = serde_json::from_slice(&copies[0].data).unwrap();
    assert_eq!(doc["frame_id"], "s/object-0/view-0");
    assert_eq!(doc["timestamp"]["sec"], 1);
    assert_eq!(rec.urs_messages().count(), 3, "two frames and the decision");
    let decoded: Vec<_> = rec.decoded().collect();
    assert!(matches!(decoded[0].1, Ok((_, Inbound::Frame(_)))));
    assert!(decoded[1].1.is_err(), "key and body disagree");
    assert!(matches!(decoded[2].1, Ok((_, Inbound::Decision(_)))));
    let raw = rec
        .messages
        .iter()
        .find(|m| m.topic == "other/key")
        .unwrap();
    assert_eq!(raw.schema, None);
    assert_eq!(raw.encoding, "application/octet-stream");
}

#[test]
fn node_configurations_are_recorded_and_listed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.mcap");
    let c = NodeConfig {
        cell: "c".into(),
        role: "arm-bridge".into(),
        id: "arm0".into(),
        started_ns: 5,
        version: "0.1.0".into(),
        config_json: r#"{"tool_m":0.2}"#.into(),
    };
    let key = Key::NodeConfig {
        cell: "c".into(),
        role: "arm-bridge".into(),
        id: "arm0".into(),
    }
    .to_string();
    let mut sink = McapSink::create(&path, BTreeMap::new()).unwrap();
    sink.write(&key, &encode(&c).unwrap(), 1, 1).unwrap();
    sink.finish().unwrap();
    let rec = Recording::open(&path).unwrap();
    assert_eq!(rec.messages[0].schema.as_deref(), Some("urs.NodeConfig"));
    assert_eq!(rec.node_configs(), vec![c]);
}

#[test]
fn the_same_input_gives_the_same_file_as_the_committed_recordings() {
    for name in ["single-view.mcap", "multi-view.mcap", "worker-lost.mcap"] {
        let original = committed(name);
        let rec = Recording::open(&original).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let copy = dir.path().join(name);
        let metadata = rec.metadata.get("urs").cloned().unwrap_or_default();
        let mut sink = McapSink::create(&copy, metadata).unwrap();
        // The recorder's input: the urs messages as they arrived; the copies are made again.
        for m in rec.urs_messages() {
            sink.write(&m.topic, &m.data, m.log_time_ns, m.publish_time_ns)
                .unwrap();
        }
        sink.finish().unwrap();
        let (a, b) = (
            std::fs::read(&original).unwrap(),
            std::fs::read(&copy).unwrap(),
        );
        assert!(
            a == b,
            "{name}: {} bytes recorded, {} rewritten",
            a.len(),
            b.len()
        );
    }
}

#[test]
fn a_split_recording_has_every_message_in_exactly_one_complete_file() {
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("split.mcap");
    let mut w = SplitWriter::create(
        &base,
        BTreeMap::new(),
        false,
        SplitPolicy {
            max_bytes: Some(10_000),
            max_span_ns: None,
        },
    )
    .unwrap();
    for i in 0..30 {
        let f = frame("s", i, vec![7; 1000]);
        w.write(
            &frame_key("c", "s", i),
            &encode(&f).unwrap(),
            u64::from(i),
            0,
        )
        .unwrap();
    }
    assert!(w.part() >= 2);
    let summary = w.finish().unwrap();
    assert_eq!(summary.messages, 30);
    assert_eq!(summary.files[0], base);
    assert_eq!(summary.files[1], split_path(&base, 1));
    let total: usize = summary
        .files
        .iter()
        .map(|f| Recording::open(f).unwrap().messages.len())
        .sum();
    assert_eq!(total, 30);

    // By time span: a new file every 10 ns of log time.
    let base = dir.path().join("span.mcap");
    let mut w = SplitWriter::create(
        &base,
        BTreeMap::new(),
        true,
        SplitPolicy {
            max_bytes: None,
            max_span_ns: Some(10),
        },
    )
    .unwrap();
    for i in 0..30 {
        let f = Features {
            session: "s".into(),
            object: i,
            view: 0,
            model_id: "m".into(),
            model_sha256: "00".into(),
            dim: 1,
            values: vec![0.5],
            worker: "w".into(),
            capture_ns: 0,
            compute_us: 0,
        };
        let key = Key::Features {
            cell: "c".into(),
            session: "s".into(),
            object: i,
            view: 0,
        }
        .to_string();
        w.write(&key, &encode(&f).unwrap(), u64::from(i), 0)
            .unwrap();
    }
    assert_eq!(w.finish().unwrap().files.len(), 3);
}

#[test]
fn a_truncated_recording_is_refused_and_recovered() {
    let dir = tempfile::tempdir().unwrap();
    let original = committed("single-view.mcap");
    let bytes = std::fs::read(&original).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    assert!(matches!(
        Recording::open(&cut),
        Err(RecordingError::Damaged { .. })
    ));
    let fixed = dir.path().join("fixed.mcap");
    let report = recover(&cut, &fixed).unwrap();
    assert!(report.was_damaged);
    let rec = Recording::open(&fixed).unwrap();
    assert_eq!(rec.messages.len() as u64, report.messages);
    assert!(report.messages > 0);
    assert!(rec.metadata["urs"].contains_key("recovered_from"));

    // A complete file is copied as is.
    let again = dir.path().join("again.mcap");
    let report = recover(&original, &again).unwrap();
    assert!(!report.was_damaged);
    assert_eq!(
        report.messages as usize,
        Recording::open(&original).unwrap().messages.len()
    );

    let not = dir.path().join("not.mcap");
    std::fs::write(&not, b"hello, this is not an MCAP file at all").unwrap();
    let e = Recording::open(&not).unwrap_err();
    assert!(matches!(e, RecordingError::NotMcap { .. }), "{e:?}");
    assert!(matches!(
        Recording::open(&dir.path().join("absent.mcap")),
        Err(RecordingError::Io { .. })
    ));
}
