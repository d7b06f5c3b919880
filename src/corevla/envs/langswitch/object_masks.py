"""Where the instructed cubes are in a demonstration's first frames (training-only labels).

minivla's instruction keypoints (policy/minivla/modeling.py, ``Keypoints``) learn to find
the cube an instruction names. Their only signal through the flow-matching loss is weak,
so training can add a direct one: for every demonstration, the simulator's instance
segmentation of the named cubes at frame 0 (the episode is reset from its recorded seed),
area-pooled to the keypoint heatmap grid. The policy never sees these at inference.

Slots per episode: 0 = the manipulated cube (the top cube of a stack); 1 = the goal
marker (pick) or bin (place), or the first base cube of a stack; 2 = the second base
cube of a stack (empty otherwise). A mask holds while its object is still where it was
at frame 0 in that camera. In the static base camera: the manipulated cube until the
gripper first changes (the first grasp) or, for push and pull (gripper closed
throughout), 40 % of the episode; markers, bins and base cubes never move (clean
demonstrations), so the whole episode. The wrist camera moves with the arm: frame 0.

File (``np.savez``): ``masks`` [E, n_cam, 3, S, S] float32 (each valid map sums to 1),
``valid`` [E, n_cam, 3] bool, ``until`` [E, n_cam, 3] int (frames 0 .. until-1 are
labelled), ``episode_index`` [E], ``cameras``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

CAMERAS = ("base", "wrist")
MASKS_FILE = "object_masks.npz"  # beside the dataset (`corevla data langswitch --object-masks`)
SLOTS = 3
NO_GRASP_FRACTION = 0.4


def first_grasp(gripper: np.ndarray) -> int | None:
    """First frame whose gripper target differs from frame 0's by > 30 % of its range."""
    span = float(np.abs(gripper).max())
    moved = np.nonzero(np.abs(gripper - gripper[0]) > 0.3 * span)[0] if span > 0 else []
    return int(moved[0]) if len(moved) else None


def pooled_mask(seg: np.ndarray, sid: int, grid: int) -> np.ndarray:
    """Instance ``sid`` of a segmentation image as area fractions on a grid x grid map."""
    import cv2

    m = (seg == sid).astype(np.float32)
    return cv2.resize(m, (grid, grid), interpolation=cv2.INTER_AREA)


def record_object_masks(dataset: str | Path, out: str | Path, grid: int = 32, progress: bool = True) -> Path:
    """Reset every demonstration's scene and write the masks of the objects its instruction
    names to ``out``."""
    from corevla.data import load_dataset
    from corevla.data.schema import SOURCES_PATH
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import draw_instructions

    root = Path(dataset)
    src_file = root / SOURCES_PATH
    if not src_file.exists():
        raise FileNotFoundError(f"{src_file} not found: masks need a dataset written by `corevla data langswitch`")
    by_episode = {int(r["episode_index"]): r["extra"] for r in map(json.loads, src_file.read_text().splitlines())}
    ds = load_dataset(root, keys=["action"], progress=False)
    sources = [by_episode[int(i)] for i in ds.episode_index]
    taken = [int(i) for i, src in zip(ds.episode_index, sources) if "takeover_query" in src]
    if taken:
        more = " ..." if len(taken) > 5 else ""
        raise ValueError(f"{root}: episodes {taken[:5]}{more} are takeover episodes; they start wherever the policy "
                         "left the scene, not from the seed's reset scene that the masks label, so they get no masks")
    size = int(ds.info["features"]["observation.images.base"]["shape"][0])
    env = LangSwitchEnv(camera_size=size)
    n = len(sources)
    masks = np.zeros((n, len(CAMERAS), SLOTS, grid, grid), np.float32)
    valid = np.zeros((n, len(CAMERAS), SLOTS), bool)
    until = np.zeros((n, len(CAMERAS), SLOTS), np.int64)
    try:
        for j, src in enumerate(tqdm(sources, desc="object masks", unit="ep", disable=not progress)):
            seed = int(src["seed"])
            ins = draw_instructions(seed, src["skill"])[0]
            if ins.text != ds.episode_task[j]:
                raise ValueError(f"{root}: episode {ds.episode_index[j]} says {ds.episode_task[j]!r}, its seed "
                                 f"draws {ins.text!r}: the dataset was not recorded by this corevla version")
            env.reset(seed, ins)
            obs = env.observe(with_frames=True)
            names = [ins.color, *(ins.base or ())]
            if ins.skill in ("pick", "place"):
                names.append(f"{'marker' if ins.skill == 'pick' else 'bin'}_{ins.slot}")
            for c, cam in enumerate(CAMERAS):
                for s, name in enumerate(names):
                    m = pooled_mask(obs.frames[cam].segmentation, obs.seg_ids[name], grid)
                    if m.sum() > 0.25:  # at least a quarter of a heatmap cell visible
                        masks[j, c, s], valid[j, c, s] = m / m.sum(), True
            g = ds.frames["action"][ds.episode_from[j] : ds.episode_to[j], 6]
            grasp = first_grasp(g)
            until[j, 0] = len(g)  # base camera: goals and base cubes stay put
            until[j, 0, 0] = grasp if grasp is not None else int(NO_GRASP_FRACTION * len(g))
            until[j, 1] = 1  # wrist camera: frame 0
    finally:
        env.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, masks=masks, valid=valid, until=until, cameras=np.array(CAMERAS),
                        episode_index=ds.episode_index)
    return out
