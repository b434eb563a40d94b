//! A shift through the real multi-process cell (separate processes, network namespaces): sessions
//! one after another into the same bins, with the bin memory on, consensus killed with -9 and
//! restarted in the middle, and the operator emptying a bin. The memory must survive the restart
//! (saved in consensus's state directory), count every session exactly once (its version is the
//! number of sessions plus the emptied bin: a session decided again after the restart adds
//! nothing), and every decision and every memory version must verify from the recording.
#![allow(clippy::unwrap_used)] // a test

use std::time::Duration;

use serde_json::Value;
use urs_tests::process_cell::{Cell, CellOptions, Role};

/// `urs bins --json` on the observer's host.
fn bins(cell: &Cell) -> Value {
    let out = cell
        .run_urs(&["bins", "--cell", &cell.options().cell, "--json"])
        .unwrap();
    assert!(
        out.status.success(),
        "urs bins: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn placed(v: &Value) -> Vec<u64> {
    v["bins"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["placed"].as_u64().unwrap())
        .collect()
}

#[test]
fn a_shift_keeps_its_bins_across_a_consensus_crash_and_an_emptied_bin() {
    let sessions: usize = std::env::var("URS_SHIFT_SESSIONS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let opts = CellOptions {
        tag: "sh".into(),
        cell: "shift".into(),
        classes: 3,
        objects_per_class: 2,
        views: 2,
        arm_time_scale: 0.0,
        ..CellOptions::default()
    };
    let Some(mut cell) = Cell::start(opts).unwrap() else {
        eprintln!("skipped: no model installed");
        return;
    };
    std::thread::sleep(Duration::from_secs(2));
    let n = cell.objects() as u64;
    let crash_at = sessions / 2;
    let empty_at = sessions * 3 / 4;
    let mut emptied_bin_before = 0u64;
    let mut bin_of_first: Option<Vec<u64>> = None;
    for s in 0..sessions {
        if s == crash_at {
            assert!(cell.kill9(Role::Consensus).unwrap());
            cell.restart(Role::Consensus).unwrap();
            std::thread::sleep(Duration::from_secs(1));
            // Restored from its state directory, before any new session.
            let v = bins(&cell);
            assert_eq!(v["version"].as_u64().unwrap(), s as u64, "{v}");
            assert_eq!(placed(&v).iter().sum::<u64>(), n * s as u64, "{v}");
        }
        if s == empty_at {
            let before = bins(&cell);
            emptied_bin_before = placed(&before)[1];
            let out = cell
                .run_urs(&["bins", "empty", "1", "--cell", &cell.options().cell])
                .unwrap();
            assert!(
                out.status.success(),
                "urs bins empty: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            let after = bins(&cell);
            assert_eq!(placed(&after)[1], 0, "{after}");
            assert_eq!(
                after["version"].as_u64().unwrap(),
                before["version"].as_u64().unwrap() + 1
            );
        }
        let id = format!("shift-{s:03}");
        let o = cell.run_session(&id).unwrap();
        assert!(
            o.claims_success(),
            "session {id}: {o:?}\n{}",
            cell.logs_tail(30)
        );
        if s == 0 {
            bin_of_first = Some(placed(&bins(&cell)));
        }
    }
    let end = bins(&cell);
    // Every session counted once, the emptied bin once.
    assert_eq!(
        end["version"].as_u64().unwrap(),
        sessions as u64 + 1,
        "{end}"
    );
    assert_eq!(
        placed(&end).iter().sum::<u64>() + emptied_bin_before,
        n * sessions as u64,
        "{end}"
    );
    // The same objects every session: each kind keeps the bins it took in the first session.
    let first = bin_of_first.unwrap();
    for (bin, (&f, &p)) in first.iter().zip(&placed(&end)).enumerate() {
        assert_eq!(
            f == 0,
            p == 0,
            "bin {bin}: first session {first:?}, end {end}"
        );
    }
    let files = cell.finish_recordings().unwrap();
    let (code, text) = cell.verify(&files).unwrap();
    assert_eq!(code, Some(0), "{text}");
    let line = text
        .lines()
        .find(|l| l.contains("bin memory:"))
        .unwrap_or_else(|| panic!("no bin memory line in:\n{text}"));
    eprintln!("{line}");
    assert!(
        line.contains(&format!(
            "{} versions recorded, {} re-computed and identical",
            sessions + 1,
            sessions + 1
        )),
        "{text}"
    );
}

/// `urs demo --sessions 4`: the sample in four batches of 7 into the same 7 bins. Each batch is
/// decided with the version the one before it made, and the shift's final bins are far better
/// sorted than without the memory (about 0.42 NMI for sessions of 7 into 7 bins, docs/bin-memory.md).
/// Lite0 and single view keep it quick: measured 0.793 (the first batch split two kinds over two bins
/// each); the default recipe (Lite2, 4 views) gave 1.000 by hand.
#[test]
fn the_demo_sorts_the_sample_as_a_shift_of_four_batches() {
    let Some(model) = urs_tests::model_options() else {
        eprintln!("skipped: no model installed");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let mut c = std::process::Command::new(urs_tests::urs_bin());
    // From the repository root, where the bundled sample is.
    c.current_dir(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".."))
        .args(["demo", "--sessions", "4", "--json", "--views", "1"])
        .args(["--model", &model.model, "--recording"])
        .arg(dir.path().join("shift.mcap"));
    if let Some(d) = &model.model_dir {
        c.arg("--model-dir").arg(d);
    }
    if let Some(l) = &model.ort_lib {
        c.arg("--ort-lib").arg(l);
    }
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let batches = v["batches"].as_array().unwrap();
    assert_eq!(batches.len(), 4, "{v}");
    for (b, batch) in batches.iter().enumerate() {
        assert_eq!(batch["memory_version"].as_u64(), Some(b as u64), "{v}");
        assert_eq!(batch["picks_executed"].as_u64(), Some(7), "{v}");
    }
    let nmi = v["final_nmi"].as_f64().unwrap();
    eprintln!("shift demo: final NMI {nmi:.3}");
    assert!(nmi >= 0.6, "{v}");
}
