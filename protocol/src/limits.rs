//! Size limits. Every decoder checks them before it allocates, so a lying length prefix or an
//! oversized payload is rejected instead of exhausting memory.

/// Largest encoded image a frame may carry (a 4K JPEG is ~3 MiB; a raw PNG of 1280x1024 RGB ~4 MiB).
pub const MAX_IMAGE_BYTES: usize = 16 * 1024 * 1024;
/// Largest encoded frame message: the image plus a little metadata.
pub const MAX_FRAME_MESSAGE_BYTES: usize = MAX_IMAGE_BYTES + 4096;
/// Largest width or height a frame may declare.
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// Largest feature vector dimension (EfficientNet-Lite gives 1280, Xception 2048).
pub const MAX_FEATURE_DIM: usize = 16384;
/// Objects in one sorting session.
pub const MAX_OBJECTS: usize = 4096;
/// Views of one object.
pub const MAX_VIEWS: u32 = 64;
/// Bins of one cell.
pub const MAX_BINS: u32 = 256;
/// Frames in flight a worker may announce in its liveliness token (`worker/<id>/<capacity>`,
/// 1 to this): camera-edge clamps a larger one, a worker announces at most this, and the router's
/// generated ACL allows exactly these keys, so one worker certificate has at most this many.
pub const MAX_WORKER_CAPACITY: u32 = 64;
/// MVEC partitions a manifest may ask for.
pub const MAX_PARTITIONS: u32 = 100_000;
/// Longest identifier (session, cell, worker, model, object class).
pub const MAX_ID_LEN: usize = 64;
/// Longest free-text field (an error reason, a detail).
pub const MAX_TEXT_LEN: usize = 4096;
/// Largest configuration a node publishes ([`crate::NodeConfig`]), as JSON text.
pub const MAX_CONFIG_JSON_BYTES: usize = 256 * 1024;
/// Largest non-frame message (a manifest of MAX_OBJECTS objects fits with room to spare).
pub const MAX_SMALL_MESSAGE_BYTES: usize = 1024 * 1024;

/// Shortens a free-text field to [`MAX_TEXT_LEN`] bytes at a character boundary.
pub fn clip_text(mut text: String) -> String {
    if text.len() > MAX_TEXT_LEN {
        let mut end = MAX_TEXT_LEN;
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        text.truncate(end);
    }
    text
}
