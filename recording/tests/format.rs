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
    recover, split_path, Dropped, McapSink, Output, Recording, RecordingError, SinkOptions,
    SplitPolicy, SplitWriter,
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
    let mut sink = McapSink::create(&path, BTreeMap::from([("k".into(), "v".into())]))
        .unwrap()
        .without_viz();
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
        memory: None,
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
    // 2 frames + decision + the raw payload, on a channel per cell and kind; the frame its key
    // agrees with is the cell's camera image (stored once, even without viewable copies).
    assert_eq!(summary.messages, 4);
    assert_eq!(
        summary.per_channel.keys().collect::<Vec<_>>(),
        [
            "/urs/c/camera",
            "urs/_/unparsed",
            "urs/c/Decision",
            "urs/c/Frame"
        ]
    );

    let rec = Recording::open(&path).unwrap();
    assert_eq!(rec.messages.len(), 4);
    assert_eq!(rec.metadata["urs"]["k"], "v");
    assert_eq!(
        rec.metadata["urs"]["format_version"],
        urs_protocol::FORMAT_VERSION.to_string()
    );
    // Every message has the key it arrived on back, whatever its channel.
    let topics: Vec<(&str, &str)> = rec
        .messages
        .iter()
        .map(|m| (m.topic.as_str(), m.channel.as_str()))
        .collect();
    assert_eq!(
        topics,
        [
            (frame_key("c", "s", 0).as_str(), "/urs/c/camera"),
            (frame_key("c", "s", 7).as_str(), "urs/c/Frame"),
            (dkey.as_str(), "urs/c/Decision"),
            ("other/key", "urs/_/unparsed"),
        ]
    );
    assert_eq!(rec.messages[0].schema.as_deref(), Some("urs.Frame"));
    // Both frames come back bit for bit, whichever way they were stored.
    assert_eq!(rec.messages[0].data, encode(&f).unwrap());
    assert_eq!(rec.messages[1].data, encode(&f).unwrap());
    assert_eq!(rec.urs_messages().count(), 3, "two frames and the decision");
    let decoded: Vec<_> = rec.decoded().collect();
    assert!(matches!(decoded[0].1, Ok((_, Inbound::Frame(_)))));
    assert!(decoded[1].1.is_err(), "key and body disagree");
    assert!(matches!(decoded[2].1, Ok((_, Inbound::Decision(_)))));
    let raw = &rec.messages[3];
    assert_eq!(raw.schema, None);
    assert_eq!(raw.encoding, "application/octet-stream");
    assert_eq!(raw.data, b"not urs");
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

