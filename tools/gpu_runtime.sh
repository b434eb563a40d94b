#!/usr/bin/env bash
# The GPU runtime of `urs node inference-worker --device cuda`; run by `URS_GPU=1 tools/setup.sh`
# (never otherwise). Installs, with `pip install --target .venv-gpu` (apart from .venv, because
# the onnxruntime and onnxruntime-gpu wheels are the same Python package):
#   - the onnxruntime-gpu wheel (ONNX Runtime with its CUDA execution provider), and
#   - NVIDIA's CUDA and cuDNN wheels it needs (its `cuda` and `cudnn` extras), from PyPI;
# then writes .venv-gpu/env.sh, which puts their libraries on LD_LIBRARY_PATH:
#     . .venv-gpu/env.sh && urs node inference-worker --device cuda
# The worker finds .venv-gpu/onnxruntime/capi/libonnxruntime.so itself (or --ort-lib /
# ORT_DYLIB_PATH). Idempotent: a stamp of the version installed skips a second run.
# Built for issue 17 but not run on a GPU machine (none was lent to the session that wrote it).
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION="${URS_ORT_GPU_VERSION:-1.31.1}"
DIR=.venv-gpu
STAMP="$DIR/.urs-onnxruntime-gpu"
if [ "$(cat "$STAMP" 2>/dev/null)" = "$VERSION" ]; then
  echo "gpu runtime: onnxruntime-gpu $VERSION in place ($DIR)"
  exit 0
fi
[ -x .venv/bin/python ] || { echo "gpu runtime: run tools/setup.sh first (.venv)" >&2; exit 1; }
mkdir -p "$DIR"
echo "*" > "$DIR/.gitignore"  # like a venv's own: never committed
.venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade --target "$DIR" \
  "onnxruntime-gpu[cuda,cudnn]==$VERSION"
lib=$(ls "$DIR"/onnxruntime/capi/libonnxruntime.so* 2>/dev/null | sort | tail -n 1)
[ -n "$lib" ] || { echo "gpu runtime: onnxruntime-gpu installed no libonnxruntime.so" >&2; exit 1; }
{
  echo "# Sourced before a --device cuda worker: NVIDIA's CUDA/cuDNN wheels' libraries (tools/gpu_runtime.sh)."
  printf 'export LD_LIBRARY_PATH="'
  for d in "$PWD/$DIR"/nvidia/*/lib; do [ -d "$d" ] && printf '%s:' "$d"; done
  printf '${LD_LIBRARY_PATH:-}"\n'
} > "$DIR/env.sh"
echo "$VERSION" > "$STAMP"
echo "gpu runtime: $lib; source $DIR/env.sh before a --device cuda worker"
