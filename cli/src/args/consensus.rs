//! Command-line options of the consensus node (filled in as the node's configuration moves to serde).
