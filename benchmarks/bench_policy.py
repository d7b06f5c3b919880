"""Inference speed of minivla on one CPU core (issue 3).

One query with K=1 and with K=8 samples, two 128x128 images; prints the median wall and
CPU (thread) times and their ratios, and the load average: on a shared machine wall
times include waiting for a core, the CPU times do not. Targets: K=1 <= 50 ms and K=8 <= 1.5 x K=1.
The settings alternate in blocks of 4 timed queries (after one untimed query each), and
the median of the blocks' ratios is printed beside the ratio of the medians: a machine
whose speed drifts moves both settings of a block alike.

    .venv/bin/python benchmarks/bench_policy.py [--ckpt CKPT] [--repeats 30] [--bank BANK] [--euler-steps S ...]

With --bank (issue 5) it also times a *detection query*: K=8 samples plus the detector's
update (pool the K latents, Eq. 2, threshold and trigger rule), side by side with the
plain K=1 query, and prints the overhead ratio.

--euler-steps 5 4 3 times the same checkpoint with each number of Euler steps of the flow
(a deployment setting, ``load_policy(euler_steps=)``), one after the other in the same run,
so their figures compare side by side.

Without --ckpt a randomly initialised network of the default configuration is timed (the
cost does not depend on the weight values).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from corevla.runtime import cpu_capability, pin_cpu_isa

pin_cpu_isa()  # before numpy's import and torch's first operation: the kernels every eval worker runs
import numpy as np  # noqa: E402
import torch  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", default=None, help="checkpoint dir or model.safetensors (default: untrained)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--bank", default=None, help="detection bank of this policy: also time K=8 + detector update")
    ap.add_argument("--euler-steps", type=int, nargs="+", default=None,
                    help="time the checkpoint with each of these Euler step counts (default: its own)")
    args = ap.parse_args(argv)
    if args.euler_steps and (not args.ckpt or min(args.euler_steps) < 1):
        ap.error("--euler-steps needs --ckpt and positive step counts")
    torch.set_num_threads(args.threads)
    for steps in args.euler_steps or [None]:
        time_policy(args, steps)


def time_policy(args, euler_steps: int | None) -> None:
    from corevla.policy.minivla import MiniVLAPolicy, load_policy
    from corevla.types import Observation

    if args.ckpt:
        policy = load_policy(args.ckpt, **({"euler_steps": euler_steps} if euler_steps else {}))
    else:
        policy = MiniVLAPolicy.untrained()
    meta = policy.metadata
    rng = np.random.default_rng(0)
    h, w = meta.image_size
    obs = Observation(
        images={k: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for k in meta.image_keys},
        state=rng.normal(0, 0.3, meta.state_dim).astype(np.float32),
    )
    prompt = "pick up the red cube"
    policy.infer(obs, prompt, samples=1, noise=0)  # warm-up, fills the instruction cache
    detector = task = None
    if args.bank:
        from corevla.detect import Detector, load_bank

        bank = load_bank(args.bank)
        detector, task = Detector(bank, keep_history=False), sorted(bank.tasks)[0]

    def query(k: int, i: int, detect: bool) -> None:
        out = policy.infer(obs, prompt, samples=k, noise=i)
        if detect:
            detector.update(out.latent, task)

    def time_one(k: int, i: int, detect: bool = False) -> tuple[float, float]:
        t, c = time.perf_counter(), time.thread_time()
        query(k, i, detect)
        return (time.perf_counter() - t) * 1000, (time.thread_time() - c) * 1000

    # Alternate the settings in short blocks, so that the machine's speed drift (a shared
    # VM's can be +-30 % over minutes) falls on both alike; the first query of a block only
    # warms the caches for its setting. At least 3 x repeats timed queries per setting.
    w1, w8, c1, c8, wd, cd = [], [], [], [], [], []
    block_ratios = []
    settings = [(1, False, w1, c1), (8, False, w8, c8)] + ([(8, True, wd, cd)] if detector is not None else [])
    per_block = 4
    for blk in range(-(-3 * args.repeats // per_block)):
        block_cpu = {}
        for k, detect, wall, cpu in settings:
            query(k, 0, detect)
            for j in range(per_block):
                a, b = time_one(k, blk * per_block + j, detect)
                wall.append(a)
                cpu.append(b)
            block_cpu[(k, detect)] = statistics.median(cpu[-per_block:])
        block_ratios.append(block_cpu[(8, False)] / block_cpu[(1, False)])
    med = statistics.median
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"policy {meta.name}  images {len(meta.image_keys)}x{h}x{w}  H={meta.chunk_length}  "
          f"euler_steps={policy.cfg.euler_steps}  torch threads={torch.get_num_threads()}  kernels {cpu_capability()}  "
          f"load average {load:.2f} on {os.cpu_count()} cores")
    print(f"K=1: median {med(w1):.1f} ms wall (p90 {np.percentile(w1, 90):.1f}), {med(c1):.1f} ms CPU   target <= 50 ms")
    print(f"K=8: median {med(w8):.1f} ms wall (p90 {np.percentile(w8, 90):.1f}), {med(c8):.1f} ms CPU")
    print(f"ratio K=8 / K=1: {med(w8) / med(w1):.2f} wall, {med(c8) / med(c1):.2f} CPU "
          f"(median over the {len(block_ratios)} blocks of each block's CPU ratio: {med(block_ratios):.2f})"
          f"   target <= 1.5")
    if detector is not None:
        # the update alone, timed over many calls (the difference of two ~50 ms medians is noise)
        lat = policy.infer(obs, prompt, samples=8, noise=0).latent
        n_upd = 2000
        c = time.thread_time()
        for _ in range(n_upd):
            detector.update(lat, task)
        upd_ms = (time.thread_time() - c) * 1000 / n_upd
        print(f"K=8 + detector update: median {med(wd):.1f} ms wall, {med(cd):.1f} ms CPU; "
              f"overhead vs plain K=1 query: {med(wd) / med(w1):.2f}x wall, {med(cd) / med(c1):.2f}x CPU; "
              f"the detector update alone {upd_ms * 1000:.0f} us CPU (mean of {n_upd})")


if __name__ == "__main__":
    main()
