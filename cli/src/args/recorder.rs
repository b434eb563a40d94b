//! Command-line options of the recorder node (filled in as the node's configuration moves to serde).
