//! A real multi-process cell, for the chaos test (`tests/tests/chaos.rs`): every role is its own OS
//! process of the `urs` binary, each in its own network namespace ([`crate::netns`]) when the
//! machine allows it (root and iproute2), all of them Zenoh clients of one `urs node router`. Any
//! role can be killed with SIGKILL ([`Cell::kill9`]) and started again ([`Cell::restart`]);
//! sessions are run one at a time with `urs node camera-edge` on a subset of the bundled sample
//! ([`Cell::start_session`], [`Cell::wait_session`], [`Cell::run_session`]).
//!
//! What the cell says is kept for the checks: an observer (`urs watch --json` over the whole cell,
//! never killed) whose events are read with [`Cell::observed`]; the arm-bridge's journal, copied
//! aside before every restart so that a compaction at open hides nothing ([`Cell::journal`]); the
//! recorder's files, one per start, recovered with `urs record --recover` when their recorder was
//! killed ([`Cell::finish_recordings`], [`read_recording`], [`Cell::verify`]); and every process's
//! stderr, appended per role with a marker at every start and kill (kept under [`Cell::log_dir`]
//! when the test fails, [`Cell::logs_tail`] for failure messages).
//!
//! Without network namespaces the cell runs on loopback, with a message saying so; with
//! `URS_REQUIRE_NETNS=1` that is a failure instead.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context};
use serde_json::Value;
use urs_protocol::{ArmState, Inbound};

use crate::netns::{self, Hosts};
use crate::{model_options, sample_dir, urs_bin};

/// A role of the cell: what [`Cell::kill9`] and [`Cell::restart`] act on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// `urs node router`: the hub every other node is a client of.
    Router,
    /// `urs node consensus`.
    Consensus,
    /// `urs node inference-worker` number `i` (0-based), id `worker-<i>`.
    Worker(usize),
    /// `urs node arm-bridge --journal ...` (simulated arm).
    ArmBridge,
    /// `urs record` (one file per start).
    Recorder,
    /// `urs node camera-edge` of the running session. It is not restarted by [`Cell::restart`]:
    /// the next [`Cell::start_session`] starts camera-edge again.
    Camera,
}

impl Role {
    /// The process's name (its log is `<name>.log`).
    pub fn name(&self) -> String {
        match self {
            Role::Router => "router".into(),
            Role::Consensus => "consensus".into(),
            Role::Worker(i) => format!("worker-{i}"),
            Role::ArmBridge => "arm-bridge".into(),
            Role::Recorder => "recorder".into(),
            Role::Camera => "camera-edge".into(),
        }
    }

    /// Its host (network namespace).
    fn host(&self) -> String {
        match self {
            Role::Router => "router".into(),
            Role::Consensus => "cons".into(),
            Role::Worker(i) => format!("w{i}"),
            Role::ArmBridge => "arm".into(),
            Role::Recorder => "rec".into(),
            Role::Camera => "cam".into(),
        }
    }

    /// Every role of a cell with `workers` workers.
    pub fn all(workers: usize) -> Vec<Role> {
        let mut v = vec![Role::Router, Role::Consensus];
        v.extend((0..workers).map(Role::Worker));
        v.extend([Role::ArmBridge, Role::Recorder, Role::Camera]);
        v
    }
}

/// How the cell is built.
#[derive(Debug, Clone)]
pub struct CellOptions {
    /// Keeps the namespaces and logs of cells that run at once apart (a few characters).
    pub tag: String,
    /// Cell id.
    pub cell: String,
    /// Inference workers (Lite0, one frame per batch, two in flight).
    pub workers: usize,
    /// Classes of the sample used per session (the sample has 7); also the number of bins.
    pub classes: usize,
    /// Objects per class (the sample has 4).
    pub objects_per_class: usize,
    /// Views per object (the sample has 4).
    pub views: usize,
    /// The arm-bridge's `--time-scale` (0: motions take no time).
    pub arm_time_scale: f64,
    /// Consensus's `--session-timeout-ms`.
    pub session_timeout_ms: u64,
    /// Consensus's `--requery-ms`.
    pub requery_ms: u64,
    /// camera-edge's `--decision-wait-ms`.
    pub decision_wait_ms: u64,
    /// camera-edge's `--worker-wait-ms`.
    pub worker_wait_ms: u64,
    /// A camera-edge still running after this long is killed by [`Cell::wait_session`] (and
    /// reported as hung).
    pub camera_timeout: Duration,
}

