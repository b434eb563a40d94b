//! Real ONNX Runtime inference on real images.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use urs_embed::{ort_environment, EmbedInput, Embedder, Recipe, ResolvedModel};
use urs_protocol::ImageEncoding;
use urs_tests::{model_options, read_npy_f32, sample_dir, shared_dir};

fn embedder() -> Option<Embedder> {
    let opts = model_options()?;
    let dir = opts.model_dir.unwrap();
    let model = ResolvedModel::find(&dir, &opts.model).unwrap();
    let env = ort_environment(&opts.ort_lib.unwrap()).unwrap();
    Some(Embedder::new(&env, model, 1).unwrap())
}

#[test]
fn converted_model_matches_the_reference_probe() {
    let Some(mut emb) = embedder() else { return };
    let Some(shared) = shared_dir() else { return };
    let probe = shared.join("reference/model-probe");
    let (shape, input) = read_npy_f32(&probe.join("efficientnet_lite0_input.npy")).unwrap();
    let (_, expected) = read_npy_f32(&probe.join("efficientnet_lite0_features.npy")).unwrap();
    assert_eq!(shape[1..], [3, 224, 224]);
    let got = emb.run_preprocessed(input, shape[0]).unwrap();
    let max_diff = got
        .iter()
        .flatten()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(max_diff < 1e-4, "max abs diff {max_diff}");
}

#[test]
fn sample_images_give_deterministic_features() {
    let Some(mut emb) = embedder() else { return };
    let paths = ["driver/11.jpg", "pen/11.jpg", "usb/31.jpg"];
    let images: Vec<Vec<u8>> = paths
        .iter()
        .map(|p| std::fs::read(sample_dir().join(p)).unwrap())
        .collect();
    let batch: Vec<EmbedInput<'_>> = images
        .iter()
        .map(|d| EmbedInput::whole(d, ImageEncoding::Jpeg))
        .collect();
    let first: Vec<Vec<f32>> = emb.embed(&batch).into_iter().map(Result::unwrap).collect();
    let again: Vec<Vec<f32>> = emb.embed(&batch).into_iter().map(Result::unwrap).collect();
    assert_eq!(first, again, "same input, same bits");
    for f in &first {
        assert_eq!(f.len(), 1280);
        assert!(
            f.iter().all(|v| v.is_finite() && *v >= 0.0),
            "ReLU6 features are >= 0"
        );
        let norm = f.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!(norm > 1.0, "norm {norm}");
    }
    // Different objects, different features.
    assert_ne!(first[0], first[1]);
    // One image alone gives what it gave in the batch.
    let alone = emb.embed(&batch[..1]).remove(0).unwrap();
    let diff = alone
        .iter()
        .zip(&first[0])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(diff < 1e-5, "batch vs single {diff}");
}

#[test]
fn corrupt_images_are_rejected_without_spoiling_the_batch() {
    let Some(mut emb) = embedder() else { return };
    let good = std::fs::read(sample_dir().join("clamp/11.jpg")).unwrap();
    let truncated = good[..good.len() / 3].to_vec();
    let garbage = b"\xff\xd8\xff\xe0 this is not a jpeg at all".to_vec();
    let png_as_jpeg = b"\x89PNG\r\n\x1a\n".to_vec();
    let batch: Vec<EmbedInput<'_>> = vec![
        EmbedInput::whole(&good, ImageEncoding::Jpeg),
        EmbedInput::whole(&truncated, ImageEncoding::Jpeg),
        EmbedInput::whole(&garbage, ImageEncoding::Jpeg),
        EmbedInput::whole(&png_as_jpeg, ImageEncoding::Png),
        EmbedInput::whole(&good, ImageEncoding::Jpeg),
    ];
    let results = emb.embed(&batch);
    assert!(results[0].is_ok() && results[4].is_ok());
    for r in &results[1..4] {
        let err = r.as_ref().unwrap_err().to_string();
        assert!(err.starts_with("image: cannot decode"), "{err}");
    }
    assert_eq!(results[0].as_ref().unwrap(), results[4].as_ref().unwrap());
}

fn png(img: &image::RgbImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// The pipeline's recipe (object region, flip averaging, power and L2 normalisation) is exactly:
/// crop, embed the mirror image and the image, average, signed square root, normalise.
#[test]
fn the_recipe_crops_mirrors_averages_and_normalises() {
    let Some(plain) = embedder() else { return };
    let mut plain = plain;
    let jpeg = std::fs::read(sample_dir().join("driver/11.jpg")).unwrap();
    let full = image::load_from_memory(&jpeg).unwrap().into_rgb8();
    let roi = urs_protocol::Roi {
        x: 60,
        y: 30,
        width: 150,
        height: 150,
    };
    let crop = image::imageops::crop_imm(&full, roi.x, roi.y, roi.width, roi.height).to_image();
    let mirrored = image::imageops::flip_horizontal(&crop);
    let (crop_png, mirrored_png) = (png(&crop), png(&mirrored));
    let parts = plain.embed(&[
        EmbedInput::whole(&mirrored_png, ImageEncoding::Png),
        EmbedInput::whole(&crop_png, ImageEncoding::Png),
    ]);
    let (a, b) = (parts[0].as_ref().unwrap(), parts[1].as_ref().unwrap());
    let mut expected: Vec<f32> = a
        .iter()
        .zip(b)
        .map(|(x, y)| {
            let m = x / 2.0 + y / 2.0;
            m.signum() * m.abs().sqrt()
        })
        .collect();
    let norm = expected
        .iter()
        .map(|v| f64::from(*v).powi(2))
        .sum::<f64>()
        .sqrt();
    for v in &mut expected {
        *v = (f64::from(*v) / norm) as f32;
    }

    let mut with_recipe = embedder().unwrap().with_recipe(Recipe::DEFAULT);
    assert_eq!(
        with_recipe.feature_space(),
        "efficientnet_lite0+flip+sqrt+l2"
    );
    let got = with_recipe.embed(&[
        EmbedInput {
            data: &jpeg,
            encoding: ImageEncoding::Jpeg,
            roi: Some(roi),
        },
        // A region outside the image is this image's error alone.
        EmbedInput {
            data: &jpeg,
            encoding: ImageEncoding::Jpeg,
            roi: Some(urs_protocol::Roi {
                x: 300,
                y: 0,
                width: 100,
                height: 100,
            }),
        },
    ]);
    let got0 = got[0].as_ref().unwrap();
    let diff = got0
        .iter()
        .zip(&expected)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(diff < 1e-6, "max diff {diff}");
    let norm = got0.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5, "norm {norm}");
    let err = got[1].as_ref().unwrap_err().to_string();
    assert!(err.contains("outside"), "{err}");
}
