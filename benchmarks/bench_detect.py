"""Scoring overhead of the suffix OOD detector per policy query (numpy side only).

For each latent width D it fits a one-task bank on synthetic Gaussian latents, then times
per query: validating + mean-pooling the K x D latent, Eq. 2 (one [D, D] mat-vec) and the
full ``Detector.update`` (score + threshold + trigger rule + history). The policy-query
side (K=8 against K=1 forward passes) is measured separately by the lead.

    .venv/bin/python benchmarks/bench_detect.py [--dims 256 512 768 1024] [--queries 2000]

BLAS runs single-threaded (OPENBLAS/MKL/OMP_NUM_THREADS=1 unless already set).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402

from corevla.config import CoReConfig  # noqa: E402
from corevla.detect import Detector, fit_bank, pool_latent  # noqa: E402


def timed(fn, inputs, reps):
    """Median and 90th percentile wall time per call, in microseconds."""
    times = np.empty(reps)
    for i in range(reps):
        x = inputs[i % len(inputs)]
        t0 = time.perf_counter()
        fn(x)
        times[i] = time.perf_counter() - t0
    return 1e6 * np.median(times), 1e6 * np.percentile(times, 90)


def bench(d: int, k: int, reps: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(d, d)) / np.sqrt(d) + 0.5 * np.eye(d)
    n_eps, length = 20, max(100, (2 * d) // 10)  # 14 fit episodes: >= 1.4 D fit queries
    eps = {"task": [rng.standard_normal((length, d)) @ mix.T for _ in range(n_eps)]}
    config = CoReConfig()
    t0 = time.perf_counter()
    bank = fit_bank(eps, "bench@0", d, config.detection_samples, config, conformal=True, progress=False)
    fit_s = time.perf_counter() - t0
    det = Detector(bank)
    scorer = det.scorers["task"]
    inputs = [(rng.standard_normal((k, d)) @ mix.T).astype(np.float32) for _ in range(64)]
    pooled = [pool_latent(x, d, k) for x in inputs]
    pool_us = timed(lambda x: pool_latent(x, d, k), inputs, reps)
    eq2_us = timed(scorer.score, pooled, reps)
    score_us = timed(lambda x: det.score(x, "task"), inputs, reps)
    update_us = timed(lambda x: det.update(x, "task"), inputs, reps)
    return {"D": d, "fit_s": fit_s, "pool": pool_us, "eq2": eq2_us, "score": score_us,
            "update": update_us, "bank_mb": 8 * d * d / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dims", type=int, nargs="+", default=[256, 512, 768, 1024])
    ap.add_argument("--queries", type=int, default=2000, help="timed calls per measurement")
    ap.add_argument("--samples", type=int, default=CoReConfig().detection_samples, help="K")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"numpy {np.__version__}, K={args.samples}, {args.queries} timed queries, "
          f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    print(f"{'D':>5} {'fit bank':>9} {'pool K->1':>14} {'Eq.2 matvec':>14} "
          f"{'score()':>14} {'update()':>14} {'Sigma MB':>9}")
    print(f"{'':>5} {'(s)':>9} " + " ".join(f"{'med/p90 us':>14}" for _ in range(4)))
    for d in args.dims:
        r = bench(d, args.samples, args.queries, args.seed)
        cells = " ".join(f"{r[c][0]:7.1f}/{r[c][1]:<6.1f}" for c in ("pool", "eq2", "score", "update"))
        print(f"{d:5d} {r['fit_s']:9.2f} {cells} {r['bank_mb']:9.1f}")


if __name__ == "__main__":
    main()
