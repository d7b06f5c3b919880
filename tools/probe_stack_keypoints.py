"""Where a checkpoint's instruction keypoints fall at frame 0 of stack episodes (issue 3 diagnosis).

Slots 0-2 are trained (object-mask loss, docs/minivla.md) on the instruction's cubes; for
a pyramid "T on top of A and B" slot 1 is A and slot 2 is B, and slot 0 is B at frame 0
with the default labels (the cube the expert handles first) or T with
``--keypoint-slot0 named``. For each seed this prints, per camera and slot, which of T (the
first colour word), A and B the soft-argmax is nearest to, with the slot-0 distances in
the heatmap's [-1, 1] image coordinates, and a tally per camera and slot.

    .venv/bin/python tools/probe_stack_keypoints.py --policy CKPT [--seeds 2000-2007] [--out F.jsonl]
"""

from __future__ import annotations

from collections import Counter

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402
from stack_cli import parse_args, write_jsonl  # noqa: E402


def main(argv=None) -> None:
    args, seeds = parse_args(__doc__, "minivla checkpoint folder", argv)

    import torch

    torch.set_num_threads(1)
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.object_masks import SLOTS  # the labelled instruction slots
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.minivla.weights import load_policy

    pol = load_policy(args.policy)
    cfg = pol.cfg
    if not cfg.keypoint_heads:
        raise SystemExit(f"{args.policy} has no instruction keypoints (keypoint_heads = 0)")
    env = LangSwitchEnv(camera_size=128)
    m_a = load_min_completion("expert")
    rows, tally = [], Counter()
    for seed in seeds:
        ins = make_spec(seed, "stack", None, m_a).old
        env.reset(seed, ins)
        obs = env.observe(with_frames=True)
        with torch.inference_mode():
            _, _, aux = pol.embed_prefix(obs, ins.text, with_aux=True)
        row = dict(seed=seed, instruction=ins.text)
        for ci, cam in enumerate(cfg.image_keys):
            seg = obs.frames[cam].segmentation
            h, w = seg.shape
            centres = {}
            for role, colour in (("T", ins.color), ("A", ins.base[0]), ("B", ins.base[1])):
                ys, xs = np.nonzero(seg == obs.seg_ids[colour])
                if len(xs):  # mask centre in the heatmap's [-1, 1] coordinates (x right, y down)
                    centres[role] = np.array([(xs.mean() + 0.5) / w * 2 - 1, (ys.mean() + 0.5) / h * 2 - 1])
            row[cam] = {}
            for slot in range(SLOTS):
                k = aux["keypoints"][0, ci, slot, :2].numpy()
                dist = {r: round(float(np.linalg.norm(k - c)), 3) for r, c in centres.items()}
                nearest = min(dist, key=dist.get) if dist else None
                row[cam][f"slot{slot}"] = dict(nearest=nearest, dist=dist)
                tally[(cam, slot, nearest)] += 1
        rows.append(row)
        print(f"{seed} " + " ; ".join(
            f"{cam}: slots 0-2 nearest " + "".join(str(row[cam][f'slot{s}']['nearest']) for s in range(SLOTS))
            + f" slot 0 {row[cam]['slot0']['dist']}" for cam in cfg.image_keys))
    env.close()
    for cam in cfg.image_keys:
        for slot, trained in enumerate(("B (default) or T (--keypoint-slot0 named)", "A", "B")):
            print(f"{cam}: slot {slot} nearest " + ", ".join(f"{r} {tally[(cam, slot, r)]}" for r in ("T", "A", "B", None))
                  + f"  (trained on {trained} at frame 0)")
    write_jsonl(args.out, rows)


if __name__ == "__main__":
    main()
