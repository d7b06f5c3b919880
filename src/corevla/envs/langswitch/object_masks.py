"""Where the instructed cubes are in a demonstration's frames (training-only labels).

minivla's instruction keypoints (policy/minivla/modeling.py, ``Keypoints``) learn to find
the cube an instruction names. Their only signal through the flow-matching loss is weak,
so training can add a direct one: the simulator's instance segmentation of the named
objects, area-pooled to the keypoint heatmap grid. The policy never sees these at
inference.

Slots: 0 = the manipulated cube; 1 = the goal marker (pick) or bin (place), or the
first base cube of a stack; 2 = the second base cube of a stack (empty otherwise). In
live masks slot 0 is the cube the expert handles at that frame (``Primitives.handling``:
the named cube, except while it sets another aside; for a pyramid first the base it
moves, then the top), so that in every skill slot 0 marks what to grasp next; in
reset-scene masks, and in live masks recorded before session 7, it is the named (top)
cube. A map is labelled where at least a quarter of a heatmap cell of its object is
visible.

Two ways to get them, one file ``DIR/object_masks.npz`` either way:

- **Live, per frame** (``FrameMasks``, recorded with every episode by ``corevla data
  langswitch --object-masks``): every recorded frame of both cameras, the wrist camera
  during the approach included, and takeover episodes too (the masks are of the scene as
  it is). File: ``format`` = "frames", ``maps`` [M, S, S] float16 (each sums to 1),
  ``index`` [N, n_cam, 3] int32 (row of ``maps``, -1 = unlabelled), ``episode_index``
  [E], ``episode_length`` [E], ``cameras``.
- **From each seed's reset scene** (``record_object_masks``, for a finished clean dataset
  recorded without them): frame 0 rendered again; a mask holds while its object is still
  where it was at frame 0. In the static base camera: the manipulated cube until the
  gripper first changes (the first grasp) or, for push and pull (gripper closed
  throughout), 40 % of the episode; markers, bins and base cubes never move (clean
  demonstrations), so the whole episode. The wrist camera moves with the arm: frame 0.
  File: ``masks`` [E, n_cam, 3, S, S] float32, ``valid`` [E, n_cam, 3] bool, ``until``
  [E, n_cam, 3] int (frames 0 .. until-1 are labelled), ``episode_index`` [E], ``cameras``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from corevla.data.schema import MASKS_FILE, join_mask_rows

CAMERAS = ("base", "wrist")
PARTS_DIR = "object_masks_parts"  # live per-frame masks of each episode, before they are joined
SLOTS = 3
NO_GRASP_FRACTION = 0.4
MIN_AREA = 0.25  # heatmap cells: an object less visible than this is not labelled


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


def slot_names(ins) -> list[str]:
    """The objects of slots 0.. of an instruction (see the module docstring)."""
    names = [ins.color, *(ins.base or ())]
    if ins.skill in ("pick", "place"):
        names.append(f"{'marker' if ins.skill == 'pick' else 'bin'}_{ins.slot}")
    return names


def observation_masks(obs, names: list[str], grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Masks [n_cam, SLOTS, grid, grid] (each valid one sums to 1) and valid [n_cam, SLOTS]
    of ``names`` in an observation taken ``with_frames``."""
    masks = np.zeros((len(CAMERAS), SLOTS, grid, grid), np.float32)
    valid = np.zeros((len(CAMERAS), SLOTS), bool)
    for c, cam in enumerate(CAMERAS):
        for s, name in enumerate(names):
            m = pooled_mask(obs.frames[cam].segmentation, obs.seg_ids[name], grid)
            if m.sum() > MIN_AREA:
                masks[c, s], valid[c, s] = m / m.sum(), True
    return masks, valid


