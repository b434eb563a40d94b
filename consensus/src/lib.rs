//! consensus: gathers the manifest and the features of each sorting session and decides the bin
//! of every object (agglomerative clustering for one view per object, MVEC for several). The rules
//! and the decision live in `urs-decide`; this crate only wires them to the bus.
//!
//! In: `urs/<cell>/session/*/manifest`, `.../features/<worker>/*/*`, and camera-edge's
//! `.../accepted/*/*` (the answer it took for each view: a view's features count only from the
//! worker named there, and a rejection only as it says so), each checked by
//! [`urs_protocol::decode_keyed`] (the key and the body must agree).
//! Out: `urs/<cell>/session/<s>/decision` ([`urs_protocol::Decision`]) once every view is in, or
//! `urs/<cell>/session/<s>/error` ([`urs_protocol::SessionError`]) when the session times out or
//! cannot be decided; `urs/<cell>/config/consensus/<id>` (its [`ConsensusConfig`]) at start.
//! Each session is decided at most once; duplicates are counted and dropped.
//!
//! Decisions run on the blocking pool, never on the event loop: a heavy session does not delay
//! the inputs of the others, and a stopping node cancels the decisions under way.
//!
//! Recovery: camera-edge serves the state of each session it runs (manifest, and the answers it
//! took so far: features, rejections and its acceptances of them) as a queryable. A consensus
//! that starts in the middle of sessions (a restart after a crash) asks for the state of every
//! open session of its cell; one whose inputs stop coming (a link that went down) is asked
//! again every `requery_ms`. What comes back goes through the same checks as live messages, so
//! nothing is counted twice. In turn, consensus
//! serves the manifest and the decision of each session it decided for `serve_decided_ms`, on
//! `urs/<cell>/session/<s>/{manifest,decision}` (a get on `urs/<cell>/session/<s>/**` or on
//! `.../decision`), for an arm-bridge that missed them, and the first error published for such
//! a session afterwards (on `.../error`: a bridge that was down when camera-edge gave up on the
//! session gives it up too, instead of resuming it from its journal). A get for the decision of
//! a session it neither decided nor holds the manifest of (camera-edge asking while it waits:
//! the manifest was lost, shed from a flooded inbox, or pushed out of a full table) makes it ask
//! camera-edge for that session's state ([`urs_decide::SessionTable::on_asked`]: once per
//! session per 2 s, at most 16 sessions per 2 s in all).
//!
//! Session ids are unique per cell. The same manifest again (camera-edge re-announcing it, a
//! state query's answer) is a harmless duplicate. A different manifest under the id of a session
//! this node decided or failed is refused at once with a [`urs_protocol::SessionError`] on that
//! id's error key (stage `consensus`, code `invalid_input`, reason starting with
//! [`urs_decide::REUSED_ID_PREFIX`] and the refused manifest's `created_ns`, then when and how the
//! first session ended): the first session stands, and [`urs_decide::refused_reuse`] tells every
//! node which manifest the error is about. A different manifest under the id of a session still
//! open fails that session with code `conflicting_manifest` (the frames and features of the two
//! cannot be told apart; docs/protocol.md, "Authority"). With a
//! `state_dir`, the finished ids are kept in a crash-safe record ([`DecidedRecord`]) and a
//! restarted consensus refuses reused ids as before; a session decided before the restart and
//! still open at camera-edge is decided again (the same decision) so that it is served again.
//!
//! Limits: a manifest over the cell's [`urs_decide::SessionLimits`] (objects, views, partitions,
//! the work and memory of its decision; [`ConsensusConfig`]'s `max_*`) fails up front with the
//! numbers, so no session can keep the node busy for hours.

pub mod bins;
mod config;
pub mod served;
mod shell;
mod state;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{BusError, Counters, SharedClock, Shutdown, SystemClock};
use urs_decide::SessionTable;
use urs_protocol::keys::select;
use urs_protocol::{Inbound, Key, MemoryCause};

use crate::bins::Bins;
use crate::shell::{keep_errors, serve_decided, Outcome, Shell};

pub use config::ConsensusConfig;
pub use served::Served;
pub use state::{DecidedRecord, StateError, RECORD_FILE};
pub use urs_decide::counters;

/// Role of the node in presence tokens and configuration keys.
pub const ROLE: &str = urs_bus::roles::CONSENSUS;

/// Errors of the consensus node.
#[derive(Debug, thiserror::Error)]
pub enum ConsensusError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The record of finished sessions cannot be opened.
    #[error(transparent)]
    State(#[from] StateError),
}

/// Runs the consensus node until `shutdown`, on the system clock.
pub async fn run(
    session: Session,
    config: ConsensusConfig,
    counters: Counters,
    shutdown: Shutdown,
) -> Result<(), ConsensusError> {
    run_with_clock(session, config, SystemClock::shared(), counters, shutdown).await
}

