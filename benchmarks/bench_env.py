"""LangSwitch simulator speed on this machine.

Prints control steps/s physics-only and with a two-camera RGB-D + segmentation
observation every 8 control steps (a policy query tick) at 128x128 and 224x224, the
start-up cost of the first environment in a process and of a later one, and the time
of one episode reset (which rebuilds the physics scene) and first observation.
Run: .venv/bin/python benchmarks/bench_env.py [--steps 400]
"""

from __future__ import annotations

import argparse
import time

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--sizes", default="128,224")
    a = ap.parse_args()
    t0 = time.perf_counter()
    from corevla.envs.langswitch.env import LangSwitchEnv

    t_import = time.perf_counter() - t0
    rows = []
    for n, size in enumerate(int(s) for s in a.sizes.split(",")):
        t = time.perf_counter()
        env = LangSwitchEnv(camera_size=size)
        env.reset(0)
        env.observe()  # first render compiles shaders
        t_start = time.perf_counter() - t
        rng = np.random.default_rng(0)
        q0 = env.qpos()[:6]
        acts = [np.concatenate([q0 + rng.normal(0, 0.05, 6), [0.0]]) for _ in range(a.steps)]
        for render_every in (None, 8):
            env.reset(0)
            t = time.perf_counter()
            for k, act in enumerate(acts):
                env.step(act)
                if render_every and k % render_every == 0:
                    env.observe(with_frames=True)
            dt = time.perf_counter() - t
            rows.append((size, "physics only" if render_every is None else "2-cam RGB-D+seg every 8 steps", a.steps / dt))
        rows.append((size, "env start-up incl. first render" + (" (first env in process)" if n == 0 else " (later env)"), t_start))
        t = time.perf_counter()
        for seed in range(1, 6):
            env.reset(seed)
            env.observe()
        rows.append((size, "episode reset + first observation (mean of 5)", (time.perf_counter() - t) / 5))
        env.close()
    print(f"import corevla.envs.langswitch.env: {t_import:.2f} s")
    for size, what, val in rows:
        unit = "s" if "start-up" in what or "reset" in what else "steps/s"
        print(f"{size:>4}px  {what:<50} {val:8.2f} {unit}")


if __name__ == "__main__":
    main()
