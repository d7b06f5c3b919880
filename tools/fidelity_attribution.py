"""Which part of a synthesized observation makes imagined rollouts diverge (issue 6 diagnosis).

At anchors of the rollout-fidelity benchmark (``benchmarks/bench_rollout_fidelity.py``: the
same seeds, pairs, timings and captures; anchors in contact skipped), the policy is rolled out once on ground-truth
renders (``gt``, the benchmark's ``gt_a`` noise seed) and then, with the *same* noise seed,
on observations that mix synthesized and ground-truth parts. The endpoint TCP divergence of
each mix from ``gt`` says how much that part of the synthesis moves the policy:

- ``synth``: everything synthesized (the benchmark's ``synth_paired``);
- ``wristGT`` / ``baseGT``: one camera's image from the simulator, the rest synthesized;
- ``stateGT``: synthesized images, the simulator's proprioception;
- ``reg_arm`` / ``reg_bg`` / ``reg_obj``: the simulator's images and state, except one
  region of the wrist view (by the synthesizer's owner map: arm, background, objects)
  taken from the synthesized view;
- ``gt``: the ground-truth rollout again (must give 0: the rollouts are deterministic).

    .venv/bin/python tools/fidelity_attribution.py --policy CKPT --seeds 5,8,13,22 \\
        --variants synth,wristGT,baseGT,reg_bg --out attribution.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

VARIANTS = ("synth", "wristGT", "baseGT", "stateGT", "reg_arm", "reg_bg", "reg_obj", "gt")


def _mix(synth_fn, gt_fn, synth, variant: str):
    """The SynthFn of one variant (see the module docstring)."""
    from corevla.synth.exo import OWNER_ARM, OWNER_NONE
    from corevla.types import Observation

    if variant == "synth":
        return synth_fn
    if variant == "gt":
        return gt_fn

    def fn(q, objects, held):
        s, g = synth_fn(q, objects, held), gt_fn(q, objects, held)
        if variant in ("wristGT", "baseGT"):
            cam = variant[:-2]
            return Observation(images={k: g.images[k] if k == cam else s.images[k] for k in s.images}, state=s.state)
        if variant == "stateGT":
            return Observation(images=s.images, state=g.state)
        owner = synth.last_stats.owner["wrist"]
        region = {"reg_arm": owner == OWNER_ARM, "reg_bg": owner == OWNER_NONE, "reg_obj": owner >= 0}[variant]
        wrist = g.images["wrist"].copy()
        wrist[region] = s.images["wrist"][region]
        return Observation(images={**g.images, "wrist": wrist}, state=g.state)

    return fn


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="minivla checkpoint folder or registered name")
    ap.add_argument("--seeds", required=True, help="comma-separated benchmark seeds")
    ap.add_argument("--variants", default="synth,wristGT,baseGT,stateGT,reg_arm,reg_bg,reg_obj",
                    help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--out", type=Path, required=True, help="JSONL to append one line per anchor to")
    args = ap.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"unknown variants {bad}; choose from {', '.join(VARIANTS)}")
    seeds = [int(s) for s in args.seeds.split(",") if s]

    import cv2
    import torch

    import bench_rollout_fidelity as rf
    import bench_synth_fidelity as sf
    from corevla.config import CoReConfig
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.imagine import imagine
    from corevla.synth import SynthesisError

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    policy = rf.load_any_policy(args.policy)
    config = dataclasses.replace(CoReConfig(), rollout_wall_s=float("inf"))
    env = LangSwitchEnv(camera_size=policy.metadata.image_size[0])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    divs: dict[str, list[float]] = {v: [] for v in variants}
    try:
        for seed in seeds:
            _, spec, a, _ = next(iter(sf.iter_anchors(env, seed, set(), capture_every=policy.metadata.executed_steps)))
            if isinstance(a, str):
                print(f"seed {seed}: no valid anchor ({a})")
                continue
            near, dist = rf.anchor_contact(a)
            if dist < config.d_prox:  # skipped as the benchmark skips it: imagination would stop at once
                a.synth.close()
                print(f"seed {seed}: anchor in contact (TCP {dist * 100:.1f} cm from {near})")
                continue
            t0 = time.perf_counter()
            emb, objects = a.emb, dict(a.scene.objects)
            gt_fn = rf.gt_observation_fn(env, emb.arm_model, a.q, objects)
            synth_fn = lambda q, o, held: a.synth.observation(q, o, held)  # noqa: E731
            noise = rf.noise_seeds(spec.seed)["gt_a"]

            def roll(fn):
                return imagine(policy, fn, emb.tcp_of, a.q, objects, spec.new.text, emb.half_extents(), config,
                               torch.Generator().manual_seed(noise), held=a.held)

            try:
                ref = roll(gt_fn)
                res = {}
                for v in variants:
                    try:
                        r = roll(_mix(synth_fn, gt_fn, a.synth, v))
                    except SynthesisError as e:
                        res[v] = f"{type(e).__name__}: {e}"
                        continue
                    d = rf.endpoint_divergence(r, ref, emb.tcp_of)
                    divs[v].append(d)
                    res[v] = dict(div_cm=round(d * 100, 2), steps=len(r.q) - 1, stop=r.stop)
            finally:
                a.synth.close()
            rec = dict(seed=seed, pair=spec.task, timing=spec.timing, held=a.held, gt_steps=len(ref.q) - 1,
                       gt_stop=ref.stop, variants=res, wall_s=round(time.perf_counter() - t0, 1), policy=policy.metadata.name)
            print(json.dumps(rec), flush=True)
            with args.out.open("a") as f:
                f.write(json.dumps(rec) + "\n")
    finally:
        env.close()
    print("endpoint divergence from the GT rollout, same noise seed (cm):")
    for v, d in divs.items():
        if d:
            print(f"  {v:8s} n={len(d):3d} median {np.median(d) * 100:6.2f} mean {np.mean(d) * 100:6.2f}")


if __name__ == "__main__":
    main()