/// Runs the consensus node until `shutdown`, reading time from `clock`.
pub async fn run_with_clock(
    session: Session,
    config: ConsensusConfig,
    clock: SharedClock,
    counters: Counters,
    mut shutdown: Shutdown,
) -> Result<(), ConsensusError> {
    let cell = config.cell.clone();
    let id = config.id.clone();
    let (mut record, restored) = match &config.state_dir {
        Some(dir) => {
            let (record, restored) = DecidedRecord::open(dir)?;
            (Some(record), restored)
        }
        None => (None, Vec::new()),
    };
    let subscribe = |key: String| {
        let session = &session;
        async move {
            session
                .declare_subscriber(&key)
                .await
                .map_err(BusError::zenoh("subscribe", key.clone()))
        }
    };
    let mut bins = Bins::open(
        &cell,
        config.bin_memory,
        config.memory(),
        config.state_dir.as_deref(),
    )?;
    let manifests = subscribe(select::manifests(&cell)).await?;
    let emptied = subscribe(select::bins_emptied(&cell)).await?;
    let arm_status = subscribe(select::arm_status(&cell)).await?;
    let features = subscribe(select::features(&cell)).await?;
    let acceptances = subscribe(select::acceptances(&cell)).await?;
    let served = Served::new(
        clock.clone(),
        Duration::from_millis(config.serve_decided_ms),
    );
    // Decisions asked for and not served (a session whose manifest this node may lack).
    let (asked_tx, mut asked_rx) = mpsc::channel::<String>(64);
    let _serving = if config.serve_decided_ms > 0 {
        Some((
            serve_decided(&session, &cell, served.clone(), asked_tx).await?,
            keep_errors(&session, &cell, served.clone(), counters.clone()).await?,
        ))
    } else {
        None
    };
    let _memory = if bins.enabled {
        Some(bins::serve_latest(&session, &cell, bins.latest.clone()).await?)
    } else {
        None
    };
    let _config = urs_bus::announce_config(&session, &cell, ROLE, &id, &config, &counters).await?;
    let _presence = urs_bus::announce(&session, &cell, ROLE, &id).await?;

    let (recover_tx, mut recover_rx) = mpsc::channel::<(Key, Inbound)>(1024);
    let (done_tx, mut done_rx) = mpsc::unbounded_channel::<Outcome>();
    let shell = Shell {
        session: session.clone(),
        cell: cell.clone(),
        counters: counters.clone(),
        clock: clock.clone(),
        query_timeout: config.query_timeout(),
        recover_tx,
        done_tx,
        cancel: Arc::new(AtomicBool::new(false)),
        served,
    };
    let mut table = SessionTable::new(&cell, config.table(), clock, counters.clone());
    if !restored.is_empty() {
        info!(
            cell,
            sessions = restored.len(),
            "finished sessions restored from the record"
        );
    }
    table.restore(restored);
    if bins.enabled {
        if let Some(state) = bins.publishable(MemoryCause::Restored) {
            shell.publish_memory(&state).await;
        }
    }
    // Sessions already under way (this node restarted): their state, from camera-edge.
    shell.query_state(select::open_sessions(&cell));
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    info!(cell, "consensus ready");
    loop {
        let actions = tokio::select! {
            _ = shutdown.wait() => break,
            s = manifests.recv_async() => match s {
                Ok(s) => shell.inbound(&mut table, s.key_expr().as_str(), &s.payload().to_bytes()),
                Err(_) => break,
            },
            s = features.recv_async() => match s {
                Ok(s) => shell.inbound(&mut table, s.key_expr().as_str(), &s.payload().to_bytes()),
                Err(_) => break,
            },
            s = acceptances.recv_async() => match s {
                Ok(s) => shell.inbound(&mut table, s.key_expr().as_str(), &s.payload().to_bytes()),
                Err(_) => break,
            },
            Some((key, message)) = recover_rx.recv() => {
                counters.incr(counters::RECOVERED);
                // Camera-edge serves the manifests, features and acceptances of open sessions,
                // another consensus the manifests and decisions of decided ones (which close them
                // here too); the query takes nothing else.
                match key {
                    Key::Manifest { .. }
                    | Key::Features { worker: Some(_), .. }
                    | Key::Accepted { .. }
                    | Key::Decision { .. } => table.on_inbound(message).into_iter().collect(),
                    _ => Vec::new(),
                }
            }
            Some(sid) = asked_rx.recv() => table.on_asked(&sid).into_iter().collect(),
            s = emptied.recv_async() => match s {
                Ok(s) => {
                    shell.on_emptied(&mut bins, s.key_expr().as_str(), &s.payload().to_bytes()).await;
                    Vec::new()
                }
                Err(_) => break,
            },
            s = arm_status.recv_async() => match s {
                Ok(s) => {
                    shell.on_arm_status(&mut bins, s.key_expr().as_str(), &s.payload().to_bytes()).await;
                    Vec::new()
                }
                Err(_) => break,
            },
            Some(outcome) = done_rx.recv() => {
                shell.finish(&mut table, &mut bins, outcome).await;
                Vec::new()
            }
            _ = tick.tick() => table.tick(),
        };
        for action in actions {
            shell.act(action, &mut table, &mut bins).await;
        }
        // Every session's end is on disk before the next input is read.
        for finished in table.take_new_finished() {
            let Some(record) = record.as_mut() else {
                break;
            };
            if let Err(e) = record.append(&finished, || table.finished_all().collect()) {
                counters.incr(counters::RECORD_FAILURES);
                warn!(
                    session = finished.session,
                    "not recorded; a restart will not know this id: {e}"
                );
            }
        }
    }
    // Decisions under way give up at their next partition; a restarted consensus recovers their
    // sessions from camera-edge.
    shell.cancel.store(true, Ordering::Relaxed);
    info!(cell, "consensus stopped");
    Ok(())
}

/// Opens a Zenoh session and runs consensus until `shutdown` (`urs node consensus`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    config: ConsensusConfig,
    shutdown: Shutdown,
) -> Result<(), ConsensusError> {
    let session = urs_bus::open(bus).await?;
    run(session, config, Counters::default(), shutdown).await
}
