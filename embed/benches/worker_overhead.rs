//! The inference worker's per-frame work beside ONNX Runtime alone, on one core.
//!
//! Every view of the sample becomes the `Frame` message camera-edge sends: its JPEG bytes and
//! the object's region, found as camera-edge finds it (`urs_vision::object_regions` against the
//! median of the views). Then, on one thread with one ONNX Runtime intra-op thread, as the worker
//! does per frame: decode the message, [`Embedder::embed`] (decode the JPEG, crop to the region,
//! mirror, resize and normalise both copies, the network on the pair, average, power and L2
//! normalisation), and encode the `Features` message it publishes. Beside it, on the same run:
//! ONNX Runtime alone on the pre-made input tensors (exactly what the embedder feeds the network),
//! and each step on its own.
//!
//! ```text
//! cargo bench -p urs-embed --bench worker_overhead -- [--model efficientnet_lite2_300]
//!     [--model-dir models] [--ort-lib PATH] [--sample samples/tools-blc2] [--passes 2]
//!     [--tensors OUT.npy] [--json]
//! ```
//!
//! `--tensors` writes the input tensors (float32, `[frames, copies, 3, S, S]`, the mirror image
//! first) for `tools/bench_worker.py`, which runs Python `onnxruntime` on them in the same run and
//! prints both rates and their ratio.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a benchmark: a broken set-up stops it

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use fast_image_resize::images::Image;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use urs_embed::embedder::average_copies;
use urs_embed::{flip_horizontal, EmbedConfig, EmbedInput, Embedder, Preprocessor};
use urs_protocol::{Features, Frame};

struct Args {
    model: String,
    model_dir: PathBuf,
    ort_lib: Option<PathBuf>,
    sample: PathBuf,
    passes: usize,
    tensors: Option<PathBuf>,
    json: bool,
}

fn args() -> Args {
    let mut a = Args {
        model: EmbedConfig::DEFAULT_MODEL.to_string(),
        model_dir: urs_embed::default_model_dir(),
        ort_lib: None,
        sample: urs_vision::bundled_sample_dir(),
        passes: 2,
        tensors: None,
        json: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--model" => a.model = value(),
            "--model-dir" => a.model_dir = value().into(),
            "--ort-lib" => a.ort_lib = Some(value().into()),
            "--sample" => a.sample = value().into(),
            "--passes" => a.passes = value().parse().expect("--passes N"),
            "--tensors" => a.tensors = Some(value().into()),
            "--json" => a.json = true,
            // What cargo bench passes to every bench binary.
            "--bench" => {}
            other => panic!("unknown option {other}"),
        }
    }
    a
}

/// The session's frames as camera-edge sends them (encoded messages).
fn frames(sample: &Path) -> Vec<Vec<u8>> {
    let objects = urs_vision::load_folder(sample, urs_vision::Layout::Auto, None)
        .unwrap_or_else(|e| panic!("the sample {}: {e}", sample.display()));
    let views: Vec<(u32, u32, &urs_vision::ViewImage)> = objects
        .iter()
        .enumerate()
        .flat_map(|(o, obj)| {
            obj.views
                .iter()
                .enumerate()
                .map(move |(v, view)| (o as u32, v as u32, view))
        })
        .collect();
    let decoded: Vec<image::RgbImage> = views
        .iter()
        .map(|(_, _, v)| urs_vision::decode_rgb(&v.data, v.encoding).unwrap())
        .collect();
    let refs: Vec<&image::RgbImage> = decoded.iter().collect();
    let regions = urs_vision::object_regions(&refs, None, true);
    views
        .iter()
        .zip(regions)
        .map(|((object, view, v), roi)| {
            let frame = Frame {
                session: "bench".into(),
                object: *object,
                view: *view,
                capture_ns: 0,
                encoding: v.encoding,
                width: v.width,
                height: v.height,
                data: v.data.clone(),
                roi: roi.filter(|r| r.fits(v.width, v.height)),
            };
            urs_protocol::encode(&frame).unwrap()
        })
        .collect()
}

