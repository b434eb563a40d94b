//! `urs watch`: follows a cell (or one session of it) from any host and prints what happens, one
//! line per event (`--json`: one JSON object per line), until the arm completes the session, an
//! error ends it, or `--timeout-s` passes. Operators use it to see a cell work; the multi-host
//! tests read its lines to know where a session is.
//!
//! Each session's end gets its own line (`end`: `executed`, or `failed` with the reason), by the
//! same rule as camera-edge's (`urs_camera_edge::Lifecycle`): executed when the arm-bridge reports
//! `session_complete`; failed on a session error or an arm `rejected`/`failed` of it.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use serde::Serialize;
use urs_bus::BusConfig;
use urs_protocol::{decode_keyed, Inbound};

/// Options of `urs watch`.
#[derive(Debug, Clone, clap::Args)]
pub struct WatchArgs {
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// Follow this session only, and stop when its arm work is complete (default: every session,
    /// until Ctrl-C or the timeout).
    #[arg(long)]
    pub session: Option<String>,
    /// One JSON object per line.
    #[arg(long)]
    pub json: bool,
    /// Give up after this many seconds (exit code 3).
    #[arg(long, default_value_t = 600)]
    pub timeout_s: u64,
    /// After the session completes, keep watching this long for anything that should not come
    /// (a second decision, a repeated pick), milliseconds.
    #[arg(long, default_value_t = 0)]
    pub linger_ms: u64,
}

/// One thing that happened in the cell.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// A session was opened.
    Manifest {
        session: String,
        objects: usize,
        frames: usize,
        bins: u32,
    },
    /// A feature vector (the n-th of its session seen here).
    Features {
        session: String,
        object: u32,
        view: u32,
        worker: String,
        n: usize,
    },
    /// A frame a worker could not use.
    Rejected {
        session: String,
        object: u32,
        view: u32,
        reason: String,
    },
    /// The decision (the n-th of its session seen here: 1 unless something decided twice).
    Decision {
        session: String,
        method: String,
        bins: u32,
        bin_of: BTreeMap<u32, u32>,
        n: usize,
    },
    /// A command sent to the arm.
    Command {
        session: String,
        seq: u32,
        object: u32,
        bin: u32,
    },
    /// The arm's state.
    Arm {
        session: String,
        seq: u32,
        object: u32,
        state: String,
        detail: String,
    },
    /// A session failed.
    Error {
        session: String,
        stage: String,
        reason: String,
    },
    /// A session's end: `executed` (the arm placed every object) or `failed` (with the reason).
    End {
        session: String,
        outcome: urs_camera_edge::Outcome,
        reason: String,
    },
}

