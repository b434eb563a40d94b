#!/usr/bin/env python3
"""Clustering cost as it grows: urs-cluster (Rust) beside scikit-learn, same numbers, same run.

    .venv/bin/python tools/bench_scale.py ward   [--n 7200 --dim 1280 --k 100] [--features F.f32] [--exact]
    .venv/bin/python tools/bench_scale.py growth [--sizes 28,100,300,1000] [--py-partitions 1000]

`ward`: one Ward clustering of N vectors (default 7200 x 1280 into 100 clusters, a COIL-20-like
100-object x 72-view set; clustered random data, seeded, unless --features gives raw f32 rows):
scikit-learn's AgglomerativeClustering against `cargo bench -p urs-cluster --bench scale -- ward`
(urs_cluster::agglomerative_blocked; --exact also times the exact per-pair agglomerative). Prints
both times, the speed-up, and the adjusted Rand index between the two labelings (1.0: same
partition).

`growth`: one MVEC decision (N = 1000 single-view Ward partitions, co-association, Ward
consensus) for each size's objects x 4 views x 1280, k = objects / 4: the time and peak memory of
urs_cluster::mvec (`--bench scale -- mvec`, its own process, VmHWM) beside scikit-learn doing the
same ensemble (AgglomerativeClustering per partition, as tools/bench_cluster.py does), each in its
own process (ru_maxrss; the Python figure includes the interpreter, numpy and scikit-learn).
scikit-learn's figure above 100 objects is timed over --py-partitions partitions and scaled to
1000 when fewer (marked "~"; its consensus and the ARI column then are not computed).

Every timing is one run on whatever else the machine is doing: compare the two columns of one
row, not rows of different runs.
"""
import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VIEWS, DIM, N = 4, 1280, 1000


def clustered(rng, n, dim, k):
    centers = rng.uniform(-2, 2, size=(k, dim)).astype(np.float32)
    return (centers[np.arange(n) % k] + rng.uniform(-1, 1, size=(n, dim))).astype("<f4")


def rust(*args):
    out = subprocess.run(
        ["cargo", "bench", "--quiet", "-p", "urs-cluster", "--bench", "scale", "--", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    m = re.search(r"RESULT (\S+) ms=([0-9.]+) peak_kib=([0-9]+) labels=(\S*)", out)
    return float(m.group(2)), int(m.group(3)), [int(v) for v in m.group(4).split(",")]


def python_child(spec):
    """Runs one scikit-learn job in a fresh interpreter; returns (ms, peak KiB, labels)."""
    out = subprocess.run(
        [sys.executable, __file__, "_child", json.dumps(spec)], capture_output=True, text=True, check=True
    ).stdout
    r = json.loads(out.strip().splitlines()[-1])
    return r["ms"], r["peak_kib"], r["labels"]


def child(spec):
    from sklearn.cluster import AgglomerativeClustering

    if spec["mode"] == "ward":
        x = np.fromfile(spec["path"], dtype="<f4").reshape(spec["n"], spec["dim"])
        t = time.perf_counter()
        labels = AgglomerativeClustering(n_clusters=spec["k"]).fit_predict(x)
        ms = (time.perf_counter() - t) * 1e3
    else:
        objects, k, parts = spec["objects"], spec["k"], spec["partitions"]
        x = np.fromfile(spec["path"], dtype="<f4").reshape(objects, VIEWS, spec["dim"])
        t = time.perf_counter()
        rng = np.random.default_rng(0)
        together = np.zeros((objects, objects))
        for _ in range(parts):
            views = rng.integers(0, VIEWS, size=objects)
            lab = AgglomerativeClustering(n_clusters=k).fit_predict(x[np.arange(objects), views])
            together += lab[:, None] == lab[None, :]
        labels = [0] * objects
        if parts == N:
            # The consensus: Ward on the rows of 1 - CA as if Euclidean is not what urs does
            # (Ward on precomputed 1 - CA), so scipy's ward on the condensed matrix it is.
            from scipy.cluster.hierarchy import fcluster, ward
            from scipy.spatial.distance import squareform

            d = 1 - together / parts
            np.fill_diagonal(d, 0)
            labels = (fcluster(ward(squareform(d, checks=False)), k, criterion="maxclust") - 1).tolist()
        ms = (time.perf_counter() - t) * 1e3 * N / parts
    labels = [int(v) for v in labels]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"ms": ms, "peak_kib": peak, "labels": labels}))


