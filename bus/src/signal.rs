//! Stopping: a shutdown signal shared by the tasks of a process, fired by Ctrl-C or SIGTERM.

/// A stop signal shared by the tasks of a process.
#[derive(Debug, Clone)]
pub struct Shutdown {
    rx: tokio::sync::watch::Receiver<bool>,
}

/// The sender side of [`Shutdown`].
#[derive(Debug)]
pub struct ShutdownTrigger {
    tx: tokio::sync::watch::Sender<bool>,
}

/// A new stop signal and its trigger.
pub fn shutdown_pair() -> (ShutdownTrigger, Shutdown) {
    let (tx, rx) = tokio::sync::watch::channel(false);
    (ShutdownTrigger { tx }, Shutdown { rx })
}

impl ShutdownTrigger {
    /// Tells every holder of the [`Shutdown`] to stop.
    pub fn trigger(&self) {
        // Nobody listening any more is fine: there is nothing left to stop.
        let _ = self.tx.send(true);
    }
}

impl Shutdown {
    /// Resolves once a stop was asked for (or the trigger was dropped).
    pub async fn wait(&mut self) {
        // An error means the trigger is gone, which also means stop.
        let _ = self.rx.wait_for(|stop| *stop).await;
    }
    /// Whether a stop was asked for.
    pub fn is_triggered(&self) -> bool {
        *self.rx.borrow()
    }
}

/// A [`Shutdown`] that fires on Ctrl-C or SIGTERM, for the binaries. Needs a tokio runtime.
pub fn stop_on_signal() -> Shutdown {
    let (trigger, shutdown) = shutdown_pair();
    tokio::spawn(async move {
        ctrl_c_or_term().await;
        trigger.trigger();
    });
    shutdown
}

/// How long a node that was asked to stop waits for its Zenoh session to close its links: the
/// process is gone within a second of SIGINT or SIGTERM even when a link's close hangs (a router
/// took 2.9 s under a flood of liveliness tokens, its TLS links closing in the race
/// docs/security.md describes).
pub const CLOSE_WITHIN: std::time::Duration = std::time::Duration::from_millis(600);

/// Closes `session`, waiting at most `within`, for a process about to exit: `Ok(true)` when it
/// closed, `Ok(false)` when the wait ran out. Then the session is leaked rather than dropped (its
/// drop would wait for the close again): the operating system closes the sockets when the
/// process exits, and peers see the links go as they would see a crash. The close runs on a task
/// of its own: Zenoh's close can block the thread that polls it (a router's did for 1.5 s after
/// 100 000 messages per key kind, so a timeout polled beside it on that thread fired late).
pub async fn close_within(
    session: zenoh::Session,
    within: std::time::Duration,
) -> Result<bool, crate::BusError> {
    let closing = session.clone();
    let task = tokio::spawn(async move { closing.close().await });
    match tokio::time::timeout(within, task).await {
        Ok(Ok(closed)) => closed
            .map(|()| true)
            .map_err(crate::BusError::zenoh("close", "the session")),
        Ok(Err(e)) => {
            tracing::warn!("closing the Zenoh session failed: {e}; stopping anyway");
            std::mem::forget(session);
            Ok(false)
        }
        Err(_) => {
            tracing::warn!(
                ms = within.as_millis() as u64,
                "the Zenoh session did not close in time; stopping anyway"
            );
            std::mem::forget(session);
            Ok(false)
        }
    }
}

/// Resolves on Ctrl-C or SIGTERM, for the binaries.
pub async fn ctrl_c_or_term() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_session_with_a_peer_closes_within_the_bound() {
        let (a, b) = crate::config::loopback_pair().await;
        let started = std::time::Instant::now();
        assert!(close_within(a, CLOSE_WITHIN).await.unwrap());
        assert!(started.elapsed() < std::time::Duration::from_secs(1));
        assert!(close_within(b, CLOSE_WITHIN).await.unwrap());
    }
}
