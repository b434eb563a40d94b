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