def ari(a, b):
    from sklearn.metrics import adjusted_rand_score

    return adjusted_rand_score(a, b)


def main() -> int:
    if len(sys.argv) > 2 and sys.argv[1] == "_child":
        child(json.loads(sys.argv[2]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=["ward", "growth"])
    ap.add_argument("--n", type=int, default=7200)
    ap.add_argument("--dim", type=int, default=DIM)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--features")
    ap.add_argument("--exact", action="store_true")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--sizes", default="28,100,300,1000")
    ap.add_argument("--py-partitions", type=int, default=N)
    args = ap.parse_args()
    import sklearn

    subprocess.run(
        ["cargo", "bench", "--quiet", "--no-run", "-p", "urs-cluster", "--bench", "scale"], cwd=ROOT, check=True
    )
    print(f"scikit-learn {sklearn.__version__}, numpy {np.__version__}, {os.cpu_count()} CPUs")
    tmp = tempfile.mkdtemp()
    if args.mode == "ward":
        path = args.features
        if not path:
            path = os.path.join(tmp, "ward.f32")
            clustered(np.random.default_rng(42), args.n, args.dim, args.k).tofile(path)
        spec = {"mode": "ward", "path": path, "n": args.n, "dim": args.dim, "k": args.k}
        for _ in range(args.repeat):
            py_ms, py_kib, py_labels = python_child(spec)
            rs_ms, rs_kib, rs_labels = rust("ward", path, args.n, args.dim, args.k)
            print(
                f"Ward {args.n} x {args.dim}, k={args.k}: scikit-learn {py_ms:9.0f} ms {py_kib / 1024:7.0f} MiB"
                f" | urs {rs_ms:8.0f} ms {rs_kib / 1024:7.0f} MiB | {py_ms / rs_ms:5.1f}x"
                f" | ARI(urs, sklearn) {ari(py_labels, rs_labels):.6f}"
            )
            if args.exact:
                ex_ms, ex_kib, ex_labels = rust("ward", path, args.n, args.dim, args.k, "exact")
                print(
                    f"  exact per-pair agglomerative: {ex_ms:9.0f} ms {ex_kib / 1024:7.0f} MiB,"
                    f" ARI(blocked, exact) {ari(ex_labels, rs_labels):.6f}"
                )
    else:
        print(f"{'objects x views':>16} {'scikit-learn':>22} {'urs mvec':>22} {'speed-up':>9} {'ARI':>6}")
        for objects in [int(s) for s in args.sizes.split(",")]:
            k = max(2, objects // 4)
            path = os.path.join(tmp, f"growth{objects}.f32")
            # Object o scatters around centre o % k, its 4 views around the object.
            rng = np.random.default_rng(objects)
            obj = clustered(rng, objects, args.dim, k)
            x = obj[:, None, :] + rng.uniform(-0.5, 0.5, size=(objects, VIEWS, args.dim))
            x.astype("<f4").tofile(path)
            parts = N if objects <= 100 else min(args.py_partitions, N)
            spec = {"mode": "mvec", "path": path, "objects": objects, "dim": args.dim, "k": k, "partitions": parts}
            py_ms, py_kib, py_labels = python_child(spec)
            rs_ms, rs_kib, rs_labels = rust("mvec", path, objects, VIEWS, args.dim, k)
            mark = "~" if parts < N else " "
            score = f"{ari(py_labels, rs_labels):6.3f}" if parts == N else "   n/a"
            print(
                f"{objects:>9} x {VIEWS}    {mark}{py_ms:9.0f} ms {py_kib / 1024:6.0f} MiB"
                f"  {rs_ms:9.0f} ms {rs_kib / 1024:6.0f} MiB {py_ms / rs_ms:8.1f}x {score}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