impl Default for CellOptions {
    fn default() -> Self {
        Self {
            tag: "c".into(),
            cell: "chaos".into(),
            workers: 2,
            classes: 3,
            objects_per_class: 2,
            views: 2,
            arm_time_scale: 0.02,
            session_timeout_ms: 20_000,
            requery_ms: 2_000,
            decision_wait_ms: 20_000,
            worker_wait_ms: 30_000,
            camera_timeout: Duration::from_secs(90),
        }
    }
}

/// How one camera-edge run ended.
#[derive(Debug, Clone)]
pub struct SessionOutcome {
    /// Session id.
    pub session: String,
    /// camera-edge's exit code (`None`: killed by a signal).
    pub exit: Option<i32>,
    /// Killed by [`Cell::kill9`] while the session ran.
    pub killed: bool,
    /// Killed by [`Cell::wait_session`] after [`CellOptions::camera_timeout`].
    pub hung: bool,
    /// The report camera-edge printed (its last stdout line as JSON), if any.
    pub report: Option<Value>,
    /// From start to exit.
    pub elapsed: Duration,
    /// When it started, since the cell started.
    pub started_at: Duration,
    /// When it ended, since the cell started.
    pub ended_at: Duration,
}

impl SessionOutcome {
    /// camera-edge said the session succeeded: exit status 0.
    pub fn claims_success(&self) -> bool {
        self.exit == Some(0)
    }

    /// The report's `decided` field, when there is one.
    pub fn decided(&self) -> Option<bool> {
        self.report.as_ref()?.get("decided")?.as_bool()
    }

    /// The report's `executed` field, when camera-edge reports one.
    pub fn executed(&self) -> Option<bool> {
        self.report.as_ref()?.get("executed")?.as_bool()
    }
}

/// What the observer (`urs watch --json`) saw, per session.
#[derive(Debug, Clone, Default)]
pub struct Observed {
    /// Manifests seen.
    pub manifests: BTreeMap<String, usize>,
    /// Decisions seen.
    pub decisions: BTreeMap<String, usize>,
    /// ArmStatus `done` per (session, object).
    pub done: BTreeMap<(String, u32), usize>,
    /// ArmStatus `sessioncomplete` per session.
    pub completes: BTreeMap<String, usize>,
    /// ArmStatus `rejected` / `failed` per session (with the detail).
    pub arm_failures: BTreeMap<String, Vec<String>>,
    /// Session errors per session (stage: reason).
    pub errors: BTreeMap<String, Vec<String>>,
}

/// What the arm-bridge's journal files (every copy taken before a restart, and the live file)
/// say.
#[derive(Debug, Clone, Default)]
pub struct JournalView {
    /// Sessions accepted, with the number of objects of their decision.
    pub accepted: BTreeMap<String, usize>,
    /// Finished commands per (session, seq): the most times one file holds it (2 or more is a
    /// command executed twice).
    pub done: BTreeMap<(String, u32), usize>,
    /// Sessions journalled as complete.
    pub complete: BTreeSet<String>,
    /// Lines that are not JSON (a torn last line is not counted).
    pub unreadable: usize,
}

/// What one recording holds.
#[derive(Debug, Clone, Default)]
pub struct RecordingView {
    /// Manifests per session.
    pub manifests: BTreeMap<String, usize>,
    /// Decisions per session.
    pub decisions: BTreeMap<String, usize>,
    /// Session errors per session.
    pub errors: BTreeMap<String, usize>,
    /// ArmStatus `done` per (session, object).
    pub done: BTreeMap<(String, u32), usize>,
    /// Messages read.
    pub messages: usize,
}

/// One recorder file.
#[derive(Debug, Clone)]
pub struct RecordingFile {
    /// The file the recorder wrote.
    pub path: PathBuf,
    /// Its recorder was killed (the file needs `urs record --recover`).
    pub torn: bool,
    /// When its recorder started and stopped, since the cell started (`None`: still running).
    pub span: (Duration, Option<Duration>),
}

enum Net {
    Namespaces(Hosts),
    Loopback(u16),
}

struct Running {
    child: Child,
    started: Instant,
    started_at: Duration,
    stdout: Option<Arc<Mutex<String>>>,
    killed: bool,
    session: Option<String>,
}

