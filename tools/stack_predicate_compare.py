"""LangSwitch's stack predicate against ManiSkill's StackPyramid-v1 predicate, on the same rollouts.

The paper reads success as "the ManiSkill success predicate of the post-switch task"
(App. "Evaluation Metrics"). LangSwitch's own stack predicate (``envs/langswitch/skills.py``)
is stricter: bases 3.8-5.5 cm apart on the table, the top cube within 1.5 cm of their
midpoint at 3 half-sizes. ManiSkill's (``StackPyramidEnv.evaluate`` on our cubes, A and B
the instruction's bases, C its top cube): A within |2h, 2h| + 5 mm of B in xy, C within
the same of each base and more than 2 cm above it, A and C at rest, nothing held.

Each unswitched stack episode is run bare to the 600-step cap without stopping at success
(K samples per query, sample 0 executed, as ``corevla eval --record-latents K``, so with K = 8
the rollouts up to the first success are those of ``corevla eval`` at the same seeds), and
the first step at which each predicate holds is recorded.

    .venv/bin/python tools/stack_predicate_compare.py --seeds 1000-1049 --out OUT.jsonl [--samples 8]
"""

from __future__ import annotations

import argparse
import json
import sys
from multiprocessing import Pool
from pathlib import Path

from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from diagnose_stack import maniskill_pyramid as maniskill_pyramid_pose  # noqa: E402

_W: dict = {}


def maniskill_pyramid(env, ins) -> bool:
    """ManiSkill's StackPyramid-v1 success on the LangSwitch scene: the pose test of
    ``tools/diagnose_stack.py`` plus ``evaluate``'s static check (base A and the top cube
    at rest: 1 cm/s, 0.5 rad/s)."""
    view = env.view()
    if not maniskill_pyramid_pose(view, ins):
        return False
    return all(bool(env.task.cubes[view.idx(c)].is_static(lin_thresh=1e-2, ang_thresh=0.5)[0])
               for c in (ins.base[0], ins.color))


def _episode(job):
    policy, seed, samples = job
    from corevla.bench.controllers import PolicyController
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import CAP, make_spec
    from corevla.policy.registry import load_policy

    if "env" not in _W:
        _W.update(env=LangSwitchEnv(), policy=load_policy(policy))
    env = _W["env"]
    spec = make_spec(seed, "stack", None, None)
    ctrl = PolicyController(_W["policy"], samples=samples, record_latents=samples > 1)
    env.reset(seed, spec.old)
    ctrl.start(env, spec.old, seed)
    first = {"langswitch": None, "maniskill": None}
    for step in range(1, CAP + 1):
        ours = env.step(ctrl.act())
        if ours and first["langswitch"] is None:
            first["langswitch"] = step
        if first["maniskill"] is None and maniskill_pyramid(env, spec.old):
            first["maniskill"] = step
    return dict(seed=seed, instruction=spec.old.text, first_success_step=first)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="checkpoints/minivla_s33_robotface250")
    ap.add_argument("--seeds", default="1000-1049", help="A-B (inclusive)")
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    try:
        lo, hi = (int(x) for x in a.seeds.split("-"))
    except ValueError:
        ap.error(f"--seeds must be FIRST-LAST, e.g. 1000-1049, got {a.seeds!r}")
    if hi < lo or a.samples < 1 or a.workers < 1:
        ap.error("--seeds needs FIRST <= LAST, and --samples and --workers must be positive")
    jobs = [(a.policy, s, a.samples) for s in range(lo, hi + 1)]
    recs = []
    with Pool(a.workers) as pool, open(a.out, "w") as f:
        for r in tqdm(pool.imap_unordered(_episode, jobs), total=len(jobs), unit="episode"):
            recs.append(r)
            f.write(json.dumps(r) + "\n")
            f.flush()
            tqdm.write(f"seed {r['seed']}: {r['first_success_step']}")
    n = len(recs)
    for k in ("langswitch", "maniskill"):
        hits = sorted(r["seed"] for r in recs if r["first_success_step"][k] is not None)
        print(f"{k} predicate: {len(hits)}/{n} episodes succeed within the cap: {hits}")


if __name__ == "__main__":
    main()