impl Event {
    fn text(&self) -> String {
        match self {
            Event::Manifest {
                session,
                objects,
                frames,
                bins,
            } => format!("{session}: manifest, {objects} objects, {frames} frames, {bins} bins"),
            Event::Features {
                session,
                object,
                view,
                worker,
                n,
            } => format!("{session}: features {object}/{view} from {worker} ({n})"),
            Event::Rejected {
                session,
                object,
                view,
                reason,
            } => format!("{session}: frame {object}/{view} rejected: {reason}"),
            Event::Decision {
                session,
                method,
                bins,
                bin_of,
                n,
            } => format!(
                "{session}: decision #{n} ({method}, {bins} bins): {}",
                bin_of
                    .iter()
                    .map(|(o, b)| format!("{o}->{b}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            ),
            Event::Command {
                session,
                seq,
                object,
                bin,
            } => format!("{session}: arm command {seq}: object {object} -> bin {bin}"),
            Event::Arm {
                session,
                seq,
                object,
                state,
                detail,
            } => format!("{session}: arm {state} (command {seq}, object {object}) {detail}"),
            Event::Error {
                session,
                stage,
                reason,
            } => format!("{session}: ERROR in {stage}: {reason}"),
            Event::End {
                session,
                outcome: urs_camera_edge::Outcome::Executed,
                ..
            } => format!("{session}: END executed"),
            Event::End {
                session, reason, ..
            } => format!("{session}: END failed: {reason}"),
        }
    }
}

/// How a watch ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// The session's arm work completed.
    Complete,
    /// The session failed.
    Failed,
    /// Time ran out.
    TimedOut,
    /// Stopped by a signal.
    Stopped,
}

/// Runs `urs watch`.
pub async fn run(bus: &BusConfig, args: &WatchArgs) -> anyhow::Result<Ending> {
    let session = urs_bus::open(bus).await?;
    let sub = session
        .declare_subscriber(format!("urs/{}/**", args.cell))
        .await
        .map_err(|e| anyhow::anyhow!("watch subscribe: {e}"))?;
    let id = args.session.clone().unwrap_or_else(|| "all".into());
    let _presence = urs_bus::announce(&session, &args.cell, "observer", &id).await?;
    let mut shutdown = urs_bus::stop_on_signal();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(args.timeout_s);
    let mut features: BTreeMap<String, usize> = BTreeMap::new();
    let mut decisions: BTreeMap<String, usize> = BTreeMap::new();
    // The session's end, by camera-edge's rule, per session.
    let mut lifecycles: BTreeMap<String, urs_camera_edge::Lifecycle> = BTreeMap::new();
    let mut ended: BTreeSet<String> = BTreeSet::new();
    let mut ending: Option<(Ending, tokio::time::Instant)> = None;
    let emit = |e: Event| {
        if args.json {
            if let Ok(line) = serde_json::to_string(&e) {
                println!("{line}");
            }
        } else {
            println!("{}", e.text());
        }
    };
    loop {
        let until = ending.map_or(deadline, |(_, t)| t);
        let sample = tokio::select! {
            _ = shutdown.wait() => return Ok(Ending::Stopped),
            _ = tokio::time::sleep_until(until) => {
                return Ok(ending.map_or(Ending::TimedOut, |(e, _)| e));
            }
            s = sub.recv_async() => match s {
                Ok(s) => s,
                Err(e) => anyhow::bail!("watch: {e}"),
            },
        };
        let bytes = sample.payload().to_bytes();
        // A message its key disowns is not an event of the cell.
        let Ok((_, message)) = decode_keyed(sample.key_expr().as_str(), &bytes) else {
            continue;
        };
        let wanted = |s: &str| args.session.as_deref().is_none_or(|w| w == s);
        // The manifest ties the session to its created_ns (a reuse refusal of another manifest
        // fails nothing) and gives its object count (the n of "k of n objects not placed").
        if let Inbound::Manifest(m) = &message {
            if wanted(&m.session) && !ended.contains(&m.session) {
                let l = lifecycles
                    .remove(&m.session)
                    .unwrap_or_else(|| urs_camera_edge::Lifecycle::announced(&m.session));
                lifecycles.insert(
                    m.session.clone(),
                    l.of_manifest(m.created_ns, m.objects.len()),
                );
            }
        }
        let end = match &message {
            Inbound::Decision(urs_protocol::Decision { session, .. })
            | Inbound::SessionError(urs_protocol::SessionError { session, .. })
            | Inbound::ArmStatus(urs_protocol::ArmStatus { session, .. })
                if wanted(session) && !ended.contains(session) =>
            {
                let l = lifecycles
                    .entry(session.clone())
                    .or_insert_with(|| urs_camera_edge::Lifecycle::announced(session));
                l.on_message(&message);
                l.end().map(|e| Event::End {
                    session: session.clone(),
                    outcome: e.outcome,
                    reason: e.reason.clone(),
                })
            }
            _ => None,
        };
        let event = match message {
            Inbound::Manifest(m) => Some(Event::Manifest {
                objects: m.objects.len(),
                frames: m.frame_count(),
                bins: m.bins,
                session: m.session,
            }),
            Inbound::Features(f) => {
                let n = features.entry(f.session.clone()).or_default();
                *n += 1;
                Some(Event::Features {
                    n: *n,
                    session: f.session,
                    object: f.object,
                    view: f.view,
                    worker: f.worker,
                })
            }
            Inbound::Rejected(r) => Some(Event::Rejected {
                session: r.session,
                object: r.object,
                view: r.view,
                reason: r.reason,
            }),
            Inbound::Decision(d) => {
                let n = decisions.entry(d.session.clone()).or_default();
                *n += 1;
                Some(Event::Decision {
                    n: *n,
                    method: d.method.to_string(),
                    bins: d.bins,
                    bin_of: d.assignments.iter().map(|a| (a.object, a.bin)).collect(),
                    session: d.session,
                })
            }
            Inbound::ArmCommand(c) => Some(Event::Command {
                session: c.session,
                seq: c.seq,
                object: c.object,
                bin: c.bin,
            }),
            Inbound::ArmStatus(s) => Some(Event::Arm {
                session: s.session,
                seq: s.seq,
                object: s.object,
                state: format!("{:?}", s.state).to_lowercase(),
                detail: s.detail,
            }),
            Inbound::SessionError(e) => Some(Event::Error {
                session: e.session,
                stage: e.stage,
                reason: e.reason,
            }),
            Inbound::Frame(_)
            | Inbound::EStop(_)
            | Inbound::ViewRequest(_)
            | Inbound::ViewReply(_)
            | Inbound::NodeConfig(_)
            | Inbound::BinMemory(_)
            | Inbound::BinsEmptied(_)
            | Inbound::Accepted(_) => None,
        };
        let Some(event) = event else { continue };
        let session_of = match &event {
            Event::Manifest { session, .. }
            | Event::Features { session, .. }
            | Event::Rejected { session, .. }
            | Event::Decision { session, .. }
            | Event::Command { session, .. }
            | Event::Arm { session, .. }
            | Event::Error { session, .. }
            | Event::End { session, .. } => session.clone(),
        };
        if !wanted(&session_of) {
            continue;
        }
        emit(event);
        let Some(end) = end else { continue };
        let outcome = match &end {
            Event::End { outcome, .. } => *outcome,
            _ => continue,
        };
        ended.insert(session_of.clone());
        lifecycles.remove(&session_of);
        emit(end);
        if args.session.is_some() && ending.is_none() {
            let linger = tokio::time::Instant::now() + Duration::from_millis(args.linger_ms);
            ending = Some((
                match outcome {
                    urs_camera_edge::Outcome::Executed => Ending::Complete,
                    urs_camera_edge::Outcome::Failed => Ending::Failed,
                },
                linger,
            ));
        }
    }
}
