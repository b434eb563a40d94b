//! Property tests of the image decoder (`urs_vision::decode_rgb`) that the embedder runs on every
//! frame from the network, through its own entry ([`Preprocessor::push`]) too: damaged real
//! JPEGs and PNGs (bytes flipped, cut, or a header claiming a huge size) and arbitrary bytes are
//! refused with an error or decoded, never a panic and never an unbounded allocation.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use urs_embed::{ModelSpec, Preprocessor};
use urs_protocol::ImageEncoding;

/// `urs_vision::decode_rgb` as width, height and bytes.
fn decode_rgb(data: &[u8], encoding: ImageEncoding) -> Result<(u32, u32, Vec<u8>), String> {
    let img = urs_vision::decode_rgb(data, encoding).map_err(|e| e.to_string())?;
    let (w, h) = img.dimensions();
    Ok((w, h, img.into_raw()))
}

/// What the embedder does with the bytes first: decode and preprocess (to a small input).
fn embed_input(data: &[u8], encoding: ImageEncoding) -> Result<Vec<f32>, String> {
    let spec = ModelSpec {
        id: "probe".into(),
        onnx: "probe.onnx".into(),
        sha256: String::new(),
        input_name: "x".into(),
        output_name: "y".into(),
        input_size: 16,
        mean: [0.0; 3],
        std: [1.0; 3],
        feature_dim: 1,
    };
    let mut out = Vec::new();
    Preprocessor::new(&spec)
        .push(data, encoding, &mut out)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

fn sample_jpeg() -> Vec<u8> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../samples/tools-blc2/allen/11.jpg"
    );
    std::fs::read(path).unwrap()
}

fn sample_png() -> Vec<u8> {
    let (w, h, rgb) = decode_rgb(&sample_jpeg(), ImageEncoding::Jpeg).unwrap();
    let img = image::RgbImage::from_raw(w, h, rgb).unwrap();
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn config() -> Config {
    Config {
        cases: 300,
        rng_seed: RngSeed::Fixed(0x4a50_4547),
        failure_persistence: None,
        ..Config::default()
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn damaged_jpegs_are_refused_or_decoded(
        flips in proptest::collection::vec((any::<usize>(), 1u8..=255), 1..8),
        cut in any::<usize>(),
        do_cut in any::<bool>(),
    ) {
        let mut data = sample_jpeg();
        let n = data.len();
        for (at, xor) in flips {
            data[at % n] ^= xor;
        }
        if do_cut {
            data.truncate(cut % n);
        }
        if let Ok((w, h, rgb)) = decode_rgb(&data, ImageEncoding::Jpeg) {
            prop_assert_eq!(rgb.len(), (w * h * 3) as usize);
            prop_assert_eq!(embed_input(&data, ImageEncoding::Jpeg).map(|v| v.len()), Ok(3 * 16 * 16));
        } else {
            prop_assert!(embed_input(&data, ImageEncoding::Jpeg).is_err());
        }
    }

    #[test]
    fn damaged_pngs_are_refused_or_decoded(
        flips in proptest::collection::vec((any::<usize>(), 1u8..=255), 1..8),
    ) {
        let mut data = sample_png();
        let n = data.len();
        for (at, xor) in flips {
            data[at % n] ^= xor;
        }
        if let Ok((w, h, rgb)) = decode_rgb(&data, ImageEncoding::Png) {
            prop_assert_eq!(rgb.len(), (w * h * 3) as usize);
        }
    }

    #[test]
    fn arbitrary_bytes_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        prop_assert!(decode_rgb(&bytes, ImageEncoding::Jpeg).is_err());
        prop_assert!(decode_rgb(&bytes, ImageEncoding::Png).is_err());
    }
}

#[test]
fn a_header_claiming_a_huge_image_is_refused_before_allocating() {
    // A PNG whose IHDR says 60000 x 60000: over the 8192 px side limit.
    let mut png = sample_png();
    png[16..20].copy_from_slice(&60_000u32.to_be_bytes());
    png[20..24].copy_from_slice(&60_000u32.to_be_bytes());
    let err = decode_rgb(&png, ImageEncoding::Png).unwrap_err();
    assert!(err.contains("cannot decode png"), "{err}");
    let err = embed_input(&png, ImageEncoding::Png).unwrap_err();
    assert!(err.starts_with("image: cannot decode png"), "{err}");
    // The same for a JPEG's baseline frame header (SOF0).
    let mut jpeg = sample_jpeg();
    let sof = jpeg.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    jpeg[sof + 5..sof + 7].copy_from_slice(&60_000u16.to_be_bytes());
    jpeg[sof + 7..sof + 9].copy_from_slice(&60_000u16.to_be_bytes());
    assert!(decode_rgb(&jpeg, ImageEncoding::Jpeg).is_err());
}
