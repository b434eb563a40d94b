//! Helper tasks tied to the scope that spawned them.

/// Aborts a spawned helper task when dropped, however its owner returns (an error, a timeout, a
/// cancelled future).
pub struct AbortOnDrop(pub tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}