/// A running cell; every process is killed when it is dropped, and the logs are kept when the
/// test is failing.
pub struct Cell {
    opts: CellOptions,
    net: Net,
    dir: PathBuf,
    source: PathBuf,
    objects: usize,
    epoch: Instant,
    procs: BTreeMap<String, Running>,
    starts: BTreeMap<String, usize>,
    journal: PathBuf,
    journal_copies: Vec<PathBuf>,
    recordings: Vec<RecordingFile>,
    events: Arc<Mutex<Vec<(Duration, Value)>>>,
    observer: Option<Child>,
    notes: Vec<String>,
}

fn write_line(path: &Path, line: &str) {
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
    {
        let _ = writeln!(f, "{line}");
    }
}

impl Cell {
    /// Builds the hosts and starts every role but camera-edge (router, consensus, the workers,
    /// the arm-bridge, the recorder, and the observer). `Ok(None)` when the model is not installed
    /// (see [`model_options`]); network namespaces that cannot be made are a loopback cell with a
    /// message, or a failure with `URS_REQUIRE_NETNS=1`.
    pub fn start(opts: CellOptions) -> anyhow::Result<Option<Cell>> {
        if model_options().is_none() {
            return Ok(None);
        }
        let dir =
            std::env::temp_dir().join(format!("urs-chaos-{}-{}", opts.tag, std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let net = match netns::unavailable() {
            None => {
                let mut names: Vec<String> = vec!["router".into(), "cons".into()];
                names.extend((0..opts.workers).map(|i| format!("w{i}")));
                names.extend(["arm", "rec", "cam", "obs"].map(String::from));
                let names: Vec<&str> = names.iter().map(String::as_str).collect();
                Net::Namespaces(Hosts::build(&opts.tag, &names).map_err(|e| anyhow!(e))?)
            }
            Some(reason) => {
                if std::env::var_os("URS_REQUIRE_NETNS").is_some() {
                    bail!("{reason} (URS_REQUIRE_NETNS is set)");
                }
                eprintln!("process_cell: {reason}; every process runs on loopback instead");
                let port = std::net::TcpListener::bind("127.0.0.1:0")
                    .and_then(|l| l.local_addr())
                    .context("a free loopback port")?
                    .port();
                Net::Loopback(port)
            }
        };
        let source = dir.join("source");
        let objects = subset_of_sample(&source, opts.classes, opts.objects_per_class, opts.views)?;
        let journal = dir.join("arm.journal");
        let mut cell = Cell {
            opts,
            net,
            dir,
            source,
            objects,
            epoch: Instant::now(),
            procs: BTreeMap::new(),
            starts: BTreeMap::new(),
            journal,
            journal_copies: Vec::new(),
            recordings: Vec::new(),
            events: Arc::new(Mutex::new(Vec::new())),
            observer: None,
            notes: Vec::new(),
        };
        cell.restart(Role::Router)?;
        cell.start_observer()?;
        let roles: Vec<Role> = Role::all(cell.opts.workers)
            .into_iter()
            .filter(|r| !matches!(r, Role::Router | Role::Camera))
            .collect();
        for r in roles {
            cell.restart(r)?;
        }
        Ok(Some(cell))
    }

    /// The options the cell was built with.
    pub fn options(&self) -> &CellOptions {
        &self.opts
    }

    /// Whether the roles run in network namespaces (false: loopback).
    pub fn in_namespaces(&self) -> bool {
        matches!(self.net, Net::Namespaces(_))
    }

    /// Objects in every session.
    pub fn objects(&self) -> usize {
        self.objects
    }

    /// Time since the cell started.
    pub fn now(&self) -> Duration {
        self.epoch.elapsed()
    }

    /// Where the logs, the journal, the recordings and the session source are.
    pub fn log_dir(&self) -> &Path {
        &self.dir
    }

    /// Appends a line to `chaos.log` (and stderr), stamped with the cell's time.
    pub fn note(&mut self, text: &str) {
        let line = format!("[{:8.3}s] {text}", self.now().as_secs_f64());
        eprintln!("{line}");
        write_line(&self.dir.join("chaos.log"), &line);
        self.notes.push(line);
    }

    fn endpoint(&self) -> String {
        match &self.net {
            Net::Namespaces(h) => format!("tcp/{}:7447", h.host("router").ip),
            Net::Loopback(port) => format!("tcp/127.0.0.1:{port}"),
        }
    }

    fn command(&self, host: &str) -> Command {
        match &self.net {
            Net::Namespaces(h) => h.command(host, &urs_bin()),
            Net::Loopback(_) => Command::new(urs_bin()),
        }
    }

    /// Runs `urs <args> <the cell's bus options>` on the observer's host (an operator's command:
    /// `urs bins`, `urs bins empty 2`) and waits for it.
    pub fn run_urs(&self, args: &[&str]) -> anyhow::Result<std::process::Output> {
        let mut c = self.command("obs");
        c.args(args).args(self.bus());
        c.output().context("running urs")
    }

    fn bus(&self) -> Vec<String> {
        vec![
            "--mode".into(),
            "client".into(),
            "--connect".into(),
            self.endpoint(),
        ]
    }

    fn args_of(&self, role: Role) -> anyhow::Result<Vec<String>> {
        let cell = self.opts.cell.clone();
        let mut v: Vec<String> = Vec::new();
        match role {
            Role::Router => {
                v.extend(["node", "router", "--listen"].map(String::from));
                v.push(self.endpoint());
                return Ok(v);
            }
            Role::Recorder => {
                v.push("record".into());
                v.extend(self.bus());
                let n = self.recordings.len();
                let path = self.dir.join(format!("rec-{n:03}.mcap"));
                v.extend(
                    [
                        "--cell",
                        &cell,
                        "--keys",
                        &format!("urs/{cell}/**"),
                        "-o",
                        &path.display().to_string(),
                    ]
                    .map(String::from),
                );
                return Ok(v);
            }
            Role::Camera => bail!("camera-edge is started by start_session"),
            Role::Consensus => {
                v.extend(["node", "consensus"].map(String::from));
                v.extend(self.bus());
                v.extend(
                    [
                        "--cell",
                        &cell,
                        "--session-timeout-ms",
                        &self.opts.session_timeout_ms.to_string(),
                        "--requery-ms",
                        &self.opts.requery_ms.to_string(),
                        "--state-dir",
                        &self.dir.join("consensus-state").display().to_string(),
                    ]
                    .map(String::from),
                );
            }
            Role::Worker(i) => {
                let model = model_options().ok_or_else(|| anyhow!("no model"))?;
                v.extend(["node", "inference-worker"].map(String::from));
                v.extend(self.bus());
                v.extend(["--cell".into(), cell, "--model".into(), model.model.clone()]);
                v.extend(crate::worker_options(&model, &format!("worker-{i}")));
            }
            Role::ArmBridge => {
                v.extend(["node", "arm-bridge"].map(String::from));
                v.extend(self.bus());
                v.extend(
                    [
                        "--cell",
                        &cell,
                        "--journal",
                        &self.journal.display().to_string(),
                        "--time-scale",
                        &self.opts.arm_time_scale.to_string(),
                    ]
                    .map(String::from),
                );
            }
        }
        Ok(v)
    }

    fn spawn(
        &mut self,
        name: &str,
        host: &str,
        args: &[String],
        capture_stdout: bool,
    ) -> anyhow::Result<Running> {
        let n = self.starts.entry(name.to_string()).or_default();
        *n += 1;
        let n = *n;
        let log = self.dir.join(format!("{name}.log"));
        write_line(
            &log,
            &format!(
                "=== process_cell: start #{n} at {:.3}s: urs {}",
                self.now().as_secs_f64(),
                args.join(" ")
            ),
        );
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .with_context(|| format!("opening {}", log.display()))?;
        let mut child = self
            .command(host)
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(if capture_stdout {
                Stdio::piped()
            } else {
                Stdio::null()
            })
            .stderr(file)
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        let stdout = if capture_stdout {
            let text = Arc::new(Mutex::new(String::new()));
            if let Some(mut out) = child.stdout.take() {
                let t = text.clone();
                std::thread::spawn(move || {
                    let mut s = String::new();
                    let _ = out.read_to_string(&mut s);
                    if let Ok(mut g) = t.lock() {
                        *g = s;
                    }
                });
            }
            Some(text)
        } else {
            None
        };
        Ok(Running {
            child,
            started: Instant::now(),
            started_at: self.now(),
            stdout,
            killed: false,
            session: None,
        })
    }

    fn start_observer(&mut self) -> anyhow::Result<()> {
        let mut args = vec!["watch".to_string()];
        args.extend(self.bus());
        args.extend(
            ["--cell", &self.opts.cell, "--json", "--timeout-s", "86400"].map(String::from),
        );
        let log = self.dir.join("observer.log");
        write_line(
            &log,
            &format!(
                "=== process_cell: start at {:.3}s: urs {}",
                self.now().as_secs_f64(),
                args.join(" ")
            ),
        );
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)?;
        let mut child = self
            .command("obs")
            .args(&args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(file)
            .spawn()
            .context("starting the observer")?;
        let out = child
            .stdout
            .take()
            .ok_or_else(|| anyhow!("no observer stdout"))?;
        let events = self.events.clone();
        let epoch = self.epoch;
        let raw = self.dir.join("observer.jsonl");
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                write_line(&raw, &line);
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    if let Ok(mut e) = events.lock() {
                        e.push((epoch.elapsed(), v));
                    }
                }
            }
        });
        self.observer = Some(child);
        Ok(())
    }

    /// Starts the observer again if it exited (it is never killed on purpose); returns whether it
    /// had to.
    pub fn ensure_observer(&mut self) -> anyhow::Result<bool> {
        let exited = match self.observer.as_mut() {
            Some(c) => c.try_wait()?.is_some(),
            None => true,
        };
        if exited {
            self.note("the observer (urs watch) had exited: started again");
            self.start_observer()?;
        }
        Ok(exited)
    }

    /// Whether `role`'s process is running now.
    pub fn is_running(&mut self, role: Role) -> bool {
        match self.procs.get_mut(&role.name()) {
            Some(r) => matches!(r.child.try_wait(), Ok(None)),
            None => false,
        }
    }

    /// Kills `role` with SIGKILL (no goodbye to Zenoh, no flush). Returns false when it was not
    /// running. A killed recorder's file is marked torn; a killed arm-bridge's journal is copied
    /// aside (the restarted bridge may compact it).
    pub fn kill9(&mut self, role: Role) -> anyhow::Result<bool> {
        let name = role.name();
        let now = self.now();
        let Some(r) = self.procs.get_mut(&name) else {
            return Ok(false);
        };
        let was_running = matches!(r.child.try_wait(), Ok(None));
        if was_running {
            r.child.kill().with_context(|| format!("killing {name}"))?;
            r.killed = true;
        }
        let _ = r.child.wait();
        write_line(
            &self.dir.join(format!("{name}.log")),
            &format!(
                "=== process_cell: kill -9 at {:.3}s (running: {was_running})",
                now.as_secs_f64()
            ),
        );
        if role == Role::Recorder {
            if let Some(f) = self.recordings.last_mut() {
                if f.span.1.is_none() {
                    f.torn = was_running;
                    f.span.1 = Some(now);
                }
            }
            self.procs.remove(&name);
        }
        if role == Role::ArmBridge && self.journal.exists() {
            let copy = self
                .dir
                .join(format!("arm.journal.{}", self.journal_copies.len()));
            std::fs::copy(&self.journal, &copy)?;
            self.journal_copies.push(copy);
        }
        if role != Role::Camera {
            self.procs.remove(&name);
        }
        Ok(was_running)
    }

    /// Starts `role` again (or for the first time); a running one is killed first. Camera-edge is
    /// not restarted here: the next session starts it.
    pub fn restart(&mut self, role: Role) -> anyhow::Result<()> {
        if role == Role::Camera {
            return Ok(());
        }
        if self.is_running(role) {
            self.kill9(role)?;
        }
        let args = self.args_of(role)?;
        let r = self.spawn(&role.name(), &role.host(), &args, false)?;
        if role == Role::Recorder {
            let n = self.recordings.len();
            self.recordings.push(RecordingFile {
                path: self.dir.join(format!("rec-{n:03}.mcap")),
                torn: false,
                span: (r.started_at, None),
            });
        }
        self.procs.insert(role.name(), r);
        Ok(())
    }

    /// The folder camera-edge sorts (a subset of the bundled sample).
    pub fn source(&self) -> &Path {
        &self.source
    }

    /// Starts camera-edge for session `id` on the cell's subset of the sample (one session at a
    /// time: a previous one still running is killed).
    pub fn start_session(&mut self, id: &str) -> anyhow::Result<()> {
        if self.is_running(Role::Camera) {
            self.kill9(Role::Camera)?;
        }
        let mut args = vec!["node".to_string(), "camera-edge".to_string()];
        args.extend(self.bus());
        args.extend(
            [
                "--cell",
                &self.opts.cell,
                "--session",
                id,
                "--source",
                &self.source.display().to_string(),
                "--decision-wait-ms",
                &self.opts.decision_wait_ms.to_string(),
                "--worker-wait-ms",
                &self.opts.worker_wait_ms.to_string(),
                "--state-dir",
                &self.dir.join("camera-state").display().to_string(),
            ]
            .map(String::from),
        );
        let mut r = self.spawn(&Role::Camera.name(), &Role::Camera.host(), &args, true)?;
        r.session = Some(id.to_string());
        self.procs.insert(Role::Camera.name(), r);
        Ok(())
    }

    /// Whether the session's camera-edge is still running.
    pub fn session_running(&mut self) -> bool {
        self.is_running(Role::Camera)
    }

    /// Waits for the running session's camera-edge to exit (killing it after
    /// [`CellOptions::camera_timeout`]) and says how it ended.
    pub fn wait_session(&mut self) -> anyhow::Result<SessionOutcome> {
        let name = Role::Camera.name();
        let timeout = self.opts.camera_timeout;
        let mut hung = false;
        loop {
            let Some(r) = self.procs.get_mut(&name) else {
                bail!("no session is running");
            };
            if r.child.try_wait()?.is_some() {
                break;
            }
            if r.started.elapsed() > timeout {
                let _ = r.child.kill();
                hung = true;
                let _ = r.child.wait();
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let ended_at = self.now();
        let Some(mut r) = self.procs.remove(&name) else {
            bail!("no session is running");
        };
        let status = r.child.wait()?;
        // Let the reader thread take the last bytes.
        let mut text = String::new();
        for _ in 0..40 {
            if let Some(t) = &r.stdout {
                if let Ok(g) = t.lock() {
                    text = g.clone();
                }
            }
            if !text.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(25));
        }
        let report = text
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .and_then(|l| serde_json::from_str::<Value>(l).ok());
        let outcome = SessionOutcome {
            session: r.session.clone().unwrap_or_default(),
            exit: status.code(),
            killed: r.killed,
            hung,
            report,
            elapsed: r.started.elapsed(),
            started_at: r.started_at,
            ended_at,
        };
        write_line(
            &self.dir.join(format!("{name}.log")),
            &format!(
                "=== process_cell: session {} ended at {:.3}s: exit {:?}, killed {}, hung {}, report {}",
                outcome.session,
                ended_at.as_secs_f64(),
                outcome.exit,
                outcome.killed,
                outcome.hung,
                outcome.report.clone().unwrap_or(Value::Null)
            ),
        );
        Ok(outcome)
    }

    /// Runs one session to camera-edge's exit.
    pub fn run_session(&mut self, id: &str) -> anyhow::Result<SessionOutcome> {
        self.start_session(id)?;
        self.wait_session()
    }

    /// The observer's events so far, with when they arrived (since the cell started).
    pub fn events(&self) -> Vec<(Duration, Value)> {
        self.events.lock().map(|e| e.clone()).unwrap_or_default()
    }

    /// What the observer saw so far, per session.
    pub fn observed(&self) -> Observed {
        let mut o = Observed::default();
        let events = self.events.lock();
        let Ok(events) = events else { return o };
        for (_, v) in events.iter() {
            let s = v["session"].as_str().unwrap_or("").to_string();
            match v["event"].as_str() {
                Some("manifest") => *o.manifests.entry(s).or_default() += 1,
                Some("decision") => *o.decisions.entry(s).or_default() += 1,
                Some("error") => o.errors.entry(s).or_default().push(format!(
                    "{}: {}",
                    v["stage"].as_str().unwrap_or("?"),
                    v["reason"].as_str().unwrap_or("?")
                )),
                Some("arm") => {
                    let object = v["object"].as_u64().unwrap_or(u64::MAX) as u32;
                    match v["state"].as_str() {
                        Some("done") => *o.done.entry((s, object)).or_default() += 1,
                        Some("sessioncomplete") | Some("session_complete") => {
                            *o.completes.entry(s).or_default() += 1
                        }
                        Some(st @ ("rejected" | "failed")) => {
                            o.arm_failures.entry(s).or_default().push(format!(
                                "{st} object {object}: {}",
                                v["detail"].as_str().unwrap_or("")
                            ))
                        }
                        _ => {}
                    }
                }
                _ => {}
            }
        }
        o
    }

    /// The arm-bridge's journal: every copy taken at a kill, and the live file.
    pub fn journal(&self) -> JournalView {
        let mut view = JournalView::default();
        let mut files = self.journal_copies.clone();
        files.push(self.journal.clone());
        for f in files {
            let Ok(bytes) = std::fs::read(&f) else {
                continue;
            };
            let text = String::from_utf8_lossy(&bytes);
            let complete_len = text.rfind('\n').map_or(0, |i| i + 1);
            let mut in_file: BTreeMap<(String, u32), usize> = BTreeMap::new();
            for line in text[..complete_len].lines() {
                if line.trim().is_empty() {
                    continue;
                }
                let Ok(v) = serde_json::from_str::<Value>(line) else {
                    view.unreadable += 1;
                    continue;
                };
                let s = v["session"].as_str().unwrap_or("").to_string();
                match v["event"].as_str() {
                    Some("accepted") => {
                        let n = v["decision"]["assignments"].as_array().map_or(0, Vec::len);
                        view.accepted.insert(s, n);
                    }
                    Some("done") => {
                        let seq = v["seq"].as_u64().unwrap_or(u64::MAX) as u32;
                        *in_file.entry((s, seq)).or_default() += 1;
                    }
                    Some("complete") => {
                        view.complete.insert(s);
                    }
                    _ => {}
                }
            }
            for (k, n) in in_file {
                let e = view.done.entry(k).or_default();
                *e = (*e).max(n);
            }
        }
        view
    }

    /// The recorder's files so far.
    pub fn recordings(&self) -> &[RecordingFile] {
        &self.recordings
    }

    /// Times (since the cell started) when `role` was down: from each kill to the next start
    /// (`Duration::MAX` when it was not started again).
    pub fn downtimes(&self, role: Role) -> Vec<(Duration, Duration)> {
        let log = std::fs::read_to_string(self.dir.join(format!("{}.log", role.name())))
            .unwrap_or_default();
        let secs = |rest: &str| -> Option<Duration> {
            let n: f64 = rest.split('s').next()?.trim().parse().ok()?;
            Some(Duration::from_secs_f64(n))
        };
        let mut out = Vec::new();
        let mut down: Option<Duration> = None;
        for l in log.lines() {
            if let Some(rest) = l.strip_prefix("=== process_cell: kill -9 at ") {
                if down.is_none() {
                    down = secs(rest);
                }
            } else if let Some(rest) = l.strip_prefix("=== process_cell: start #") {
                let at = rest.split_once(" at ").and_then(|(_, r)| secs(r));
                if let (Some(d), Some(t)) = (down, at) {
                    out.push((d, t));
                    down = None;
                }
            }
        }
        if let Some(d) = down {
            out.push((d, Duration::MAX));
        }
        out
    }

    /// Stops the recorder cleanly (SIGTERM: it writes its summary), recovers every file whose
    /// recorder was killed (`urs record --recover`), and returns the readable files: the
    /// complete ones and the recovered copies.
    pub fn finish_recordings(&mut self) -> anyhow::Result<Vec<PathBuf>> {
        let name = Role::Recorder.name();
        if let Some(mut r) = self.procs.remove(&name) {
            let pid = r.child.id().to_string();
            let _ = Command::new("kill").args(["-TERM", &pid]).status();
            let deadline = Instant::now() + Duration::from_secs(20);
            let mut clean = false;
            while Instant::now() < deadline {
                if let Some(s) = r.child.try_wait()? {
                    clean = s.success();
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            if r.child.try_wait()?.is_none() {
                let _ = r.child.kill();
            }
            let _ = r.child.wait();
            let now = self.now();
            if let Some(f) = self.recordings.last_mut() {
                f.span.1 = Some(now);
                f.torn = !clean;
            }
            write_line(
                &self.dir.join(format!("{name}.log")),
                &format!("=== process_cell: stopped with SIGTERM (clean exit: {clean})"),
            );
        }
        let mut out = Vec::new();
        for f in self.recordings.clone() {
            if !f.path.exists() {
                self.note(&format!("recording {} was never written", f.path.display()));
                continue;
            }
            if f.torn {
                let fixed = f.path.with_extension("recovered.mcap");
                let o = Command::new(urs_bin())
                    .args(["record", "--recover"])
                    .arg(&f.path)
                    .arg("-o")
                    .arg(&fixed)
                    .output()?;
                let text = format!(
                    "recover {}: exit {:?} {} {}",
                    f.path.display(),
                    o.status.code(),
                    String::from_utf8_lossy(&o.stdout).trim(),
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                self.note(&text);
                if !o.status.success() {
                    bail!("{text}");
                }
                out.push(fixed);
            } else {
                out.push(f.path.clone());
            }
        }
        Ok(out)
    }

    /// Runs `urs verify --allow-incomplete` on `files` (the model of the recordings, Lite0 here):
    /// its exit code and output. Sessions the recordings do not hold whole (published while the
    /// router or the recorder was down) are reported incomplete, not failed: whether they overlap a
    /// downtime is the caller's check.
    pub fn verify(&self, files: &[PathBuf]) -> anyhow::Result<(Option<i32>, String)> {
        let model = model_options().ok_or_else(|| anyhow!("no model"))?;
        let mut c = Command::new(urs_bin());
        c.arg("verify").arg("--allow-incomplete").args(files);
        if let Some(d) = &model.model_dir {
            c.arg("--model-dir").arg(d);
        }
        if let Some(l) = &model.ort_lib {
            c.arg("--ort-lib").arg(l);
        }
        let o = c.output()?;
        Ok((
            o.status.code(),
            format!(
                "{}{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            ),
        ))
    }

    /// The last `lines` lines of every process's log (and the chaos notes), for a failure message.
    pub fn logs_tail(&self, lines: usize) -> String {
        let mut out = String::new();
        let mut names: Vec<String> = Role::all(self.opts.workers)
            .iter()
            .map(Role::name)
            .collect();
        names.extend(["observer".to_string(), "chaos".to_string()]);
        for name in names {
            let text =
                std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default();
            let all: Vec<&str> = text.lines().collect();
            let tail = all[all.len().saturating_sub(lines)..].join("\n");
            out.push_str(&format!("--- {name}.log\n{tail}\n"));
        }
        out.push_str(&format!("(all logs in {})\n", self.dir.display()));
        out
    }

    /// Every line of `role`'s log that contains `needle`.
    pub fn grep_log(&self, role: Role, needle: &str) -> Vec<String> {
        std::fs::read_to_string(self.dir.join(format!("{}.log", role.name())))
            .unwrap_or_default()
            .lines()
            .filter(|l| l.contains(needle))
            .map(String::from)
            .collect()
    }
}

impl Drop for Cell {
    fn drop(&mut self) {
        for (_, r) in self.procs.iter_mut() {
            let _ = r.child.kill();
            let _ = r.child.wait();
        }
        if let Some(o) = self.observer.as_mut() {
            let _ = o.kill();
            let _ = o.wait();
        }
        if std::thread::panicking() || std::env::var_os("URS_KEEP_LOGS").is_some() {
            eprintln!("process_cell: logs kept in {}", self.dir.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// Copies `classes` classes x `per_class` objects x `views` views of the bundled sample (tool
/// layout `<class>/<i><j>.jpg`) into `dir`; returns the number of objects.
pub fn subset_of_sample(
    dir: &Path,
    classes: usize,
    per_class: usize,
    views: usize,
) -> anyhow::Result<usize> {
    let sample = sample_dir();
    let mut names: Vec<String> = std::fs::read_dir(&sample)?
        .filter_map(Result::ok)
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    names.sort();
    let mut objects = 0;
    for class in names.iter().take(classes) {
        std::fs::create_dir_all(dir.join(class))?;
        for i in 1..=per_class {
            for j in 1..=views {
                let f = format!("{i}{j}.jpg");
                std::fs::copy(sample.join(class).join(&f), dir.join(class).join(&f))
                    .with_context(|| format!("{class}/{f} of the sample"))?;
            }
            objects += 1;
        }
    }
    Ok(objects)
}

/// Reads a recording (MCAP, either channel layout, through `urs_recording`'s streaming reader):
/// every urs message decoded with its key.
pub fn read_recording(path: &Path) -> anyhow::Result<RecordingView> {
    let mut view = RecordingView::default();
    let reader = urs_recording::Recording::stream(path)
        .with_context(|| format!("reading {}", path.display()))?;
    for m in reader {
        let m = m.with_context(|| format!("{}", path.display()))?;
        if !m.is_urs() {
            continue;
        }
        view.messages += 1;
        let Ok((_, msg)) = m.decode() else {
            continue;
        };
        match msg {
            Inbound::Manifest(x) => *view.manifests.entry(x.session).or_default() += 1,
            Inbound::Decision(x) => *view.decisions.entry(x.session).or_default() += 1,
            Inbound::SessionError(x) => *view.errors.entry(x.session).or_default() += 1,
            Inbound::ArmStatus(x) if x.state == ArmState::Done => {
                *view.done.entry((x.session, x.object)).or_default() += 1
            }
            _ => {}
        }
    }
    Ok(view)
}
