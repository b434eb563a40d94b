//! Settling the sessions a dead camera-edge left open: with a state folder
//! ([`CameraConfig::state_dir`]) each session is recorded as open before its manifest goes out
//! and the record removed at its end; a restarted camera-edge asks the cell how each one it finds
//! ended ([`recover_open_sessions`]).

use tracing::{error, info, warn};
use urs_bus::zenoh::Session;
use urs_bus::Counters;
use urs_core::SharedClock;
use urs_protocol::ErrorCode;

use crate::config::CameraConfig;
use crate::counters;
use crate::lifecycle::{End, Failure, Lifecycle, Outcome};
use crate::outcome::{on_message, publish_error, subscribe_outcomes, Asker, Outcomes, Waits, TICK};
use crate::record::{OpenRecord, StateDir};
use crate::EdgeError;

/// The reason of the error a restarted camera-edge publishes for a session a dead one left open.
pub const RESTARTED: &str = "camera-edge restarted mid-session; run the batch again";

/// How many times a restarted camera-edge asks for an open session's end before it fails it.
const RECOVERY_ASKS: u32 = 3;

/// A session a dead camera-edge left open, and what its restart made of it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Recovered {
    /// Session id.
    pub session: String,
    /// Executed (the cell finished it meanwhile) or failed (failed loudly now).
    pub outcome: Outcome,
    /// What made it fail.
    pub failure: Option<Failure>,
    /// Why, in words.
    pub reason: String,
    /// Whether a `SessionError` was published for it.
    pub error_published: bool,
}

/// Open-session records settled at start, waiting to be removed once reported.
#[derive(Debug, Clone, Default)]
pub struct SettledRecords(std::sync::Arc<std::sync::Mutex<Vec<OpenRecord>>>);

impl SettledRecords {
    fn push(&self, record: OpenRecord) {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(record);
    }

    /// Removes the records held (each once).
    pub(crate) fn close_all(&self) {
        let records: Vec<OpenRecord> =
            std::mem::take(&mut *self.0.lock().unwrap_or_else(|p| p.into_inner()));
        for r in records {
            close_record(Some(r));
        }
    }
}

/// Closes a session's record (if it has one); a failure to is logged (the next start would
/// find the session open and ask the cell for its end again).
pub(crate) fn close_record(record: Option<OpenRecord>) {
    if let Some(r) = record {
        let sid = r.session.session.clone();
        if let Err(e) = r.close() {
            error!(
                session = sid,
                "the session's open record could not be removed: {e}"
            );
        }
    }
}

/// Settles the sessions of `config.cell` a dead camera-edge left open in `config.state_dir`
/// (nothing without one): each is asked for its end (consensus's decision, the arm-bridges'
/// latest status), a few times, `query_interval_ms` apart. One the arm-bridge completed is
/// executed (it is not run again); one that is decided and still executing is followed up to
/// `execution_wait_ms`; any other is failed loudly: a `SessionError` (stage `camera-edge`, code
/// `timeout`, reason [`RESTARTED`]) goes out for every node to see, and the log says so.
/// Camera-edge fails rather than resumes them: their frames were only in the dead process's
/// memory (a camera's captures cannot be taken again as they were), and a failed session is
/// simply run again.
pub async fn recover_open_sessions(
    session: &Session,
    config: &CameraConfig,
    counters: &Counters,
    clock: &SharedClock,
) -> Result<(Vec<Recovered>, SettledRecords), EdgeError> {
    let records = SettledRecords::default();
    let Some(dir) = &config.state_dir else {
        return Ok((Vec::new(), records));
    };
    let orphans = StateDir::new(dir)
        .orphans(&config.cell)
        .map_err(EdgeError::State)?;
    let waits = Waits::of(config);
    let mut settled = Vec::new();
    for record in orphans {
        let sid = record.session.session.clone();
        warn!(
            session = sid,
            pid = record.session.pid,
            "a session left open by a camera-edge that died; asking the cell for its end"
        );
        let end = settle(session, &config.cell, &sid, &waits, counters, clock).await?;
        let mut recovered = Recovered {
            session: sid.clone(),
            outcome: end.outcome,
            failure: end.failure,
            reason: end.reason.clone(),
            error_published: false,
        };
        if end.outcome == Outcome::Executed {
            info!(
                session = sid,
                "the session left open was executed meanwhile"
            );
        } else {
            let reason = if end.reason.is_empty() {
                RESTARTED.to_string()
            } else {
                format!("{RESTARTED} ({})", end.reason)
            };
            recovered.error_published = publish_error(
                session,
                &config.cell,
                &sid,
                ErrorCode::Timeout,
                &reason,
                counters,
            )
            .await;
            error!(session = sid, "session failed: {reason}");
            recovered.failure = Some(Failure::Restarted);
            recovered.reason = reason;
        }
        // Removed once the report naming it is out, not now: see `DispatchReport::close_settled`.
        records.push(record);
        settled.push(recovered);
    }
    Ok((settled, records))
}

/// Asks the cell for one session's end (live messages heard meanwhile count too).
async fn settle(
    session: &Session,
    cell: &str,
    sid: &str,
    waits: &Waits,
    counters: &Counters,
    clock: &SharedClock,
) -> Result<End, EdgeError> {
    let Outcomes {
        mut decisions,
        mut errors,
        mut arm,
    } = subscribe_outcomes(session, cell, sid, counters).await?;
    let mut asker = Asker::new(session, cell, sid, waits.query_interval, counters);
    let mut lifecycle = Lifecycle::announced(sid);
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let start = clock.monotonic();
    let mut asked = 0u32;
    let mut next_ask = start;
    let mut execution_deadline = None;
    while !lifecycle.is_over() {
        tokio::select! {
            s = decisions.recv() => {
                let Some(s) = s else { break };
                on_message(&mut lifecycle, &s.item);
            }
            s = errors.recv() => {
                let Some(s) = s else { break };
                on_message(&mut lifecycle, &s.item);
            }
            s = arm.recv() => {
                let Some(s) = s else { break };
                on_message(&mut lifecycle, &s.item);
            }
            item = asker.rx.recv() => {
                if let Some(message) = item {
                    on_message(&mut lifecycle, &message);
                }
            }
            _ = tick.tick() => {
                let now = clock.monotonic();
                if lifecycle.decided() {
                    // Decided and being executed: followed to its end.
                    let deadline = *execution_deadline.get_or_insert(now + waits.execution);
                    if now >= deadline {
                        lifecycle.time_out(waits.execution.as_millis() as u64);
                    }
                } else if asked >= RECOVERY_ASKS && now >= next_ask {
                    lifecycle.fail(Failure::Restarted, String::new());
                }
                if now >= next_ask && !lifecycle.is_over() {
                    next_ask = now + waits.query_interval;
                    asked += 1;
                    counters.incr(counters::END_QUERIES);
                    asker.ask(!lifecycle.decided());
                }
            }
        }
    }
    Ok(lifecycle
        .end()
        .cloned()
        .unwrap_or_else(|| End::failed(Failure::Restarted, String::new())))
}