/// What the worker does with one frame message: decode it, embed it, encode its features.
fn worker_frame(emb: &mut Embedder, message: &[u8]) -> Vec<u8> {
    let frame: Frame = urs_protocol::decode(message).unwrap();
    let input = EmbedInput {
        data: &frame.data,
        encoding: frame.encoding,
        roi: frame.roi,
    };
    let values = emb.embed(&[input]).pop().unwrap().unwrap();
    let features = Features {
        session: frame.session,
        object: frame.object,
        view: frame.view,
        model_id: emb.feature_space(),
        model_sha256: emb.model().spec.sha256.clone(),
        dim: values.len() as u32,
        values,
        worker: "worker-0".into(),
        capture_ns: frame.capture_ns,
        compute_us: 0,
    };
    urs_protocol::encode(&features).unwrap()
}

/// Time per call of each step, microseconds, summed over the frames.
#[derive(Default, Debug)]
struct Steps {
    message_decode: Duration,
    jpeg_decode: Duration,
    crop: Duration,
    flip: Duration,
    resize: Duration,
    normalise: Duration,
    preprocess_total: Duration,
    network: Duration,
    post: Duration,
    features_encode: Duration,
}

fn timed<T>(acc: &mut Duration, f: impl FnOnce() -> T) -> T {
    let t = Instant::now();
    let out = f();
    *acc += t.elapsed();
    out
}

/// Every step on its own for one frame; returns its network input (both copies).
fn steps_of(
    emb: &mut Embedder,
    pre: &mut Preprocessor,
    resizer: &mut Resizer,
    message: &[u8],
    s: &mut Steps,
) -> Vec<f32> {
    let spec = emb.model().spec.clone();
    let frame: Frame = timed(&mut s.message_decode, || {
        urs_protocol::decode(message).unwrap()
    });
    let img = timed(&mut s.jpeg_decode, || {
        urs_vision::decode_rgb(&frame.data, frame.encoding).unwrap()
    });
    let (w, h) = img.dimensions();
    let rgb = img.into_raw();
    let (w, h, rgb) = timed(&mut s.crop, || match frame.roi {
        Some(r) => urs_vision::crop_rgb(w, h, &rgb, r),
        None => (w, h, rgb),
    });
    let mirrored = timed(&mut s.flip, || flip_horizontal(w, &rgb));
    // The resize and the normalisation apart (as the preprocessor does them, for each copy)...
    let size = spec.input_size;
    let plane = (size * size) as usize;
    for copy in [&mirrored, &rgb] {
        let src = Image::from_vec_u8(w, h, copy.clone(), PixelType::U8x3).unwrap();
        let mut dst = Image::new(size, size, PixelType::U8x3);
        let options = ResizeOptions::new()
            .resize_alg(ResizeAlg::Convolution(FilterType::CatmullRom))
            .crop(0.0, 0.0, f64::from(w), f64::from(h));
        timed(&mut s.resize, || {
            resizer.resize(&src, &mut dst, &options).unwrap()
        });
        let mut chw = vec![0.0f32; 3 * plane];
        timed(&mut s.normalise, || {
            for (i, px) in dst.buffer().chunks_exact(3).enumerate() {
                for c in 0..3 {
                    chw[c * plane + i] = (px[c] as f32 - spec.mean[c]) / spec.std[c];
                }
            }
        });
        std::hint::black_box(&chw);
    }
    // ... and the preprocessor's own call, whose output the network gets.
    let mut input = Vec::with_capacity(2 * 3 * plane);
    timed(&mut s.preprocess_total, || {
        pre.push_rgb(w, h, mirrored, &mut input).unwrap();
        pre.push_rgb(w, h, rgb, &mut input).unwrap();
    });
    let rows = timed(&mut s.network, || {
        emb.run_preprocessed(input.clone(), 2).unwrap()
    });
    let mut v = timed(&mut s.post, || {
        let mut v = average_copies(&rows, spec.feature_dim);
        emb.recipe().normalise(&mut v);
        v
    });
    timed(&mut s.features_encode, || {
        let f = Features {
            session: frame.session.clone(),
            object: frame.object,
            view: frame.view,
            model_id: emb.feature_space(),
            model_sha256: spec.sha256.clone(),
            dim: v.len() as u32,
            values: std::mem::take(&mut v),
            worker: "worker-0".into(),
            capture_ns: 0,
            compute_us: 0,
        };
        std::hint::black_box(urs_protocol::encode(&f).unwrap());
    });
    input
}

fn write_npy(path: &Path, shape: &[usize], values: &[f32]) {
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({},), }}",
        dims.join(", ")
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    f.write_all(b"\x93NUMPY\x01\x00").unwrap();
    f.write_all(&(header.len() as u16).to_le_bytes()).unwrap();
    f.write_all(header.as_bytes()).unwrap();
    for v in values {
        f.write_all(&v.to_le_bytes()).unwrap();
    }
    f.flush().unwrap();
}

