//! Helpers of the integration tests: where the repository, the model, the sample and the shared
//! reference data are, and a tiny `.npy` reader for the model probe.

use std::path::{Path, PathBuf};

use urs::cell::ModelOptions;

/// The repository root.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from(".."))
}

/// `../shared` beside the repository, if present (reference data; absent on a user's clone).
pub fn shared_dir() -> Option<PathBuf> {
    let dir = workspace_root().join("../shared");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "skipped: ../shared is absent (reference data is only beside the project's checkout)"
        );
        None
    }
}

/// The bundled sample session.
pub fn sample_dir() -> PathBuf {
    workspace_root().join("samples/tools-blc2")
}

/// The ONNX Runtime library installed by tools/setup.sh, if any.
pub fn ort_lib() -> Option<PathBuf> {
    urs_embed::onnxruntime_in_venv(&workspace_root().join(".venv"))
}

/// Says why a test skips, or fails it with that reason under `URS_REQUIRE_MODEL=1` (set by the
/// README's test command): what `tools/setup.sh` installs must be there in CI.
pub fn skip_unless_required(msg: &str) {
    assert!(std::env::var_os("URS_REQUIRE_MODEL").is_none(), "{msg}");
    eprintln!("skipped: {msg}");
}

/// Model options for lite0, or `None` (with a message) when tools/setup.sh has not been run.
/// With `URS_REQUIRE_MODEL=1` (set by the README's test command) a missing model fails the test
/// instead: CI must never pass by skipping inference.
pub fn model_options() -> Option<ModelOptions> {
    let dir = workspace_root().join("models");
    let have = dir.join("efficientnet_lite0.json").is_file();
    let lib = ort_lib();
    if !have || lib.is_none() {
        skip_unless_required("the model is not installed: run tools/setup.sh");
        return None;
    }
    Some(ModelOptions {
        model: "efficientnet_lite0".into(),
        model_dir: Some(dir),
        ort_lib: lib,
        threads: 1,
        extra: Vec::new(),
    })
}

/// The keys of the liveliness tokens `session` can see on `key` now (a liveliness query waiting
/// at most `timeout`), in the order the replies came; panics if the query cannot be sent.
pub async fn live_tokens(
    session: &urs_bus::zenoh::Session,
    key: &str,
    timeout: std::time::Duration,
) -> Vec<String> {
    let replies = session
        .liveliness()
        .get(key)
        .timeout(timeout)
        .await
        .unwrap_or_else(|e| panic!("a liveliness query on {key}: {e}"));
    let mut keys = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            keys.push(sample.key_expr().as_str().to_string());
        }
    }
    keys
}

pub mod attack_cell;
pub mod cpu_split;
pub mod messages;
pub mod netns;
pub mod process_cell;
pub mod tls;

/// The options of an inference-worker node on `model`, as the multi-process tests run it: one frame
/// per batch, two frames in flight.
pub fn worker_options(model: &ModelOptions, id: &str) -> Vec<String> {
    let dir = model.model_dir.clone().unwrap_or_default();
    let lib = model.ort_lib.clone().unwrap_or_default();
    [
        "--id",
        id,
        "--model-dir",
        &dir.display().to_string(),
        "--ort-lib",
        &lib.display().to_string(),
        "--batch",
        "1",
        "--capacity",
        "2",
    ]
    .map(String::from)
    .to_vec()
}

/// The `urs` binary cargo built beside this test.
pub fn urs_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test> -> target/<profile>/urs
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let bin = dir.join("urs");
    assert!(
        bin.is_file(),
        "{} not found: run the tests with `cargo test --workspace`, which builds it",
        bin.display()
    );
    bin
}

/// A float32, C-order `.npy` array: its shape and values.
pub fn read_npy_f32(path: &Path) -> anyhow::Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path)?;
    anyhow::ensure!(
        bytes.len() > 10 && &bytes[..6] == b"\x93NUMPY",
        "not a .npy file"
    );
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        _ => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
    };
    let header = std::str::from_utf8(&bytes[start..start + header_len])?;
    anyhow::ensure!(
        header.contains("'<f4'"),
        "not little-endian float32: {header}"
    );
    anyhow::ensure!(header.contains("'fortran_order': False"), "not C order");
    let shape_text = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| anyhow::anyhow!("no shape in {header}"))?;
    let shape: Vec<usize> = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let data = &bytes[start + header_len..];
    let values: Vec<f32> = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    anyhow::ensure!(
        values.len() == shape.iter().product::<usize>(),
        "data does not fill the shape"
    );
    Ok((shape, values))
}

/// A Zenoh router on a free loopback port, as the hub of a test's cell: (port, session).
pub async fn router_hub() -> (u16, urs_bus::zenoh::Session) {
    let port = urs_bus::free_loopback_port().expect("a free loopback port");
    let hub = urs_bus::open(&urs_bus::BusConfig {
        mode: Some(urs_bus::Mode::Router),
        ..urs_bus::BusConfig::loopback_hub(port)
    })
    .await
    .expect("the hub opens");
    (port, hub)
}

/// A child process, killed and reaped when dropped (a failing test leaves nothing running).
pub struct Proc {
    /// The process.
    pub child: std::process::Child,
}

impl Proc {
    /// Takes charge of a started process.
    pub fn new(child: std::process::Child) -> Self {
        Self { child }
    }

    /// Waits up to `timeout` for the process to exit on its own.
    pub fn wait_exit(&mut self, timeout: std::time::Duration) -> Option<std::process::ExitStatus> {
        let deadline = std::time::Instant::now() + timeout;
        while std::time::Instant::now() < deadline {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return Some(status);
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        None
    }

    /// Asks the process to stop (SIGINT, as Ctrl-C) and waits up to `timeout` for it.
    pub fn interrupt(&mut self, timeout: std::time::Duration) -> Option<std::process::ExitStatus> {
        let ok = std::process::Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status()
            .expect("kill runs")
            .success();
        assert!(ok, "kill -INT failed");
        self.wait_exit(timeout)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `program args` with `RUST_LOG=rust_log`, stderr to the file `log`, stdout piped.
pub fn spawn_logged(program: &Path, args: &[String], log: &Path, rust_log: &str) -> Proc {
    let file = std::fs::File::create(log)
        .unwrap_or_else(|e| panic!("cannot create {}: {e}", log.display()));
    Proc::new(
        std::process::Command::new(program)
            .args(args)
            .env("RUST_LOG", rust_log)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(file)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", program.display())),
    )
}
