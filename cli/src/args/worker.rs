//! Command-line options of the worker node (filled in as the node's configuration moves to serde).
