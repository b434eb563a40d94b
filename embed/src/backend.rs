//! What turns images into features: the CNN, or a synthetic stand-in for measuring dispatch.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::{EmbedError, EmbedInput, Embedder};

/// Which backend a worker runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// The ONNX model through ONNX Runtime.
    #[default]
    Onnx,
    /// Holds each frame for a fixed time without using the CPU (as an accelerator would) and
    /// returns features derived from the image bytes: for benchmarking dispatch, not for sorting.
    Synthetic,
}

impl BackendKind {
    /// Every backend, in the order the command line lists them.
    pub const ALL: [BackendKind; 2] = [BackendKind::Onnx, BackendKind::Synthetic];

    /// The lowercase name used by serde and the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            BackendKind::Onnx => "onnx",
            BackendKind::Synthetic => "synthetic",
        }
    }
}

impl std::fmt::Display for BackendKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A backend name that is not one of [`BackendKind::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown backend {0:?} (expected onnx or synthetic)")]
pub struct UnknownBackend(pub String);

impl std::str::FromStr for BackendKind {
    type Err = UnknownBackend;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        BackendKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| UnknownBackend(s.to_string()))
    }
}

/// A synthetic backend: `hold` per frame, `dim` values hashed from the bytes.
#[derive(Debug, Clone)]
pub struct Synthetic {
    /// Time each frame takes.
    pub hold: Duration,
    /// Feature dimension.
    pub dim: usize,
}

impl Synthetic {
    fn features(&self, data: &[u8]) -> Vec<f32> {
        // FNV-1a over the bytes, then a xorshift stream: the same image always gives the same values.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in data {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        (0..self.dim)
            .map(|_| {
                h ^= h << 13;
                h ^= h >> 7;
                h ^= h << 17;
                (h >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect()
    }
}

/// The backend of a worker.
#[derive(Debug)]
pub enum Backend {
    /// ONNX Runtime.
    Onnx(Box<Embedder>),
    /// Synthetic.
    Synthetic(Synthetic),
}

impl From<Embedder> for Backend {
    fn from(e: Embedder) -> Self {
        Backend::Onnx(Box::new(e))
    }
}

impl Backend {
    /// Model id announced in the features: the feature space (model and recipe).
    pub fn model_id(&self) -> String {
        match self {
            Backend::Onnx(e) => e.feature_space(),
            Backend::Synthetic(_) => "synthetic".into(),
        }
    }

    /// Model hash announced in the features.
    pub fn model_sha256(&self) -> String {
        match self {
            Backend::Onnx(e) => e.model().spec.sha256.clone(),
            Backend::Synthetic(s) => format!("synthetic-{}-{}us", s.dim, s.hold.as_micros()),
        }
    }

    /// Embeds a batch; blocking (call it off the async runtime).
    pub fn embed(&mut self, images: &[EmbedInput<'_>]) -> Vec<Result<Vec<f32>, EmbedError>> {
        match self {
            Backend::Onnx(e) => e.embed(images),
            Backend::Synthetic(s) => {
                std::thread::sleep(s.hold * images.len() as u32);
                images.iter().map(|i| Ok(s.features(i.data))).collect()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_protocol::ImageEncoding;

    #[test]
    fn synthetic_features_are_deterministic_and_distinct() {
        let mut b = Backend::Synthetic(Synthetic {
            hold: Duration::from_millis(1),
            dim: 16,
        });
        let a1 = b.embed(&[
            EmbedInput::whole(b"one", ImageEncoding::Jpeg),
            EmbedInput::whole(b"two", ImageEncoding::Jpeg),
        ]);
        let a2 = b.embed(&[EmbedInput::whole(b"one", ImageEncoding::Jpeg)]);
        let (x, y) = (a1[0].as_ref().unwrap(), a1[1].as_ref().unwrap());
        assert_eq!(x, a2[0].as_ref().unwrap());
        assert_ne!(x, y);
        assert!(x.iter().all(|v| (0.0..1.0).contains(v)));
    }
}
