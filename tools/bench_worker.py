#!/usr/bin/env python3
"""The inference worker's images/s per core beside ONNX Runtime alone, same model, same run.

    .venv/bin/python tools/bench_worker.py [--model efficientnet_lite2_300] [--rounds 3]
        [--passes 2] [--cpu N] [--json]

Each round runs, one after the other:
  1. `cargo bench -p urs-embed --bench worker_overhead` (release): every view of the bundled
     sample as the Frame message camera-edge sends (JPEG and the located object's region), through
     the worker's per-frame path on one thread with one ONNX Runtime intra-op thread: decode the
     message, decode the JPEG, crop, mirror, resize and normalise both copies, the network on the
     pair, average, power and L2 normalisation, encode the Features message. It also times ONNX
     Runtime alone from Rust and every step on its own, and writes the input tensors it made.
  2. Python `onnxruntime` (this interpreter's, the library the worker loads from .venv) on those
     same tensors, one frame (the mirror image and the image) per run, intra_op_num_threads=1,
     inter_op_num_threads=1, sequential, the default graph optimisation (ORT_ENABLE_ALL, as the
     worker's session).

Prints the worker's and ORT alone's images/s (the median of the rounds) and the ratio. An image is
one view; with the default recipe (flip) each image is two network passes on both sides. With one
thread, images/s is images/s per core. `--cpu N` pins both to core N.

Every timing is one run on whatever else the machine is doing: compare the columns of one run.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import onnxruntime as ort

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def bench_binary():
    """Builds the Rust bench (release) and returns its executable."""
    out = subprocess.run(
        ["cargo", "bench", "-p", "urs-embed", "--bench", "worker_overhead", "--no-run",
         "--message-format=json"],
        cwd=ROOT, capture_output=True, text=True,
    )
    if out.returncode != 0:
        sys.exit(f"building the bench failed:\n{out.stderr[-4000:]}")
    for line in out.stdout.splitlines():
        try:
            msg = json.loads(line)
        except json.JSONDecodeError:
            continue
        if (msg.get("reason") == "compiler-artifact"
                and msg.get("target", {}).get("name") == "worker_overhead"
                and msg.get("executable")):
            return msg["executable"]
    sys.exit("cargo did not name the bench's executable")


def python_ort(session, input_name, tensors, passes):
    """Images/s of ONNX Runtime alone over every frame's pair of copies, `passes` times."""
    frames = tensors.shape[0]
    # One untimed run, as the Rust side has run the network before it times it.
    session.run(None, {input_name: tensors[0]})
    t = time.perf_counter()
    for _ in range(passes):
        for i in range(frames):
            session.run(None, {input_name: tensors[i]})
    return frames * passes / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="efficientnet_lite2_300")
    ap.add_argument("--model-dir", default=os.path.join(ROOT, "models"))
    ap.add_argument("--sample", default=os.path.join(ROOT, "samples", "tools-blc2"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--passes", type=int, default=2, help="passes over the sample per round and side")
    ap.add_argument("--cpu", type=int, help="pin both sides to this core")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})  # children inherit it

    exe = bench_binary()
    spec = json.load(open(os.path.join(a.model_dir, f"{a.model}.json")))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    session = ort.InferenceSession(
        os.path.join(a.model_dir, spec["onnx"]), sess_options=opts, providers=["CPUExecutionProvider"]
    )
    rounds = []
    with tempfile.TemporaryDirectory() as tmp:
        npy = os.path.join(tmp, "tensors.npy")
        lib = os.path.join(os.path.dirname(ort.__file__), "capi")
        ort_lib = next(
            (os.path.join(lib, f) for f in sorted(os.listdir(lib)) if f.startswith("libonnxruntime.so")),
            None,
        )
        cmd = [exe, "--model", a.model, "--model-dir", a.model_dir, "--sample", a.sample,
               "--passes", str(a.passes), "--tensors", npy, "--json"]
        if ort_lib:
            cmd += ["--ort-lib", ort_lib]
        tensors = None
        for r in range(a.rounds):
            out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if out.returncode != 0:
                sys.exit(f"the Rust bench failed:\n{out.stderr[-4000:]}")
            rust = json.loads(out.stdout.strip().splitlines()[-1])
            if tensors is None:
                tensors = np.load(npy)
            py = python_ort(session, spec["input_name"], tensors, a.passes)
            rounds.append({"rust": rust, "python_ort_images_per_s": py})
            if not a.json:
                print(
                    f"round {r + 1}: worker {rust['worker_images_per_s']:.2f} images/s, "
                    f"ORT alone (Python) {py:.2f}, ORT alone (Rust) {rust['ort_rust_images_per_s']:.2f}",
                    flush=True,
                )
    worker = statistics.median(x["rust"]["worker_images_per_s"] for x in rounds)
    ort_py = statistics.median(x["python_ort_images_per_s"] for x in rounds)
    ort_rs = statistics.median(x["rust"]["ort_rust_images_per_s"] for x in rounds)
    steps = {
        k: statistics.median(x["rust"]["steps_us_per_frame"][k] for x in rounds)
        for k in rounds[0]["rust"]["steps_us_per_frame"]
    }
    last = rounds[-1]["rust"]
    summary = {
        "model": last["model"],
        "feature_space": last["feature_space"],
        "input_size": last["input_size"],
        "frames": last["frames"],
        "frames_with_roi": last["frames_with_roi"],
        "threads": 1,
        "rounds": a.rounds,
        "passes": a.passes,
        "onnxruntime": ort.__version__,
        "worker_images_per_s": worker,
        "python_ort_images_per_s": ort_py,
        "rust_ort_images_per_s": ort_rs,
        "ratio_worker_to_python_ort": worker / ort_py,
        # Each round's own ratio (both sides under the same load), their median.
        "ratio_median_of_rounds": statistics.median(
            x["rust"]["worker_images_per_s"] / x["python_ort_images_per_s"] for x in rounds
        ),
        "overhead_pct": (1 - worker / ort_py) * 100,
        "steps_us_per_frame": steps,
        "per_round": [
            {"worker": x["rust"]["worker_images_per_s"], "python_ort": x["python_ort_images_per_s"],
             "rust_ort": x["rust"]["ort_rust_images_per_s"]}
            for x in rounds
        ],
    }
    if a.json:
        print(json.dumps(summary))
        return
    print(
        f"\n{summary['feature_space']} ({summary['input_size']}x{summary['input_size']}), "
        f"{summary['frames']} views ({summary['frames_with_roi']} with a region), one thread, "
        f"median of {a.rounds} rounds x {a.passes} passes, onnxruntime {ort.__version__}:"
    )
    print(f"  worker (Rust, whole per-frame path)   {worker:8.2f} images/s per core")
    print(f"  ONNX Runtime alone (Python)           {ort_py:8.2f} images/s per core")
    print(f"  ONNX Runtime alone (Rust, same tensors){ort_rs:7.2f} images/s per core")
    print(f"  worker / ORT alone (Python)           {worker / ort_py:8.3f}  ({summary['overhead_pct']:+.1f} % overhead)")
    print(f"  the same, median of each round's ratio {summary['ratio_median_of_rounds']:7.3f}")
    print("  per frame, microseconds (each step on its own):")
    for k, v in steps.items():
        print(f"    {k:<22} {v:10.0f}")


if __name__ == "__main__":
    main()
