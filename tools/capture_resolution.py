"""Do voxel stores captured above the policy's resolution make imagined rollouts truer? (issue 6)

Session 37 found the wrist view's table to be what moves the policy off its GT rollout
(``tools/fidelity_attribution.py``), and that the 128 px captures sample the table coarsely.
This tool feeds a second synthesizer the same states rendered at ``--capture-size`` px by a
mirror env (a real camera's native resolution is above the policy's). Both synthesizers
are anchored on the policy's anchor frames and synthesize at the policy's resolution.

At each anchor of the rollout-fidelity benchmark (its seeds, pairs, timings and captures;
anchors in contact skipped as it skips them) the policy is rolled out on GT renders with the
benchmark's ``gt_a`` noise seed, then with the same seed on each synthesizer's views:
one JSONL line per anchor with both endpoint TCP divergences (cm), then a paired summary.

    .venv/bin/python tools/capture_resolution.py --policy checkpoints/minivla_s33_robotface250 \\
        --seeds $(seq -s, 0 59) --capture-size 256 --out results/capture_resolution_s33_s52/anchors.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def run_seed(spec, env, hi_env, planner, policy, config) -> dict | str:
    """The anchor of one benchmark episode (``bench_synth_fidelity.anchor_spec``): its
    record, or why it has none."""
    import torch

    import bench_rollout_fidelity as rf
    import bench_synth_fidelity as sf
    from corevla.imagine import imagine
    from corevla.synth import SynthesisError

    hi_env.reset(spec.seed, spec.old)  # the same scene, rendered at the capture size
    hi = {}

    def mirror(emb, obs, scene):  # emb: the episode's own embodiment (labels, cameras, arm model)
        hi_env.set_scene_state(scene)
        hobs = hi_env.observe(with_frames=True)
        if not hi:
            hi["synth"] = emb.make_synthesizer(obs)  # the policy's cameras for synthesis
            hi["labels"] = {c: emb.seg_labels(hobs.seg_ids) for c in hobs.frames}
        hi["synth"].capture(hobs.frames, hi["labels"], dict(scene.objects))

    a = sf.drive_to_switch(env, planner, spec, on_capture=mirror)
    try:
        if isinstance(a, str):
            return a
        near, dist = rf.anchor_contact(a)
        if dist < config.d_prox:
            return f"anchor in contact (TCP {dist * 100:.1f} cm from {near})"
        hi["synth"].flush()
        hi["synth"].set_anchor(a.obs.frames, a.labels, a.scene.qpos, dict(a.scene.objects))
        objects = dict(a.scene.objects)
        noise = rf.noise_seeds(spec.seed)["gt_a"]

        def roll(fn):
            return imagine(policy, fn, a.emb.tcp_of, a.q, objects, spec.new.text, a.emb.half_extents(), config,
                           torch.Generator().manual_seed(noise), held=a.held)

        ref = roll(rf.gt_observation_fn(env, a.emb.arm_model, a.q, objects))
        div = {}
        for name, synth in (("policy_size", a.synth), ("capture_size", hi["synth"])):
            try:
                r = roll(lambda q, o, held, s=synth: s.observation(q, o, held))
                div[name] = round(rf.endpoint_divergence(r, ref, a.emb.tcp_of) * 100, 2)
            except SynthesisError as e:
                div[name] = f"{type(e).__name__}: {e}"
        voxels = {"policy_size": len(a.synth.stores.background), "capture_size": len(hi["synth"].stores.background)}
        return dict(seed=spec.seed, pair=spec.task, timing=spec.timing, held=a.held, div_cm=div, background_voxels=voxels)
    finally:
        if not isinstance(a, str):
            a.synth.close()
        if hi:
            hi["synth"].close()


def summarize(recs: list[dict]) -> str:
    """Medians and the paired comparison over anchors both synthesizers rolled out."""
    both = [r["div_cm"] for r in recs if all(isinstance(v, float | int) for v in r["div_cm"].values())]
    head = f"{len(recs)} anchors, {len(both)} with both rollouts"
    if not both:
        return head + " (a SynthesisError in the others)"
    lo = np.array([d["policy_size"] for d in both])
    hi = np.array([d["capture_size"] for d in both])
    lines = [f"{head}; endpoint divergence from the GT rollout (cm):",
             f"  captures at the policy's size: median {np.median(lo):.2f}, mean {lo.mean():.2f}",
             f"  captures at --capture-size:    median {np.median(hi):.2f}, mean {hi.mean():.2f}",
             f"  capture size closer in {int((hi < lo).sum())}, farther in {int((hi > lo).sum())}, "
             f"equal in {int((hi == lo).sum())}"]
    if len(both) >= 6 and np.any(hi != lo):
        from scipy.stats import wilcoxon

        lines.append(f"  Wilcoxon signed-rank p = {wilcoxon(lo, hi).pvalue:.3f}")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="minivla checkpoint folder or registered name")
    ap.add_argument("--seeds", required=True, help="comma-separated benchmark seeds")
    ap.add_argument("--capture-size", type=int, default=256, help="the mirror cameras' size (px)")
    ap.add_argument("--out", type=Path, required=True, help="JSONL to append one line per anchor to")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    if not seeds:
        ap.error("--seeds names no seed")
    if args.capture_size < 16:
        ap.error(f"--capture-size must be at least 16 px, got {args.capture_size}")

    import cv2
    import torch
    from tqdm import tqdm

    import bench_rollout_fidelity as rf
    import bench_synth_fidelity as sf
    from corevla.config import CoReConfig
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion
    from corevla.envs.langswitch.planner import Planner

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    policy = rf.load_any_policy(args.policy)
    config = dataclasses.replace(CoReConfig(), rollout_wall_s=float("inf"))
    env = LangSwitchEnv(camera_size=policy.metadata.image_size[0])
    hi_env = LangSwitchEnv(camera_size=args.capture_size)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    m_a = load_min_completion("expert")  # the benchmark's switch ticks
    specs = [sf.anchor_spec(seed, m_a) for seed in seeds]
    env.reset(specs[0].seed, specs[0].old)  # as iter_anchors: the planner is built on the first reset
    planner = Planner(env)
    recs = []
    try:
        for spec in tqdm(specs, desc="anchors", unit="seed"):
            rec = run_seed(spec, env, hi_env, planner, policy, config)
            if isinstance(rec, str):
                tqdm.write(f"seed {spec.seed}: no anchor ({rec})")
                continue
            rec.update(capture_size=args.capture_size, policy=policy.metadata.name)
            recs.append(rec)
            with args.out.open("a") as f:
                f.write(json.dumps(rec) + "\n")
    finally:
        env.close()
        hi_env.close()
    print(summarize(recs))


if __name__ == "__main__":
    main()
