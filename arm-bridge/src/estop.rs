//! The emergency stop: listened to on its own task (so it interrupts a motion at once), journalled
//! before it is acknowledged, and in force across a restart until an explicit reset.

use tokio::sync::watch;
use tracing::{info, warn};
use urs_bus::Counters;
use urs_protocol::keys::select;
use urs_protocol::{ArmState, ArmStatus, Inbound};

use crate::node::Bridge;
use crate::{counters, BridgeError};

/// Resolves once the emergency stop is engaged (at once if it already is), with its reason.
pub(crate) async fn engaged(stop: &mut watch::Receiver<Option<String>>) -> String {
    let state = stop
        .wait_for(|s| s.is_some())
        .await
        .map(|s| s.clone().unwrap_or_default());
    match state {
        Ok(s) => s,
        // The listener is gone only when the bus is closing; never a reason to halt by itself.
        Err(_) => std::future::pending().await,
    }
}

/// Listens to the arm's emergency-stop key and keeps the latest state in `tx`.
pub(crate) async fn listen(
    sub: urs_bus::zenoh::pubsub::Subscriber<
        urs_bus::zenoh::handlers::FifoChannelHandler<urs_bus::zenoh::sample::Sample>,
    >,
    tx: watch::Sender<Option<String>>,
    counters: Counters,
) {
    while let Ok(s) = sub.recv_async().await {
        // `decode_keyed` refuses a stop whose body names another arm than its key.
        if let Some(Inbound::EStop(e)) = crate::node::inbound(&counters, &s) {
            let state = e.engaged.then(|| {
                if e.reason.is_empty() {
                    "no reason given".to_string()
                } else {
                    e.reason.clone()
                }
            });
            tx.send_replace(state);
        }
    }
}

impl Bridge {
    /// Why the arm must not move now: the operator's stop, or a reset the journal could not
    /// record (a restart would come up stopped, so the bridge stays stopped).
    pub(crate) fn stop_reason(&self) -> Option<String> {
        match self.stop.borrow().clone() {
            Some(reason) => Some(reason),
            None if self.stopped => {
                Some("the reset could not be journalled; send it again".to_string())
            }
            None => None,
        }
    }

    /// The key a reset is sent on.
    pub(crate) fn estop_key(&self) -> String {
        select::estop(&self.config.cell, &self.config.arm)
    }

    /// An emergency-stop status of the arm (not of a command).
    fn estop_status(&self, state: ArmState, detail: String) -> ArmStatus {
        ArmStatus {
            session: self.last_session.clone(),
            arm: self.config.arm.clone(),
            seq: 0,
            object: 0,
            state,
            sim_time_ms: self.arm.time_ms(),
            detail: urs_protocol::limits::clip_text(detail),
            joints: self.arm.joints(),
        }
    }

    /// The journal says the bridge went down stopped: it comes up stopped, halts the arm to be
    /// sure, and says so.
    pub(crate) async fn come_up_stopped(&mut self, reason: &str) {
        if let Err(e) = self.arm.halt().await {
            warn!(arm = self.config.arm, "halting the arm failed: {e}");
        }
        warn!(
            arm = self.config.arm,
            "came up emergency-stopped (engaged before a restart: {reason}); reset on {}",
            self.estop_key()
        );
        let status = self.estop_status(ArmState::EmergencyStop, reason.to_string());
        self.report_status(&status).await;
    }

    /// Reacts to a change of the emergency stop: an engaged stop halts the arm, is journalled
    /// (synced) and only then acknowledged on the status key; a reset is journalled, then
    /// acknowledged. Returns whether the arm was reset (free to move again).
    pub(crate) async fn on_estop(&mut self) -> Result<bool, BridgeError> {
        let state = self.stop.borrow().clone();
        match (state, self.stopped) {
            (Some(reason), false) => {
                self.counters.incr(counters::ESTOPS);
                self.stopped = true;
                if let Err(e) = self.arm.halt().await {
                    warn!(arm = self.config.arm, "halting the arm failed: {e}");
                }
                warn!(arm = self.config.arm, "emergency stop engaged: {reason}");
                let r = reason.clone();
                let detail = match self.journal.write(move |j| j.record_estop(Some(&r))).await {
                    Ok(()) => reason,
                    Err(e) => {
                        // Still stopped here; say that a restart would not be.
                        self.counters.incr(counters::ESTOP_NOT_JOURNALLED);
                        warn!(arm = self.config.arm, "emergency stop not journalled: {e}");
                        format!("{reason} (not journalled: a restart would not come up stopped)")
                    }
                };
                let status = self.estop_status(ArmState::EmergencyStop, detail);
                self.report_status(&status).await;
                Ok(false)
            }
            (None, true) => match self.journal.write(|j| j.record_estop(None)).await {
                Ok(()) => {
                    self.stopped = false;
                    info!(arm = self.config.arm, "emergency stop reset");
                    let status =
                        self.estop_status(ArmState::Reset, "emergency stop reset".to_string());
                    self.report_status(&status).await;
                    Ok(true)
                }
                Err(e) => {
                    self.counters.incr(counters::ESTOP_NOT_JOURNALLED);
                    warn!(
                        arm = self.config.arm,
                        "emergency stop reset not journalled, still stopped: {e}"
                    );
                    let status = self.estop_status(
                        ArmState::EmergencyStop,
                        format!("reset not journalled ({e}); still stopped"),
                    );
                    self.report_status(&status).await;
                    Ok(false)
                }
            },
            _ => Ok(false),
        }
    }
}
