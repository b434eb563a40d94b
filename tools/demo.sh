#!/usr/bin/env bash
# The main job: the whole sorting cell in one process on the bundled sample (28 objects x 4 views).
# Needs only a Rust toolchain and python3 (no root, no system library): sets up the model on first
# use (tools/setup.sh, offline and idempotent), builds `urs` with its default features (no camera
# driver that needs a system library), then runs `urs demo`, which also draws a contact sheet of
# the result next to its recording (out/demo.png).
# Extra arguments go to `urs demo` (e.g. --json, --views 1, --workers 3).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh >&2
t0=$SECONDS
echo "demo: cargo build -p urs (a first build compiles every dependency: minutes)" >&2
cargo build --locked -p urs --bin urs
echo "demo: build took $((SECONDS - t0)) s" >&2
exec cargo run --quiet --locked -p urs --bin urs -- demo "$@"
