#!/usr/bin/env python3
"""Clustering speed: urs-cluster (Rust) against scikit-learn, same data, same machine, same run.

    .venv/bin/python tools/bench_cluster.py [--features FILE.f32]

Times single-view Ward on 28 x 1280 features, one MVEC (N = 1000 single-view Ward partitions,
co-association, average linkage on 1 - CA) over 28 objects x 4 views, k = 7, and a 1000-problem
single-view study (one random view per object, Ward, NMI and purity against the labels), first
with scikit-learn, then with `cargo bench -p urs-cluster` and `cargo bench -p urs-eval --bench
study` (release builds, all cores) on the very same numbers, and prints the ratios. Without --features it draws clustered random data (seeded). Needs scikit-learn (installed
into .venv on first use).
"""
import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

OBJECTS, VIEWS, DIM, K, N = 28, 4, 1280, 7, 1000


def median_ms(f, runs):
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2] * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--features", help="raw f32 file, objects x views x dim")
    ap.add_argument("--labels", help="comma-separated class of each object (default: i %% 7, or i // 4 with --features)")
    args = ap.parse_args()
    try:
        from sklearn.cluster import AgglomerativeClustering
    except ImportError:
        subprocess.check_call([sys.executable, "-m", "pip", "install", "--quiet", "scikit-learn==1.9.1"])
        from sklearn.cluster import AgglomerativeClustering
    import sklearn

    if args.features:
        x = np.fromfile(args.features, dtype="<f4").reshape(OBJECTS, VIEWS, DIM)
        path = args.features
    else:
        rng = np.random.default_rng(42)
        centers = rng.uniform(-2, 2, size=(K, DIM)).astype(np.float32)
        x = np.stack([centers[i % K] + rng.uniform(-1, 1, size=(VIEWS, DIM)) for i in range(OBJECTS)]).astype("<f4")
        fd, path = tempfile.mkstemp(suffix=".f32")
        os.close(fd)
        x.tofile(path)

    single = x[:, 0, :]
    ward_py = median_ms(lambda: AgglomerativeClustering(n_clusters=K).fit_predict(single), 200)

    def mvec():
        rng = np.random.default_rng(0)
        ca = np.zeros((OBJECTS, OBJECTS))
        for _ in range(N):
            views = rng.integers(0, VIEWS, size=OBJECTS)
            labels = AgglomerativeClustering(n_clusters=K).fit_predict(x[np.arange(OBJECTS), views])
            ca += labels[:, None] == labels[None, :]
        ca /= N
        return AgglomerativeClustering(n_clusters=K, metric="precomputed", linkage="average").fit_predict(1 - ca)

    mvec_py = median_ms(mvec, 5)

    from sklearn.metrics import normalized_mutual_info_score
    from sklearn.metrics.cluster import contingency_matrix

    truth = np.arange(OBJECTS) % K if not args.features else np.arange(OBJECTS) // VIEWS
    if args.labels:
        truth = np.array([int(v) for v in args.labels.split(",")])

    def study():
        rng = np.random.default_rng(0)
        nmis, purities = [], []
        for _ in range(1000):
            views = rng.integers(0, VIEWS, size=OBJECTS)
            labels = AgglomerativeClustering(n_clusters=K).fit_predict(x[np.arange(OBJECTS), views])
            nmis.append(normalized_mutual_info_score(truth, labels))
            c = contingency_matrix(truth, labels)
            purities.append(c.max(axis=0).sum() / c.sum())
        return np.mean(nmis), np.mean(purities)

    study_py = median_ms(study, 3)

    env = dict(os.environ, URS_BENCH_FEATURES=path, URS_BENCH_LABELS=",".join(str(int(t)) for t in truth))
    out = subprocess.run(
        ["cargo", "bench", "--quiet", "-p", "urs-cluster"], env=env, capture_output=True, text=True, check=True
    ).stdout
    out += subprocess.run(
        ["cargo", "bench", "--quiet", "-p", "urs-eval", "--bench", "study"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    study_rs = float(re.search(r"study .*median ([0-9.]+) ms", out).group(1))
    ward_rs = float(re.search(r"ward .*median ([0-9.]+) ms", out).group(1))
    mvec_rs = float(re.search(r"mvec .*median ([0-9.]+) ms", out).group(1))
    print(f"scikit-learn {sklearn.__version__}, numpy {np.__version__}, {os.cpu_count()} CPUs")
    print(f"{'':28} {'scikit-learn':>14} {'urs-cluster':>12} {'speed-up':>9}")
    print(f"{'Ward, 28 x 1280, k=7':28} {ward_py:11.3f} ms {ward_rs:9.3f} ms {ward_py / ward_rs:8.1f}x")
    print(f"{'MVEC N=1000, 28 x 4 views':28} {mvec_py:11.1f} ms {mvec_rs:9.1f} ms {mvec_py / mvec_rs:8.1f}x")
    print(f"{'1000-problem single view':28} {study_py:11.1f} ms {study_rs:9.1f} ms {study_py / study_rs:8.1f}x")
    if not args.features:
        os.unlink(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
