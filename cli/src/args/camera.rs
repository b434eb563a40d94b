//! Command-line options of the camera node (filled in as the node's configuration moves to serde).