/// The committed recordings are in the first layout (a channel per key): they read, and
/// rewritten in the keyed layout they give the same messages (keys, bytes, times), the same
/// file each time.
#[test]
fn the_committed_recordings_read_and_rewrite_to_the_same_messages_and_bytes() {
    for name in ["single-view.mcap", "multi-view.mcap", "worker-lost.mcap"] {
        let original = committed(name);
        let rec = Recording::open(&original).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut files = Vec::new();
        for i in 0..2 {
            let copy = dir.path().join(format!("{i}-{name}"));
            let metadata = rec.metadata.get("urs").cloned().unwrap_or_default();
            let mut sink = McapSink::create(&copy, metadata).unwrap();
            // The recorder's input: the urs messages as they arrived.
            for m in rec.urs_messages() {
                sink.write(&m.topic, &m.data, m.log_time_ns, m.publish_time_ns)
                    .unwrap();
            }
            let summary = sink.finish().unwrap();
            // The kinds' channels and the viewable copies' (a handful).
            assert!(summary.per_channel.len() <= 24, "{:?}", summary.per_channel);
            files.push(copy);
        }
        let (a, b) = (
            std::fs::read(&files[0]).unwrap(),
            std::fs::read(&files[1]).unwrap(),
        );
        assert!(a == b, "{name}: the same input gave different files");
        let again = Recording::open(&files[0]).unwrap();
        let fields = |r: &Recording| -> Vec<(String, Vec<u8>, u64, u64)> {
            r.urs_messages()
                .map(|m| {
                    (
                        m.topic.clone(),
                        m.data.clone(),
                        m.log_time_ns,
                        m.publish_time_ns,
                    )
                })
                .collect()
        };
        assert_eq!(fields(&rec), fields(&again), "{name}");
        assert!(rec.urs_messages().count() > 100);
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
            ..SplitPolicy::default()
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
            max_span_ns: Some(10),
            ..SplitPolicy::default()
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
            worker: Some("w".into()),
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

    // A complete file is copied whole, less the first layout's image copies (28 frames, 28
    // copies: each frame is now its own image).
    let again = dir.path().join("again.mcap");
    let report = recover(&original, &again).unwrap();
    assert!(!report.was_damaged);
    assert_eq!(report.image_copies_dropped, 28);
    assert_eq!(
        (report.messages + report.image_copies_dropped) as usize,
        Recording::open(&original).unwrap().messages.len()
    );

    // A committed recording is of the first layout (a channel per key, every frame's JPEG also
    // as a separate foxglove.CompressedImage): recovered, each frame is its own image, once.
    let multi = committed("multi-view.mcap");
    let bytes = std::fs::read(&multi).unwrap();
    let cut = dir.path().join("cut-multi.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let fixed = dir.path().join("fixed-multi.mcap");
    let report = recover(&cut, &fixed).unwrap();
    let images = |path: &std::path::Path| {
        let mut reader = urs_recording::MessageReader::open(path).unwrap();
        let (mut frames, mut copies) = (0u64, 0u64);
        for m in reader.by_ref() {
            let m = m.unwrap();
            if m.is_urs() && m.topic.contains("/frame/") {
                frames += 1;
            } else if m.schema.as_deref() == Some("foxglove.CompressedImage") {
                copies += 1;
            }
        }
        (frames, copies)
    };
    assert_eq!(images(&multi), (112, 112), "the old layout holds both");
    let (frames, copies) = images(&fixed);
    assert!(frames > 0, "frames recovered");
    assert_eq!(copies, 0, "no separate copy of a frame's image");
    // Each copy was written right after its frame: the cut leaves at most one of them alone.
    assert!(
        report.image_copies_dropped + 1 >= frames && report.image_copies_dropped <= frames + 1,
        "{} copies left out for {frames} frames",
        report.image_copies_dropped
    );
    let raw = std::fs::read(&fixed).unwrap();
    let summary = mcap::Summary::read(&raw).unwrap().unwrap();
    let camera: u64 = summary
        .channels
        .values()
        .filter(|c| c.topic.ends_with("/camera"))
        .map(|c| summary.stats.as_ref().unwrap().channel_message_counts[&c.id])
        .sum();
    assert_eq!(camera, frames, "one image per frame on the camera topic");

    let not = dir.path().join("not.mcap");
    std::fs::write(&not, b"hello, this is not an MCAP file at all").unwrap();
    let e = Recording::open(&not).unwrap_err();
    assert!(matches!(e, RecordingError::NotMcap { .. }), "{e:?}");
    assert!(matches!(
        Recording::open(&dir.path().join("absent.mcap")),
        Err(RecordingError::Io { .. })
    ));
}

fn features(session: &str, object: u32) -> (String, Vec<u8>) {
    let f = Features {
        session: session.into(),
        object,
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
        session: session.into(),
        worker: Some("w".into()),
        object,
        view: 0,
    }
    .to_string();
    (key, encode(&f).unwrap())
}

#[test]
fn thousands_of_sessions_stay_on_a_handful_of_channels() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("many.mcap");
    let mut sink = McapSink::create(&path, BTreeMap::new())
        .unwrap()
        .without_viz();
    let mut t = 0;
    // 3000 sessions x 30 keys: 90 000 keys, more than MCAP's 65 535 channel ids.
    for s in 0..3000 {
        for o in 0..30 {
            let (key, payload) = features(&format!("s{s}"), o);
            t += 1;
            sink.write(&key, &payload, t, t).unwrap();
        }
    }
    let summary = sink.finish().unwrap();
    assert_eq!(summary.messages, 90_000);
    assert_eq!(summary.per_channel.len(), 1);
    let rec = Recording::open(&path).unwrap();
    assert_eq!(rec.messages.len(), 90_000);
    assert_eq!(rec.messages[89_999].topic, features("s2999", 29).0);
}

#[test]
fn an_existing_file_is_never_overwritten_unless_told() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    std::fs::write(&path, b"earlier recording").unwrap();
    assert!(matches!(
        McapSink::create(&path, BTreeMap::new()),
        Err(RecordingError::Exists { .. })
    ));
    assert_eq!(std::fs::read(&path).unwrap(), b"earlier recording");
    let told = SinkOptions {
        overwrite: true,
        ..SinkOptions::default()
    };
    McapSink::create_with(&path, BTreeMap::new(), told)
        .unwrap()
        .finish()
        .unwrap();
    assert!(Recording::open(&path).unwrap().messages.is_empty());
}

