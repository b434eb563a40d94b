//! Logging to stderr with `tracing`.

/// Logs to stderr, filtered by `RUST_LOG` (default `info`, Zenoh's own chatter at `warn`).
pub fn init_tracing() {
    init_tracing_with("info,zenoh=warn,zenoh_transport=warn,zenoh_link=warn");
}

/// Logs to stderr, filtered by `RUST_LOG`, else by `default_filter`. A second call (tests, the
/// demo) keeps the first subscriber.
pub fn init_tracing_with(default_filter: &str) {
    use std::io::IsTerminal;
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_filter));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .try_init();
}
