#!/usr/bin/env bash
# The test command: sets up what the tests need (tools/setup.sh: .venv, ONNX Runtime, the model),
# checks formatting and lints, runs every test with every camera driver built in (GigE Vision
# against Aravis's fake camera, V4L2), then proves the newcomer's path: the demo built with default
# features links no libaravis and runs to its decision as an unprivileged user in a clean
# environment, with its contact sheet. Exactly what CI runs (.ci/run calls this script).
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n== %s\n' "$*"; }

# Every camera driver, for every cargo command below but the newcomer's build (default features).
DRIVERS="urs/gige,urs/v4l2,urs-camera/gige,urs-camera/v4l2,urs-camera-edge/gige,urs-camera-edge/v4l2"

# No incremental caches: CI builds once from a fresh clone, and the caches more than double the
# target directory (a CI run once ran out of disk at the layering step).
export CARGO_INCREMENTAL=0

step "disk"
df -h . || true

step "setup (offline, idempotent; with libaravis and the fake GigE camera)"
tools/setup.sh --gige

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy -D warnings (every driver; then the camera crate without them)"
cargo clippy --workspace --all-targets --locked --features "$DRIVERS" -- -D warnings
cargo clippy -p urs-camera --all-targets --locked -- -D warnings

step "cargo build (the binaries the multi-process tests start)"
# `cargo test` builds a package's binaries only for that package's own integration tests; the
# tests crate starts `urs` as separate OS processes, so build every binary first.
cargo build --workspace --bins --locked --features "$DRIVERS"
# The binary just built (`cargo run -p urs` would resolve features for one package and rebuild).
target_dir=$(cargo metadata --format-version 1 --no-deps --locked | python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')
urs="$target_dir/debug/urs"

step "layering (cargo metadata: pure cores link no transport, node shells never each other)"
# The same packages and features as the build above, so it reuses its artifacts (`-p urs-tests`
# alone resolves other features and rebuilds zenoh and the rest a second time).
cargo test --workspace --test layering --locked --features "$DRIVERS"

step "cargo test"
# A missing model fails the inference tests instead of skipping them, missing network
# namespaces (not root) fail the multi-host tests, and a missing fake GigE camera the camera tests.
URS_REQUIRE_MODEL=1 URS_REQUIRE_NETNS=1 URS_REQUIRE_GIGE=1 cargo test --workspace --locked --features "$DRIVERS"
# The camera crate's tests of a build without drivers (the missing-driver messages).
cargo test -p urs-camera --lib --locked

step "verify the committed recordings (features within 1e-4, decisions and arm commands bit for bit)"
"$urs" verify recordings/*.mcap

step "the newcomer's demo: default features, no libaravis, an unprivileged user, a clean environment"
# The binary with every driver links libaravis (so the check below can see a link).
ldd "$urs" | grep -q libaravis || { echo "the full build of $urs does not link libaravis?" >&2; exit 1; }
# Default features: only the three crates with driver features rebuild, not the workspace
# (cli/Cargo.toml gives the default build the features the drivers' libraries turn on in shared
# crates); anything else that rebuilds is named, as it costs CI minutes.
cargo build --workspace --bins --locked 2>&1 | tee "$target_dir/newcomer-build.log"
rebuilt=$(sed -n 's/^ *Compiling \([^ ]*\) .*/\1/p' "$target_dir/newcomer-build.log" \
  | grep -vxE 'urs|urs-camera|urs-camera-edge' || true)
if [ -n "$rebuilt" ]; then
  echo "warning: the default-features build rebuilt more than the driver crates:" $rebuilt >&2
fi
out=$(mktemp -d)
chmod 755 "$out"
cp "$urs" "$out/urs"
if ldd "$out/urs" | grep -i aravis; then
  echo "the default-features urs links libaravis" >&2
  exit 1
fi
# What the demo reads, copied where any user can read it (the clone may sit under a private home).
mkdir -p "$out/models" "$out/ort" "$out/samples" "$out/run"
cp models/*.json models/*.onnx "$out/models/"
cp .venv/lib/python*/site-packages/onnxruntime/capi/libonnxruntime.so* "$out/ort/"
cp -r samples/tools-blc2 "$out/samples/"
chmod -R a+rX "$out"
as_user=()
if [ "$(id -u)" = 0 ]; then
  as_user=(setpriv --reuid=65534 --regid=65534 --clear-groups)
  chown 65534:65534 "$out/run"
fi
# No LD_LIBRARY_PATH, no ORT_DYLIB_PATH, no URS_* variables: only what the flags say.
clean_env=(env -i PATH=/usr/local/bin:/usr/bin:/bin HOME="$out/run" LANG=C.UTF-8)
ort_lib=$(ls "$out"/ort/libonnxruntime.so* | sort | tail -n 1)
# A camera whose driver is not built in fails at start, naming the feature to enable.
set +e
(cd "$out/run" && "${as_user[@]}" "${clean_env[@]}" timeout 60 "$out/urs" node camera-edge \
  --plan overhead --camera Aravis-Fake-GV01 --connect tcp/127.0.0.1:9 > camera-edge.out 2> camera-edge.err)
rc=$?
set -e
if [ "$rc" = 0 ] || ! grep -q -- '--features gige' "$out/run/camera-edge.err"; then
  echo "camera-edge with a GigE camera and no gige driver: exit $rc, expected a message naming --features gige:" >&2
  cat "$out/run/camera-edge.err" >&2
  exit 1
fi
grep -m1 -o 'needs the GigE Vision.*--features gige`' "$out/run/camera-edge.err"
(cd "$out/run" && "${as_user[@]}" "${clean_env[@]}" "$out/urs" demo --json \
  --sample "$out/samples/tools-blc2" --model-dir "$out/models" --ort-lib "$ort_lib" \
  --recording "$out/run/out/demo.mcap" > "$out/demo.json")
.venv/bin/python - "$out/demo.json" <<'PY'
import json, struct, sys
from mcap.reader import make_reader
d = json.load(open(sys.argv[1]))
with open(d["recording"], "rb") as f:
    n = sum(1 for _ in make_reader(f).iter_messages())
print(f"demo: {d['objects']} objects, {d['views']} views, {d['bins']} bins, NMI {d['nmi']:.3f}, "
      f"purity {d['purity']:.3f}, {d['picks_executed']} picks, {n} messages in {d['recording']}, {d['wall_ms']} ms")
ok = d["objects"] == 28 and d["bins"] == 7 and d["picks_executed"] == 28 and d["nmi"] >= 0.85 and n == d["recorded_messages"]
# The contact sheet (cli/src/contact_sheet.rs): height = HEADER_H 40 + rows x ROW_H 158 + PAD 6.
sheet = d.get("contact_sheet")
with open(sheet, "rb") as f:
    head = f.read(24)
assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{sheet} is not a PNG"
w, h = struct.unpack(">II", head[16:24])
rows, rest = divmod(h - 40 - 6, 158)
print(f"contact sheet: {sheet}, {w}x{h} px, {rows} rows")
ok = ok and rest == 0 and rows == 7
sys.exit(0 if ok else 1)
PY
rm -rf "$out"
step "disk after the run"
df -h . || true
du -sh "$target_dir" 2>/dev/null || true
echo "all checks passed"
