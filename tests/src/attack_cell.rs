//! A small real cell under TLS and the generated ACL ([`crate::tls`]), for the tests that attack
//! it as the holder of one legitimate certificate (`tests/tests/stall.rs`, `flood.rs`): a router,
//! an arm-bridge (`arm0`, simulated, motions take no time), consensus, and one synthetic worker
//! `worker-1` (no model needed: its features are a hash of the frame); camera-edge (`cam0`) runs
//! one session of a 4-object, 8-view subset of the bundled sample and exits with its report.
//! The attacker's certificates are the site's other identities (`worker-2`, or `cam0` itself).

use std::path::PathBuf;
use std::time::Duration;

use urs_pki::Role;

use crate::process_cell::subset_of_sample;
use crate::tls::{standard_site, TlsRouter};
use crate::Proc;

/// The cell's id.
pub const CELL: &str = "atk";

/// A running cell (see the module documentation).
pub struct AttackCell {
    /// The router, the PKI and the processes' logs.
    pub tls: TlsRouter,
    /// The session's source folder.
    pub source: PathBuf,
    /// Objects in it.
    pub objects: usize,
    /// The nodes' processes, by name, for their pids.
    procs: Vec<(String, Proc)>,
}

/// What camera-edge said at the end of its session.
#[derive(Debug)]
pub struct CameraRun {
    /// Its exit status (`None`: it did not exit in time, and was killed).
    pub status: Option<std::process::ExitStatus>,
    /// Its report (the last line of its stdout), `Null` if none.
    pub report: serde_json::Value,
    /// How long it ran.
    pub elapsed: Duration,
}

impl CameraRun {
    /// Exited 0 and reported the session executed.
    pub fn executed(&self) -> bool {
        self.status.is_some_and(|s| s.success()) && self.report["executed"] == true
    }
}

/// Peak resident memory (`VmHWM`) of a process, in KiB.
pub fn vm_hwm_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

impl AttackCell {
    /// Starts the router, the arm-bridge, consensus and `worker-1` (synthetic, `worker_extra`
    /// appended to its options), in a folder named after `tag`.
    pub fn start(tag: &str, worker_extra: &[&str]) -> Self {
        let mut cell = Self::start_without_worker(tag);
        cell.start_worker(worker_extra);
        cell
    }

    /// Starts the router, the arm-bridge and consensus only (see [`AttackCell::start_worker`]).
    pub fn start_without_worker(tag: &str) -> Self {
        let tls = TlsRouter::start(tag, standard_site(&[CELL]));
        let source = tls.dir.join("views");
        let objects = subset_of_sample(&source, 2, 2, 2).expect("the sample's subset");
        let journal = tls.dir.join("arm.journal").display().to_string();
        let mut cell = AttackCell {
            tls,
            source,
            objects,
            procs: Vec::new(),
        };
        cell.node(
            "arm-bridge",
            "arm-bridge",
            Role::Arm,
            "arm0",
            &["--journal", &journal, "--time-scale", "0"],
        );
        cell.node("consensus", "consensus", Role::Consensus, "consensus", &[]);
        cell
    }

    /// Starts `worker-1` (synthetic, `worker_extra` appended to its options), process `worker`.
    pub fn start_worker(&mut self, worker_extra: &[&str]) {
        let mut worker = vec![
            "--id",
            "worker-1",
            "--backend",
            "synthetic",
            "--hold-ms",
            "5",
            "--capacity",
            "4",
        ];
        worker.extend_from_slice(worker_extra);
        self.node(
            "worker",
            "inference-worker",
            Role::Worker,
            "worker-1",
            &worker,
        );
    }

    /// Starts `urs node <kind>` as `id` of `role`, kept as process `name`.
    pub fn node(&mut self, name: &str, kind: &str, role: Role, id: &str, extra: &[&str]) {
        self.tls.spawn_node(name, kind, CELL, role, id, extra);
        let proc = self.tls.take(name);
        self.procs.push((name.to_string(), proc));
    }

    /// The pid of process `name`.
    pub fn pid(&self, name: &str) -> u32 {
        self.procs
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, p)| p.child.id())
            .unwrap_or_else(|| panic!("no process {name}"))
    }

    /// Process `name`.
    pub fn proc(&mut self, name: &str) -> &mut Proc {
        self.procs
            .iter_mut()
            .find(|(n, _)| n == name)
            .map(|(_, p)| p)
            .unwrap_or_else(|| panic!("no process {name}"))
    }

    /// Starts camera-edge (`cam0`) on session `sid` (process `camera`), waiting for the
    /// arm-bridge and consensus, with `extra` options (e.g. `--ack-timeout-ms`).
    pub fn start_camera(&mut self, sid: &str, extra: &[&str]) {
        let source = self.source.display().to_string();
        let mut args = vec![
            "--session",
            sid,
            "--source",
            &source,
            "--require",
            "arm-bridge,consensus",
            "--worker-wait-ms",
            "30000",
            "--decision-wait-ms",
            "30000",
            "--execution-wait-ms",
            "30000",
            "--no-state-dir",
        ];
        args.extend_from_slice(extra);
        self.node("camera", "camera-edge", Role::Camera, "cam0", &args);
    }

    /// Waits up to `timeout` for camera-edge to end its session (killed after that), and reads
    /// its report.
    pub fn finish_camera(&mut self, timeout: Duration) -> CameraRun {
        let started = std::time::Instant::now();
        let i = self
            .procs
            .iter()
            .position(|(n, _)| n == "camera")
            .expect("camera-edge was started");
        let (_, mut cam) = self.procs.remove(i);
        let status = cam.wait_exit(timeout);
        if status.is_none() {
            let _ = cam.child.kill();
            let _ = cam.child.wait();
        }
        let mut out = std::fs::read_to_string(self.tls.dir.join("camera.out")).unwrap_or_default();
        if let Some(mut stdout) = cam.child.stdout.take() {
            let _ = std::io::Read::read_to_string(&mut stdout, &mut out);
        }
        let report = out
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|v| v.is_object())
            .unwrap_or(serde_json::Value::String(out));
        CameraRun {
            status,
            report,
            elapsed: started.elapsed(),
        }
    }

    /// The last `lines` lines of process `name`'s log.
    pub fn log_tail(&self, name: &str, lines: usize) -> String {
        let text = self.tls.log(name);
        let all: Vec<&str> = text.lines().collect();
        all[all.len().saturating_sub(lines)..].join("\n")
    }
}
