#!/usr/bin/env bash
# The test command: sets up what the tests need (tools/setup.sh: .venv, ONNX Runtime, the model),
# checks formatting and lints, runs every test, then runs the demo once and checks its outcome.
# Exactly what CI runs (.ci/run calls this script).
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n== %s\n' "$*"; }

step "disk"
df -h . || true

step "setup (offline, idempotent)"
tools/setup.sh

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings

step "cargo build (the binaries the multi-process tests start)"
# `cargo test` builds a package's binaries only for that package's own integration tests; the
# tests crate starts `urs` as separate OS processes, so build every binary first.
cargo build --workspace --bins --locked
# The binary just built (`cargo run -p urs` would resolve features for one package and rebuild).
target_dir=$(cargo metadata --format-version 1 --no-deps --locked | python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')
urs="$target_dir/debug/urs"

step "layering (cargo metadata: pure cores link no transport, node shells never each other)"
cargo test -p urs-tests --test layering --locked

step "cargo test"
# A missing model fails the inference tests instead of skipping them, missing network
# namespaces (not root) fail the multi-host tests, and a missing fake GigE camera the camera tests.
URS_REQUIRE_MODEL=1 URS_REQUIRE_NETNS=1 URS_REQUIRE_GIGE=1 cargo test --workspace --locked

step "verify the committed recordings (features within 1e-4, decisions and arm commands bit for bit)"
"$urs" verify recordings/*.mcap

step "demo on the bundled sample"
out=$(mktemp -d)
"$urs" demo --json --recording "$out/demo.mcap" > "$out/demo.json"
.venv/bin/python - "$out/demo.json" <<'PY'
import json, sys
from mcap.reader import make_reader
d = json.load(open(sys.argv[1]))
with open(d["recording"], "rb") as f:
    n = sum(1 for _ in make_reader(f).iter_messages())
print(f"demo: {d['objects']} objects, {d['views']} views, {d['bins']} bins, NMI {d['nmi']:.3f}, "
      f"purity {d['purity']:.3f}, {d['picks_executed']} picks, {n} messages in {d['recording']}, {d['wall_ms']} ms")
ok = d["objects"] == 28 and d["bins"] == 7 and d["picks_executed"] == 28 and d["nmi"] >= 0.85 and n == d["recorded_messages"]
sys.exit(0 if ok else 1)
PY
rm -rf "$out"
echo "all checks passed"
