//! `--device cuda` without a GPU: the embedder refuses to load with a message that says what is
//! missing and how to install it, and never falls back to the CPU.
//!
//! The CPU half needs the model and the CPU ONNX Runtime of `tools/setup.sh` (skipped without
//! them unless `URS_REQUIRE_MODEL=1`). This machine has no GPU: the CUDA path itself was built
//! but not run.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::path::{Path, PathBuf};

use urs_embed::{
    find_onnxruntime_gpu, onnxruntime_in_venv, Device, EmbedConfig, EmbedError, Embedder,
};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

#[test]
fn device_names_round_trip() {
    for d in Device::ALL {
        assert_eq!(d.as_str().parse::<Device>().unwrap(), d);
        assert_eq!(serde_json::to_string(&d).unwrap(), format!("\"{d}\""));
    }
    assert!("gpu".parse::<Device>().is_err());
    // Configurations written before the field existed read as the CPU.
    let old: EmbedConfig = serde_json::from_str(r#"{"model":"m","threads":2}"#).unwrap();
    assert_eq!(old.device, Device::Cpu);
}

#[test]
fn no_gpu_runtime_is_a_clear_error() {
    // The tests run in embed/, where no .venv-gpu is; an explicit path or ORT_DYLIB_PATH wins.
    if std::env::var_os("ORT_DYLIB_PATH").is_some() {
        return;
    }
    let err = find_onnxruntime_gpu(None).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(
            err,
            EmbedError::DeviceUnavailable {
                device: Device::Cuda,
                ..
            }
        ),
        "{msg}"
    );
    assert!(msg.contains("URS_GPU=1 tools/setup.sh"), "{msg}");
}

#[test]
fn cuda_on_the_cpu_runtime_fails_at_load() {
    let root = repo();
    let lib = onnxruntime_in_venv(&root.join(".venv"));
    let models = root.join("models");
    let have_model = models.join("efficientnet_lite0.json").exists();
    let (Some(lib), true) = (lib, have_model) else {
        assert!(
            std::env::var_os("URS_REQUIRE_MODEL").is_none(),
            "URS_REQUIRE_MODEL=1 but no model or ONNX Runtime (run tools/setup.sh)"
        );
        eprintln!("skipped: no model or ONNX Runtime (run tools/setup.sh)");
        return;
    };
    let config = EmbedConfig {
        model: "efficientnet_lite0".into(),
        device: Device::Cuda,
        ..EmbedConfig::default()
    };
    let err = Embedder::from_config(&config, &models, Some(&lib)).unwrap_err();
    let msg = err.to_string();
    // The CPU wheel has no CUDA provider; a GPU wheel on a GPU-less host fails to start it.
    assert!(
        matches!(
            err,
            EmbedError::DeviceUnavailable { .. } | EmbedError::DeviceFailed { .. }
        ),
        "{msg}"
    );
    assert!(msg.starts_with("device cuda: "), "{msg}");
    // The same configuration on the CPU loads.
    let cpu = EmbedConfig {
        device: Device::Cpu,
        ..config
    };
    Embedder::from_config(&cpu, &models, Some(&lib)).unwrap();
}
