#!/usr/bin/env python3
"""ONNX Runtime alone on each model variant, one thread, same run: what a network pass costs.

    .venv/bin/python tools/bench_models.py [--models efficientnet_lite0,...] [--rounds 5]
        [--iters 20] [--json]

For each model in models/ (its manifest <id>.json; a missing one is skipped with a message), times
``session.run`` on one intra-op thread, sequential, on a fixed pseudo-random input of the model's
size (a convolution's cost does not depend on the pixel values): batch 1 (one pass), batch 2 (the
image and its mirror, as the worker runs a view with flip averaging) and batch 8, per image. For
the first model it also times the graph optimisation levels (disabled, basic, extended, all: the
worker's and Python's default is all). The rounds interleave the models, so load from elsewhere
falls on all of them; each figure is the median over rounds of the median over iterations.

Quality of the same variants: ``urs eval`` (docs/speed.md lists the commands).
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import onnxruntime as ort

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_MODELS = ("efficientnet_lite0,efficientnet_lite0_int8,efficientnet_lite2,"
                  "efficientnet_lite2_int8,efficientnet_lite2_300,efficientnet_lite2_300_int8")
LEVELS = {
    "disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


def session(path, level):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = level
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def per_image_ms(sess, spec, batch, iters):
    size = spec["input_size"]
    x = np.random.default_rng(7).standard_normal((batch, 3, size, size)).astype(np.float32)
    feed = {spec["input_name"]: x}
    out = [spec["output_name"]]
    sess.run(out, feed)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        sess.run(out, feed)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1000.0 / batch


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=DEFAULT_MODELS)
    ap.add_argument("--model-dir", default=os.path.join(ROOT, "models"))
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    models = []
    for mid in a.models.split(","):
        manifest = os.path.join(a.model_dir, mid + ".json")
        if not os.path.exists(manifest):
            print(f"bench_models: {manifest} is absent, skipped (tools/setup.sh makes it)",
                  file=sys.stderr)
            continue
        spec = json.load(open(manifest))
        models.append((mid, spec, os.path.join(a.model_dir, spec["onnx"])))
    if not models:
        sys.exit("bench_models: no model to time")

    cases = [(mid, spec, path, "all", b) for mid, spec, path in models for b in (1, 2, 8)]
    first_id, first_spec, first_path = models[0]
    cases += [(first_id, first_spec, first_path, lvl, 1) for lvl in LEVELS if lvl != "all"]
    sessions = {}
    results = {i: [] for i in range(len(cases))}
    for _ in range(a.rounds):
        for i, (mid, spec, path, lvl, batch) in enumerate(cases):
            key = (mid, lvl)
            if key not in sessions:
                sessions[key] = session(path, LEVELS[lvl])
            results[i].append(per_image_ms(sessions[key], spec, batch, a.iters))

    rows = []
    for i, (mid, spec, _, lvl, batch) in enumerate(cases):
        rows.append({"model": mid, "input_size": spec["input_size"], "optimisation": lvl,
                     "batch": batch, "ms_per_image": round(statistics.median(results[i]), 3),
                     "rounds_ms": [round(r, 3) for r in results[i]]})
    report = {"onnxruntime": ort.__version__, "threads": 1, "rows": rows}
    if a.json:
        print(json.dumps(report, indent=2))
        return
    print(f"ONNX Runtime {ort.__version__}, 1 thread, ms per image (median of {a.rounds} rounds)")
    print(f"{'model':32} {'input':>5} {'level':>9} {'batch':>5} {'ms':>8}")
    for r in rows:
        print(f"{r['model']:32} {r['input_size']:>5} {r['optimisation']:>9} {r['batch']:>5} "
              f"{r['ms_per_image']:>8.2f}")


if __name__ == "__main__":
    main()