class FrameMasks:
    """Live per-frame masks of one episode: ``add(obs)`` at every recorded frame."""

    def __init__(self, ins, grid: int = 32):
        self.names, self.grid = slot_names(ins), grid
        self.maps: list[np.ndarray] = []
        self.index: list[np.ndarray] = []

    def add(self, obs, handling: str | None = None) -> None:
        """Masks of one frame; ``handling``: the cube the expert handles now (slot 0)."""
        names = self.names if handling is None else [handling, *self.names[1:]]
        masks, valid = observation_masks(obs, names, self.grid)
        row = np.full(valid.shape, -1, np.int32)
        for c, s in zip(*np.nonzero(valid)):
            row[c, s] = len(self.maps)
            self.maps.append(masks[c, s].astype(np.float16))
        self.index.append(row)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        maps = np.stack(self.maps) if self.maps else np.zeros((0, self.grid, self.grid), np.float16)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, maps=maps, index=np.stack(self.index))
        os.replace(tmp, path)


def part_path(root: Path, skill: str, seed: int, fork: int | None = None) -> Path:
    """Where the live masks of the episode of ``skill`` at ``seed`` (or of its snippet forked
    before query ``fork``) wait to be joined."""
    tail = "" if fork is None else f"_fork{fork:03d}"
    return Path(root) / PARTS_DIR / f"{skill}_{seed:07d}{tail}.npz"


def _sources(root: Path) -> dict[int, dict]:
    """Dataset episode index -> its recording's extras (skill, seed, ...)."""
    from corevla.data import read_sources
    from corevla.data.schema import SOURCES_PATH

    by_episode = read_sources(root)
    if by_episode is None:
        raise FileNotFoundError(f"{root / SOURCES_PATH} not found: masks need a dataset written by `corevla data langswitch`")
    return by_episode


def join_frame_masks(dataset: str | Path, out: str | Path) -> Path | None:
    """Join the live per-frame masks of every episode of ``dataset`` into one file in
    dataset order; None (nothing written) if some episode was recorded without them."""
    from corevla.data import load_dataset

    root = Path(dataset)
    by_episode = _sources(root)
    ds = load_dataset(root, keys=["action"], progress=False)
    src = [by_episode[int(i)] for i in ds.episode_index]
    paths = [part_path(root, e["skill"], int(e["seed"]), e.get("fork_query")) for e in src]
    if not all(p.exists() for p in paths):
        return None
    parts, lengths = [], []
    for j, p in enumerate(paths):
        d = np.load(p)
        n = int(ds.episode_to[j] - ds.episode_from[j])
        if len(d["index"]) != n:
            raise ValueError(f"{p}: masks of {len(d['index'])} frames, episode {ds.episode_index[j]} has {n}; "
                             "delete the part and record the episode again")
        parts.append((d["maps"], d["index"]))
        lengths.append(n)
    maps, index = join_mask_rows(parts, lengths)
    out = Path(out)
    np.savez_compressed(out, format="frames", maps=maps, index=index.astype(np.int32),
                        episode_index=ds.episode_index, episode_length=np.array(lengths), cameras=np.array(CAMERAS))
    return out


def write_object_masks(dataset: str | Path, out: str | Path | None = None, progress: bool = True) -> Path:
    """``DIR/object_masks.npz``: the live per-frame masks if every episode has them, else
    (a clean dataset recorded without them) from each seed's reset scene."""
    out = Path(out) if out is not None else Path(dataset) / MASKS_FILE
    return join_frame_masks(dataset, out) or record_object_masks(dataset, out, progress=progress)


def record_object_masks(dataset: str | Path, out: str | Path, grid: int = 32, progress: bool = True) -> Path:
    """Reset every demonstration's scene and write the masks of the objects its instruction
    names to ``out`` (clean demonstrations only: a takeover episode starts elsewhere)."""
    from corevla.data import load_dataset
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import draw_instructions

    root = Path(dataset)
    by_episode = _sources(root)
    ds = load_dataset(root, keys=["action"], progress=False)
    sources = [by_episode[int(i)] for i in ds.episode_index]
    taken = [int(i) for i, src in zip(ds.episode_index, sources) if "takeover_query" in src or "fork_query" in src]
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
            masks[j], valid[j] = observation_masks(env.observe(with_frames=True), slot_names(ins), grid)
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