#[test]
fn a_folder_numbers_its_files_on_across_restarts_and_stops_at_its_quota() {
    let dir = tempfile::tempdir().unwrap();
    let out = || Output::Dir {
        dir: dir.path().to_path_buf(),
        prefix: "c".into(),
    };
    let policy = SplitPolicy {
        max_bytes: Some(1),
        ..SplitPolicy::default()
    };
    // A first recorder writes two files; a second (restarted) numbers on.
    for run in 0..2u64 {
        let start = 1_797_444_910 * 1_000_000_000 + run;
        let mut w = SplitWriter::create_with(
            out(),
            BTreeMap::new(),
            SinkOptions::default(),
            policy,
            start,
        )
        .unwrap();
        for i in 0..2 {
            let (key, payload) = features("s", i);
            w.write(&key, &payload, start + u64::from(i), 0).unwrap();
        }
        w.finish().unwrap();
    }
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "c-000001-20261216T181510Z.mcap",
            "c-000002-20261216T181510Z.mcap",
            "c-000003-20261216T181510Z.mcap",
            "c-000004-20261216T181510Z.mcap"
        ]
    );
    // The quota counts the folder's earlier files: a third recorder stops at once.
    let used: u64 = names
        .iter()
        .map(|n| std::fs::metadata(dir.path().join(n)).unwrap().len())
        .sum();
    let policy = SplitPolicy {
        max_total_bytes: Some(used + 10),
        ..SplitPolicy::default()
    };
    let mut w = SplitWriter::create_with(out(), BTreeMap::new(), SinkOptions::default(), policy, 0)
        .unwrap();
    let (key, payload) = features("s", 9);
    let e = w.write(&key, &payload, 1, 1).unwrap_err();
    assert!(matches!(e, RecordingError::QuotaReached { .. }), "{e}");
    assert!(e.to_string().contains("--max-total-bytes"), "{e}");
    w.set_dropped(Dropped {
        write_error: 1,
        ..Dropped::default()
    });
    let last = w.current_path().to_path_buf();
    w.finish().unwrap();
    let rec = Recording::open(&last).unwrap();
    assert_eq!(rec.dropped().write_error, 1);
}

/// What a writer killed with -9 leaves: the bytes it handed to the operating system. After a
/// flush that is every message written; without one the open chunk is lost.
#[test]
fn a_killed_writer_loses_nothing_written_before_its_last_flush() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("killed.mcap");
    let mut sink = McapSink::create(&path, BTreeMap::new())
        .unwrap()
        .without_viz();
    for i in 0..50 {
        let (key, payload) = features("s", i);
        sink.write(&key, &payload, u64::from(i), 0).unwrap();
    }
    // Unflushed: the messages sit in the open chunk, in memory.
    let torn = std::fs::read(&path).unwrap();
    std::fs::write(dir.path().join("before.mcap"), &torn).unwrap();
    sink.flush().unwrap();
    for i in 50..60 {
        let (key, payload) = features("s", i);
        sink.write(&key, &payload, u64::from(i), 0).unwrap();
    }
    let torn = std::fs::read(&path).unwrap();
    std::fs::write(dir.path().join("after.mcap"), &torn).unwrap();
    drop(sink);
    let saved = |name: &str| {
        let fixed = dir.path().join(format!("fixed-{name}"));
        let report = recover(&dir.path().join(name), &fixed).unwrap();
        assert!(report.was_damaged);
        Recording::open(&fixed).unwrap().messages.len()
    };
    assert_eq!(saved("before.mcap"), 0, "the open chunk was never written");
    assert_eq!(saved("after.mcap"), 50, "everything up to the flush");
}