fn per_s(n: usize, d: Duration) -> f64 {
    n as f64 / d.as_secs_f64()
}

fn main() {
    let a = args();
    let config = EmbedConfig {
        model: a.model.clone(),
        threads: 1,
        ..EmbedConfig::default()
    };
    // The worker's own embedder: the same call, one intra-op thread.
    let mut emb = Embedder::from_config(&config, &a.model_dir, a.ort_lib.as_deref())
        .expect("the model and ONNX Runtime (run tools/setup.sh first)");
    assert!(
        emb.recipe().flip,
        "the bench measures the default recipe (flip)"
    );
    let spec = emb.model().spec.clone();
    let messages = frames(&a.sample);
    let n = messages.len();
    let cropped = messages
        .iter()
        .filter(|m| urs_protocol::decode::<Frame>(m).unwrap().roi.is_some())
        .count();

    // The tensors the embedder feeds the network, and each step timed on its own.
    let mut pre = Preprocessor::new(&spec);
    let mut resizer = Resizer::new();
    let mut steps = Steps::default();
    let mut tensors: Vec<Vec<f32>> = Vec::with_capacity(n);
    for m in &messages {
        tensors.push(steps_of(&mut emb, &mut pre, &mut resizer, m, &mut steps));
    }
    // They are the worker's: the network on them gives the worker's features.
    for (m, t) in messages.iter().zip(&tensors).take(3) {
        let frame: Frame = urs_protocol::decode(m).unwrap();
        let worker = emb
            .embed(&[EmbedInput {
                data: &frame.data,
                encoding: frame.encoding,
                roi: frame.roi,
            }])
            .pop()
            .unwrap()
            .unwrap();
        let rows = emb.run_preprocessed(t.clone(), 2).unwrap();
        let mut v = average_copies(&rows, spec.feature_dim);
        emb.recipe().normalise(&mut v);
        let diff = worker
            .iter()
            .zip(&v)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(diff < 1e-6, "tensors differ from the worker's: {diff}");
    }
    if let Some(path) = &a.tensors {
        let s = spec.input_size as usize;
        let flat: Vec<f32> = tensors.iter().flatten().copied().collect();
        write_npy(path, &[n, 2, 3, s, s], &flat);
    }

    // Interleaved frame by frame, so that both see the same load: the worker's path on a frame,
    // then ONNX Runtime alone on that frame's tensors.
    let mut worker_time = Duration::ZERO;
    let mut ort_time = Duration::ZERO;
    for _ in 0..a.passes.max(1) {
        for (m, input) in messages.iter().zip(&tensors) {
            let t = Instant::now();
            std::hint::black_box(worker_frame(&mut emb, m));
            worker_time += t.elapsed();
            let input = input.clone();
            let t = Instant::now();
            std::hint::black_box(emb.run_preprocessed(input, 2).unwrap());
            ort_time += t.elapsed();
        }
    }
    let passes = a.passes.max(1);
    let worker_ips = per_s(n * passes, worker_time);
    let ort_ips = per_s(n * passes, ort_time);
    let us = |d: Duration| d.as_secs_f64() * 1e6 / n as f64;
    let steps_json = serde_json::json!({
        "message_decode": us(steps.message_decode),
        "jpeg_decode": us(steps.jpeg_decode),
        "crop": us(steps.crop),
        "flip": us(steps.flip),
        "resize_2_copies": us(steps.resize),
        "normalise_2_copies": us(steps.normalise),
        "preprocess_2_copies": us(steps.preprocess_total),
        "network_2_copies": us(steps.network),
        "post": us(steps.post),
        "features_encode": us(steps.features_encode),
    });
    let report = serde_json::json!({
        "model": spec.id,
        "feature_space": emb.feature_space(),
        "input_size": spec.input_size,
        "threads": 1,
        "frames": n,
        "frames_with_roi": cropped,
        "passes": passes,
        "worker_images_per_s": worker_ips,
        "ort_rust_images_per_s": ort_ips,
        "ratio_worker_to_ort_rust": worker_ips / ort_ips,
        "steps_us_per_frame": steps_json,
        "tensors": a.tensors,
        "build": if cfg!(debug_assertions) { "debug" } else { "release" },
    });
    if a.json {
        println!("{report}");
    } else {
        println!("{}", serde_json::to_string_pretty(&report).unwrap());
    }
}
