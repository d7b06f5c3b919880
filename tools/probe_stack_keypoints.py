"""Where a checkpoint's slot-0 instruction keypoint falls at frame 0 of stack episodes (issue 3 diagnosis).

Slot 0 is trained (object-mask loss, docs/minivla.md) on the cube the expert handles at
that frame: for a pyramid "T on top of A and B", base B first. For each seed this prints,
per camera, which of T (the first colour word), A and B the slot-0 soft-argmax is nearest
to, with the distances in the heatmap's [-1, 1] image coordinates, and a tally.

    .venv/bin/python tools/probe_stack_keypoints.py --policy CKPT [--seeds 2000-2007] [--out F.jsonl]
"""

from __future__ import annotations

from collections import Counter

import numpy as np
from stack_cli import parse_args, write_jsonl


def main(argv=None) -> None:
    args, seeds = parse_args(__doc__, "minivla checkpoint folder", argv)

    import torch

    torch.set_num_threads(1)
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.minivla.encoders import images_tensor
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
            vis = pol.vision(images_tensor(obs.images, cfg))[None]
            txt = pol.text(ins.text)[None]
            state = pol.normalizer.normalize_state(torch.from_numpy(np.asarray(obs.state, np.float32))[None])
            _, _, aux = pol.model.embed_prefix(vis, txt, torch.ones(txt.shape[:2], dtype=torch.bool), state,
                                               with_aux=True)
        row = dict(seed=seed, instruction=ins.text)
        for ci, cam in enumerate(cfg.image_keys):
            seg = obs.frames[cam].segmentation
            h, w = seg.shape
            k0 = aux["keypoints"][0, ci, 0, :2].numpy()
            dist = {}
            for role, colour in (("T", ins.color), ("A", ins.base[0]), ("B", ins.base[1])):
                ys, xs = np.nonzero(seg == obs.seg_ids[colour])
                if len(xs):  # mask centre in the heatmap's [-1, 1] coordinates (x right, y down)
                    c = np.array([(xs.mean() + 0.5) / w * 2 - 1, (ys.mean() + 0.5) / h * 2 - 1])
                    dist[role] = round(float(np.linalg.norm(k0 - c)), 3)
            nearest = min(dist, key=dist.get) if dist else None
            row[cam] = dict(nearest=nearest, dist=dist)
            tally[(cam, nearest)] += 1
        rows.append(row)
        print(f"{seed} " + " ; ".join(f"{cam}: nearest {row[cam]['nearest']} {row[cam]['dist']}"
                                      for cam in cfg.image_keys))
    env.close()
    for cam in cfg.image_keys:
        print(f"{cam}: slot 0 nearest " + ", ".join(f"{r} {tally[(cam, r)]}" for r in ("T", "A", "B", None))
              + "  (trained on B at frame 0)")
    write_jsonl(args.out, rows)


if __name__ == "__main__":
    main()
