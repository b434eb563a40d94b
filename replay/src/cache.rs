//! The features `urs verify` has already re-made, by the bytes they were made from.
//!
//! A fresh feature is a pure function of the frame's bytes, its encoding and its region (that is
//! what verification checks), so a frame whose bytes were embedded earlier in the same
//! verification is not embedded again: its recorded features are compared with the fresh ones of
//! the first occurrence. A shift that sorts the same objects again (the soak, which re-sorts the
//! sample) re-runs the network once per distinct image; a real cell's frames never repeat, and
//! every one is embedded. Bounded by count (first in, first out); what it evicts is embedded
//! again when it comes back. Frames the embedder rejects are not kept (they are rare, and their
//! errors are not values).

use std::collections::{HashMap, VecDeque};

use sha2::{Digest, Sha256};
use urs_embed::EmbedInput;

/// Features kept by default: 4 096 vectors (about 23 MB at Lite2's 1 408 dimensions).
pub const DEFAULT_FRAME_CACHE: usize = 4096;

/// The digest a frame's fresh features are kept under: sha256 of its encoding, its region and
/// its bytes.
pub(crate) fn frame_key(input: &EmbedInput<'_>) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(format!("{:?}|{:?}|", input.encoding, input.roi).as_bytes());
    h.update(input.data);
    h.finalize().into()
}

/// Fresh features by frame digest, at most `capacity` of them.
#[derive(Debug, Default)]
pub(crate) struct FrameCache {
    capacity: usize,
    values: HashMap<[u8; 32], Vec<f32>>,
    order: VecDeque<[u8; 32]>,
}

impl FrameCache {
    /// An empty cache of at most `capacity` vectors (0: nothing is kept).
    pub(crate) fn new(capacity: usize) -> Self {
        Self {
            capacity,
            ..Self::default()
        }
    }

    /// The features kept for `key`, if any.
    pub(crate) fn get(&self, key: &[u8; 32]) -> Option<&Vec<f32>> {
        self.values.get(key)
    }

    /// Keeps `values` under `key`, evicting the oldest vector when full.
    pub(crate) fn insert(&mut self, key: [u8; 32], values: &[f32]) {
        if self.capacity == 0 || self.values.contains_key(&key) {
            return;
        }
        while self.values.len() >= self.capacity {
            match self.order.pop_front() {
                Some(old) => {
                    self.values.remove(&old);
                }
                None => break,
            }
        }
        self.values.insert(key, values.to_vec());
        self.order.push_back(key);
    }

    /// Vectors kept.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.values.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_protocol::{ImageEncoding, Roi};

    fn input(data: &[u8], roi: Option<Roi>) -> EmbedInput<'_> {
        EmbedInput {
            data,
            encoding: ImageEncoding::Jpeg,
            roi,
        }
    }

    #[test]
    fn the_key_covers_bytes_encoding_and_region() {
        let roi = Roi {
            x: 1,
            y: 2,
            width: 3,
            height: 4,
        };
        let a = frame_key(&input(b"abc", None));
        assert_eq!(a, frame_key(&input(b"abc", None)));
        assert_ne!(a, frame_key(&input(b"abd", None)));
        assert_ne!(a, frame_key(&input(b"abc", Some(roi))));
        let png = EmbedInput {
            data: b"abc",
            encoding: ImageEncoding::Png,
            roi: None,
        };
        assert_ne!(a, frame_key(&png));
    }

    #[test]
    fn bounded_first_in_first_out() {
        let mut c = FrameCache::new(2);
        c.insert([1; 32], &[1.0]);
        c.insert([2; 32], &[2.0]);
        c.insert([1; 32], &[9.0]);
        assert_eq!(
            c.get(&[1; 32]),
            Some(&vec![1.0]),
            "a kept vector is not replaced"
        );
        c.insert([3; 32], &[3.0]);
        assert_eq!(c.len(), 2);
        assert_eq!(c.get(&[1; 32]), None, "the oldest goes first");
        assert_eq!(c.get(&[3; 32]), Some(&vec![3.0]));
        let mut off = FrameCache::new(0);
        off.insert([1; 32], &[1.0]);
        assert_eq!(off.get(&[1; 32]), None);
    }
}
