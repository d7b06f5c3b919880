"""Where a synthesized wrist view has holes, along one imagined rollout (issue 6 diagnosis).

At one anchor of the rollout-fidelity benchmark (the same seeds, pairs, timings and
captures as ``benchmarks/bench_rollout_fidelity.py``), the policy is rolled out on
synthesized observations (its own noise seed, hole check off), and every ``--every``
control steps one row is drawn: the simulator's render of the imagined state (GT), the
synthesized wrist view, the same with its holes in magenta (pixels no store or plate
covered; inpainted in the real view) and the background store's coverage (white). It
prints the hole fraction and the TCP height at each row. A hole fraction above the
synthesizer's ``max_hole_fraction`` (0.5) is what raises ``SynthesisError`` in CoRe.

    .venv/bin/python tools/synth_holes.py --policy CKPT --seed 2 --out holes.jpg
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="minivla checkpoint folder or registered name")
    ap.add_argument("--seed", type=int, required=True, help="benchmark seed of the anchor")
    ap.add_argument("--every", type=int, default=8, help="control steps between rows (default 8: one query)")
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = ap.parse_args(argv)

    import cv2
    import torch

    import bench_rollout_fidelity as rf
    import bench_synth_fidelity as sf
    from corevla.config import CoReConfig
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.imagine import imagine
    from corevla.synth.ego import synthesize_ego

    torch.set_num_threads(1)
    policy = rf.load_any_policy(args.policy)
    config = dataclasses.replace(CoReConfig(), rollout_wall_s=float("inf"))
    h = policy.metadata.image_size[0]
    env = LangSwitchEnv(camera_size=h)
    try:
        seed, spec, a, _ = next(iter(sf.iter_anchors(env, args.seed, set(), capture_every=policy.metadata.executed_steps)))
        if isinstance(a, str):
            raise SystemExit(f"seed {seed} gives no valid anchor: {a}")
        emb, objects, synth = a.emb, dict(a.scene.objects), a.synth
        synth.max_hole_fraction = 1.01  # draw the holes instead of raising
        gt = rf.gt_observation_fn(env, emb.arm_model, a.q, objects)
        noise = torch.Generator().manual_seed(rf.noise_seeds(seed)["synth"])
        r = imagine(policy, lambda q, o, held: synth.observation(q, o, held), emb.tcp_of, a.q, objects,
                    spec.new.text, emb.half_extents(), config, noise, held=a.held)
        rows, fracs, heights = [], [], []
        for q in r.q[:: args.every]:
            qf = synth.arm_model.full_qpos(q)
            poses = synth.imagined_poses(qf, objects, a.held)
            ec = synth.ego_cameras["wrist"]
            c2w = synth.arm_model.camera_pose(qf, ec.mount)
            arm = synth.arm.render(qf, ec.intrinsic, c2w, ec.height, ec.width)
            img, dbg = synthesize_ego(synth.stores, synth.background, poses, ec.intrinsic, c2w, ec.height, ec.width,
                                      arm, synth.inpainter)
            bg = synth.background.render(ec.intrinsic, c2w, ec.height, ec.width)
            holes = img.copy()
            holes[dbg.holes] = (255, 0, 255)
            cover = np.zeros_like(img)
            cover[bg.mask] = 255
            rows.append(np.concatenate([gt(q, objects, a.held).images["wrist"], img, holes, cover], axis=1))
            fracs.append(round(float(dbg.holes.mean()), 3))
            heights.append(round(float(emb.tcp_of(q)[2]), 3))
        synth.close()
    finally:
        env.close()
    print(f"seed {seed} {spec.task} {spec.timing}: '{spec.new.text}', rollout stop {r.stop} after {r.ticks} ticks")
    print("wrist hole fraction per row:", fracs)
    print("TCP height (m) per row:     ", heights)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} (columns: GT, synthesized, holes in magenta, background coverage)")


if __name__ == "__main__":
    main()
