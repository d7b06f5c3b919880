"""Where a checkpoint's slot-0 instruction keypoint falls at frame 0 of stack episodes (issue 3 diagnosis).

Slot 0 is trained (object-mask loss) on the cube the expert handles at that frame: for a
pyramid, base B first. For each seed this prints which of T (top, the first colour word),
A and B the slot-0 soft-argmax is nearest to in each camera, with the distances in the
heatmap's [-1, 1] coordinates.

    .venv/bin/python tools/probe_stack_keypoints.py [CKPT] [FIRST-LAST]
"""
import sys

import numpy as np, torch
torch.set_num_threads(1)
from corevla.policy.minivla.weights import load_policy
from corevla.policy.minivla.encoders import images_tensor
from corevla.envs.langswitch.env import LangSwitchEnv
from corevla.envs.langswitch.pairs import load_min_completion, make_spec
ckpt = sys.argv[1] if len(sys.argv) > 1 else "checkpoints/minivla_r4_s15"
first, last = (int(x) for x in (sys.argv[2] if len(sys.argv) > 2 else "2000-2007").split("-"))
pol = load_policy(ckpt); cfg = pol.cfg
env = LangSwitchEnv(camera_size=128); m = load_min_completion("expert")
print("image keys", cfg.image_keys)
for seed in range(first, last + 1):
    spec = make_spec(seed, "stack", None, m); ins = spec.old
    env.reset(seed, ins); obs = env.observe(with_frames=True)
    with torch.inference_mode():
        vis = pol.vision(images_tensor(obs.images, cfg))[None]
        txt = pol.text(ins.text)[None]
        s = torch.from_numpy(np.asarray(obs.state, np.float32))[None]
        _, _, aux = pol.model.embed_prefix(vis, txt, torch.ones(txt.shape[:2], dtype=torch.bool), pol.normalizer.normalize_state(s), with_aux=True)
    kp = aux["keypoints"][0]  # [n_cam, Q, 5]
    out = []
    for ci, key in enumerate(cfg.image_keys):
        fr = obs.frames[key]; seg = fr.segmentation
        pos = {}
        for role, c in (("T", ins.color), ("A", ins.base[0]), ("B", ins.base[1])):
            ys, xs = np.nonzero(seg == obs.seg_ids[c])
            pos[role] = (None if len(xs) == 0 else ((xs.mean() + 0.5) / seg.shape[1] * 2 - 1, (ys.mean() + 0.5) / seg.shape[0] * 2 - 1))
        k0 = kp[ci, 0, :2].numpy()
        d = {r: (round(float(np.hypot(*(k0 - np.array(p)))), 2) if p else None) for r, p in pos.items()}
        near = min((v, r) for r, v in d.items() if v is not None)[1] if any(v is not None for v in d.values()) else "-"
        out.append(f"{key}: slot0 nearest {near} dist {d}")
    print(seed, ins.text[:60], "|", " ; ".join(out))
env.close()
