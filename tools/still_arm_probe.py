"""Does a still arm mark a stuck episode? (issue 7; a trigger idea that the data rejected)

After a re-grounding switch (Pk→Pk, Pc→Pc) the bundled policy keeps serving the old cube,
then hovers beside it for hundreds of steps while its suffix latent stays inside the bank
(docs/detection.md). This probe asks whether "the arm has not moved for W queries" would
separate those episodes from unswitched successes. It records the robot configuration at
every policy query of bare episodes (K = 8 draws, sample 0 executed, as the eval's
``--record-latents 8``) and prints, per arm-motion tolerance, the longest run of queries
whose configurations all lie within it of each other, on every joint.

    .venv/bin/python tools/still_arm_probe.py run OUT.jsonl [--policy CKPT]   # 64 episodes, ~25 min on 2 cores
    .venv/bin/python tools/still_arm_probe.py stats OUT.jsonl   # or results/still_arm_probe_s40/probe.jsonl.gz
"""

from __future__ import annotations

import argparse
import gzip
import json
from collections import defaultdict
from multiprocessing import Pool

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

TOLERANCES = (0.005, 0.01, 0.02, 0.05)  # rad, per joint (and the gripper joint)
_W: dict = {}


def _episode(job):
    policy, task, timing, seed = job
    from corevla.bench.controllers import PolicyController
    from corevla.bench.episode import run_episode
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.registry import load_policy

    if "env" not in _W:
        _W.update(env=LangSwitchEnv(), policy=load_policy(policy))
    configs = []

    class Recording(PolicyController):
        def query(self):
            configs.append(self.env.qpos()[:7].tolist())  # 6 arm joints + the first gripper joint
            return super().query()

    spec = make_spec(seed, task, timing, load_min_completion(policy) if timing else None)
    rec = run_episode(_W["env"], Recording(_W["policy"], samples=8, record_latents=True), spec)
    return dict(task=task, timing=timing, seed=seed, success=rec["success"], steps=rec["steps"], q=configs)


def longest_still(q: np.ndarray, tol: float) -> int:
    """Length of the longest run of consecutive rows whose per-column spread is <= tol."""
    best = 0
    for i in range(len(q)):
        lo = hi = q[i]
        j = i
        while j + 1 < len(q):
            lo2, hi2 = np.minimum(lo, q[j + 1]), np.maximum(hi, q[j + 1])
            if np.max(hi2 - lo2) > tol:
                break
            lo, hi, j = lo2, hi2, j + 1
        best = max(best, j - i + 1)
    return best


def run(out: str, policy: str) -> None:
    jobs = [(policy, p, t, s) for p in ("place-place", "pick-pick") for t in ("shallow", "mid", "deep")
            for s in range(2000, 2004)]
    jobs += [(policy, k, None, s) for k in ("pick", "place", "push", "pull", "stack") for s in range(1000, 1008)]
    with Pool(2) as pool, open(out, "w") as f:
        for r in tqdm(pool.imap_unordered(_episode, jobs), total=len(jobs), unit="episode"):
            f.write(json.dumps(r) + "\n")
            f.flush()


def stats(path: str) -> None:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        recs = [json.loads(line) for line in f]
    print("| tolerance (rad) | group | n | longest still run (queries): median | max |")
    print("|---|---|---|---|---|")
    for tol in TOLERANCES:
        groups = defaultdict(list)
        for r in recs:
            g = "switched (all failed)" if r["timing"] else ("unswitched, success" if r["success"] else "unswitched, failure")
            groups[g].append(longest_still(np.asarray(r["q"])[:, :7], tol))
        for g, v in sorted(groups.items()):
            print(f"| {tol} | {g} | {len(v)} | {int(np.median(v))} | {max(v)} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("run", "stats"))
    ap.add_argument("file")
    ap.add_argument("--policy", default="checkpoints/minivla_s33_robotface250")
    a = ap.parse_args()
    run(a.file, a.policy) if a.mode == "run" else stats(a.file)


if __name__ == "__main__":
    main()
