//! Command-line options of the arm node (filled in as the node's configuration moves to serde).
