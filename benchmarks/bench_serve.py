"""Loopback latency and throughput of a policy served by ``corevla serve`` vs in process.

For K = 1 and K = 8 it times ``policy.infer`` in this process, then the same queries
through :class:`RemotePolicy` to a server subprocess on 127.0.0.1 (one client, then
several concurrent clients for throughput), and prints medians, p90s and the ratio.

    .venv/bin/python benchmarks/bench_serve.py                    # bundled policy if registered
    .venv/bin/python benchmarks/bench_serve.py --policy lerobot-tiny/pi0 --python .venv-lerobot/bin/python
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TOY = f"{ROOT}/tests/policy/toy_policy.py:make_policy"
PROMPT = "put the red cube in the left bin"


def default_policy() -> str:
    from corevla.policy.registry import registered_policies

    return "minivla" if "minivla" in registered_policies() else TOY


def make_obs(meta, seed):
    from corevla.types import Observation

    rng = np.random.default_rng(seed)
    return Observation(
        images={k: rng.integers(0, 256, (*meta.image_size, 3), dtype=np.uint8) for k in meta.image_keys},
        state=rng.standard_normal(meta.state_dim).astype(np.float32),
    )


def timed_pair(served_fn, local_fn, n, desc):
    """Alternate served and in-process calls so machine-load drift hits both alike."""
    served, local = [], []
    for i in tqdm(range(n), desc=desc, leave=False):
        t0 = time.perf_counter()
        served_fn(i)
        t1 = time.perf_counter()
        if local_fn is not None:
            local_fn(i)
        t2 = time.perf_counter()
        served.append(t1 - t0)
        local.append(t2 - t1)
    return np.array(served) * 1e3, (np.array(local) * 1e3 if local_fn is not None else None)


def throughput(uri, meta, samples, clients, seconds):
    from corevla.policy.remote import RemotePolicy

    count = [0] * clients
    stop = time.perf_counter() + seconds
    remotes = [RemotePolicy(uri) for _ in range(clients)]
    obs = make_obs(meta, 0)

    def work(j):
        while time.perf_counter() < stop:
            remotes[j].infer(obs, PROMPT, samples, noise=j)
            count[j] += 1

    threads = [threading.Thread(target=work, args=(j,)) for j in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    el = time.perf_counter() - t0
    for r in remotes:
        r.close()
    return sum(count) / el


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="served vs in-process policy latency (loopback)")
    p.add_argument("--policy", default=None, help="default: minivla when registered, else the toy flow policy")
    p.add_argument("--python", default=sys.executable, help="interpreter for the server (e.g. .venv-lerobot/bin/python)")
    p.add_argument("--no-inprocess", action="store_true", help="skip in-process timing (policy lives in another env)")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)

    import torch

    from corevla.policy.registry import load_policy
    from corevla.policy.remote import RemotePolicy

    torch.set_num_threads(a.threads)
    spec = a.policy or default_policy()
    from corevla.policy.serve import start_server_process

    proc, port = start_server_process(["--policy", spec, "--port", "0", "--threads", str(a.threads),
                                       "--log-level", "WARNING"], python=a.python)
    uri = f"ws://127.0.0.1:{port}"
    rows = []
    try:
        remote = RemotePolicy(uri)
        meta = remote.metadata
        local = None if a.no_inprocess else load_policy(spec)
        obs = [make_obs(meta, i) for i in range(8)]
        for k in (1, 8):
            for i in range(3):  # warm up both
                remote.infer(obs[i], PROMPT, k, noise=i)
                if local:
                    local.infer(obs[i], PROMPT, k, noise=i)
            served, inproc = timed_pair(
                lambda i: remote.infer(obs[i % 8], PROMPT, k, noise=i),
                (lambda i: local.infer(obs[i % 8], PROMPT, k, noise=i)) if local else None,
                a.iters, f"K={k}",
            )
            tp_served_1 = throughput(uri, meta, k, 1, a.seconds)
            tp_served_c = throughput(uri, meta, k, a.clients, a.seconds)
            rows.append((k, inproc, served, tp_served_1, tp_served_c))
        remote.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)

    print(f"policy: {meta.name}  (server: {spec})  loopback 127.0.0.1, torch threads {a.threads}")
    print(f"{'K':>2} | {'in-process ms':>15} | {'served ms':>15} | {'ratio':>5} | {'overhead ms':>11} | "
          f"{'in-proc q/s':>11} | {'served q/s (1)':>14} | {f'served q/s ({a.clients})':>14}")
    for k, inproc, served, tp1, tpc in rows:
        med_s, p90_s = np.median(served), np.percentile(served, 90)
        if inproc is not None:
            med_i, p90_i = np.median(inproc), np.percentile(inproc, 90)
            ins = f"{med_i:7.2f} p90 {p90_i:5.1f}"
            ratio, over, tpi = f"{med_s / med_i:5.2f}", f"{med_s - med_i:11.2f}", f"{1e3 / np.mean(inproc):11.1f}"
        else:
            ins, ratio, over, tpi = f"{'-':>15}", f"{'-':>5}", f"{'-':>11}", f"{'-':>11}"
        print(f"{k:>2} | {ins} | {med_s:7.2f} p90 {p90_s:5.1f} | {ratio} | {over} | {tpi} | {tp1:14.1f} | {tpc:14.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
