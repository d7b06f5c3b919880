"""Training frames for minivla: from a LeRobot v3 dataset or an in-memory dict.

Accepted sources:
- a dataset directory: only ``observation.state``, ``action`` and the episode table are
  loaded (:func:`corevla.data.load_dataset`); the camera columns
  ``observation.images.<camera>`` are streamed episode by episode (``iter_episodes``)
  when the frozen vision features are cached, so the images never sit in memory at once;
- an already loaded ``corevla.data.LoadedDataset`` with those columns;
- a dict of arrays (tests, other tools)::

      {"images": {"base": [N,H,W,3] uint8, "wrist": [N,H,W,3] uint8},
       "state": [N,7], "action": [N,7], "episode_index": [N] int,
       "tasks": {episode_index: instruction} or a list indexed by episode_index}

  Frames of one episode must be contiguous and in time order.

The chunk target of frame i is actions i .. i+H-1 of its episode, padded with the
episode's last action (the robot holds its final target). A fork snippet cut off at its
length (demos.py) did not end there: training draws only its frames with a whole chunk
(``TrainingFrames.fork_snippets``, ``train.batch_pool``), and may skip its first frames
(``TrainConfig.snippet_skip``).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np


@dataclass(frozen=True)
class TrainingFrames:
    images: dict[str, np.ndarray] | None  # camera -> [N, H, W, 3] uint8; None: stream from root
    state: np.ndarray  # [N, S] float32
    action: np.ndarray  # [N, A] float32
    episode_from: np.ndarray  # [E] first row of each episode
    episode_to: np.ndarray  # [E] one past its last row
    episode_task: list[str]  # [E] instruction of each episode
    image_hw: dict[str, tuple[int, int]]  # camera -> (height, width)
    root: Path | None = None  # dataset directory when images are streamed
    episode_index: np.ndarray | None = None  # [E] dataset episode indices (streamed sets)
    parts_fingerprint: str | None = None  # set by concat_frames: the hash of its parts' fingerprints

    @property
    def num_frames(self) -> int:
        return int(self.state.shape[0])

    def iter_images(self, keys: tuple[str, ...], batch: int):
        """Yield (row_from, row_to, {camera: [n, H, W, 3] uint8}) over all frames in order."""
        if self.images is not None:
            for a in range(0, self.num_frames, batch):
                b = min(self.num_frames, a + batch)
                yield a, b, {k: self.images[k][a:b] for k in keys}
            return
        from corevla.data import iter_episodes

        cols = [f"observation.images.{k}" for k in keys]
        for j, (i, _, ep) in enumerate(iter_episodes(self.root, keys=cols)):
            a, b = int(self.episode_from[j]), int(self.episode_to[j])
            if i != int(self.episode_index[j]) or len(ep[cols[0]]) != b - a:
                raise ValueError(f"{self.root}: episode {i} changed while training read it; rerun")
            for c in range(a, b, batch):
                d = min(b, c + batch)
                yield c, d, {k: ep[col][c - a : d - a] for k, col in zip(keys, cols)}

    def chunk_index(self, horizon: int) -> np.ndarray:
        """[N, H] row of the action at chunk step j of frame i, clipped to its episode's end."""
        idx = np.empty((self.num_frames, horizon), dtype=np.int64)
        steps = np.arange(horizon, dtype=np.int64)
        for a, b in zip(self.episode_from, self.episode_to):
            rows = np.arange(a, b, dtype=np.int64)
            idx[a:b] = np.minimum(rows[:, None] + steps[None, :], b - 1)
        return idx

    def subgoal_deltas(self, horizons: tuple[int, ...]) -> np.ndarray:
        """[N, len(horizons) * S] state h frames ahead minus the state now (clipped to the
        episode's last frame), for the auxiliary subgoal loss."""
        out = np.zeros((self.num_frames, len(horizons) * self.state.shape[1]), dtype=np.float32)
        s = self.state.shape[1]
        for a, b in zip(self.episode_from, self.episode_to):
            rows = np.arange(a, b)
            for j, h in enumerate(horizons):
                out[a:b, j * s:(j + 1) * s] = self.state[np.minimum(rows + h, b - 1)] - self.state[a:b]
        return out

    def fork_snippets(self) -> tuple[np.ndarray, np.ndarray]:
        """([E] bool, [E] bool): the episodes that are fork snippets (``corevla data
        --fork-every``), and those of them cut off at their ``fork_length`` (a snippet that
        ended sooner, the task done, is not cut), read from the dataset's sources file. All
        False for in-memory data."""
        from corevla.data import read_sources

        snip, cut = np.zeros(len(self.episode_from), bool), np.zeros(len(self.episode_from), bool)
        extra = None if self.root is None or self.episode_index is None else read_sources(self.root)
        if extra is None:
            return snip, cut
        for j, (i, a, b) in enumerate(zip(self.episode_index, self.episode_from, self.episode_to)):
            e = extra.get(int(i), {})
            snip[j] = "fork_query" in e
            cut[j] = snip[j] and b - a >= int(e.get("fork_length", -1))
        return snip, cut

    def frame_tasks(self) -> tuple[list[str], np.ndarray]:
        """Unique instructions (sorted) and the task id [N] of every frame."""
        tasks = sorted(set(self.episode_task))
        tid = {t: i for i, t in enumerate(tasks)}
        out = np.empty(self.num_frames, dtype=np.int64)
        for a, b, t in zip(self.episode_from, self.episode_to, self.episode_task):
            out[a:b] = tid[t]
        return tasks, out

    def fingerprint(self) -> str:
        """Hash of what training reads (detects a changed dataset on resume): the vectors,
        episodes and tasks, plus the image bytes (in memory) or, for a dataset directory,
        info.json and the name and size of every data/video file."""
        if self.parts_fingerprint is not None:
            return self.parts_fingerprint
        h = hashlib.blake2b(digest_size=12)
        if self.images is not None:
            for k in sorted(self.images):
                h.update(k.encode())
                h.update(np.ascontiguousarray(self.images[k]).data)
        else:
            h.update((self.root / "meta" / "info.json").read_bytes())
            for sub in ("data", "videos"):
                for f in sorted((self.root / sub).rglob("*")):
                    if f.is_file():
                        h.update(f"{f.relative_to(self.root).as_posix()}:{f.stat().st_size};".encode())
        for arr in (self.state, self.action, self.episode_from, self.episode_to):
            h.update(np.ascontiguousarray(arr).data)
        h.update("\x00".join(self.episode_task).encode())
        return h.hexdigest()


def concat_frames(parts: list[TrainingFrames], fingerprints: list[str] | None = None) -> TrainingFrames:
    """The frames of several sources, one after the other (episodes keep their order).

    The result holds no images (each source's frozen features are cached separately and
    concatenated the same way); its fingerprint hashes the parts' fingerprints in order
    (pass ``fingerprints`` when they are already computed)."""
    if not parts:
        raise ValueError("no training sources given")
    hw = parts[0].image_hw
    for q in parts[1:]:
        if q.image_hw != hw or q.state.shape[1] != parts[0].state.shape[1] or q.action.shape[1] != parts[0].action.shape[1]:
            raise ValueError(f"training sources disagree: images {hw} vs {q.image_hw}, state/action dims "
                             f"{parts[0].state.shape[1]}/{parts[0].action.shape[1]} vs {q.state.shape[1]}/{q.action.shape[1]}")
    offsets = np.cumsum([0] + [q.num_frames for q in parts])
    h = hashlib.blake2b(digest_size=12)
    for f in fingerprints or [q.fingerprint() for q in parts]:
        h.update(f.encode() + b";")
    return TrainingFrames(
        images=None,
        state=np.concatenate([q.state for q in parts]),
        action=np.concatenate([q.action for q in parts]),
        episode_from=np.concatenate([q.episode_from + o for q, o in zip(parts, offsets)]),
        episode_to=np.concatenate([q.episode_to + o for q, o in zip(parts, offsets)]),
        episode_task=[t for q in parts for t in q.episode_task],
        image_hw=hw,
        parts_fingerprint=h.hexdigest(),
    )


def load_training_frames(source: Any, image_keys: tuple[str, ...], progress: bool = True) -> TrainingFrames:
    """Build :class:`TrainingFrames` from a dataset path, a LoadedDataset or a dict."""
    if isinstance(source, (str, os.PathLike)):
        return _from_directory(Path(source), image_keys, progress)
    if isinstance(source, Mapping):
        return _from_dict(source, image_keys)
    if hasattr(source, "frames") and hasattr(source, "episode_from"):
        return _from_loaded(source, image_keys)
    raise TypeError(
        f"cannot read training frames from {type(source).__name__}: pass a LeRobot v3 dataset directory, "
        "a corevla.data.LoadedDataset, or a dict of arrays (see corevla.policy.minivla.data)"
    )


def _from_directory(root: Path, image_keys, progress: bool) -> TrainingFrames:
    from corevla.data import load_dataset

    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"{root} is not a LeRobot v3 dataset (no meta/info.json); record one with "
            "`corevla data langswitch --out DIR`"
        )
    cams = [f"observation.images.{k}" for k in image_keys]
    try:
        ds = load_dataset(root, keys=["observation.state", "action"], progress=progress)
    except KeyError as e:
        raise ValueError(f"dataset {root} lacks a column minivla needs ({e})") from e
    feats = ds.info.get("features", {})
    missing = [c for c in cams if c not in feats]
    if missing:
        raise ValueError(f"dataset {root} lacks camera columns {missing}; minivla needs {cams}")
    hw = {k: tuple(int(v) for v in feats[c]["shape"][:2]) for k, c in zip(image_keys, cams)}
    return _checked(
        None, ds.frames["observation.state"], ds.frames["action"], np.asarray(ds.episode_from, dtype=np.int64),
        np.asarray(ds.episode_to, dtype=np.int64), list(ds.episode_task), hw=hw, root=root,
        episode_index=np.asarray(ds.episode_index, dtype=np.int64),
    )


def _from_loaded(ds, image_keys) -> TrainingFrames:
    f = ds.frames
    need = [f"observation.images.{k}" for k in image_keys] + ["observation.state", "action"]
    missing = [k for k in need if k not in f]
    if missing:
        raise ValueError(f"dataset lacks columns {missing}; minivla needs {need}")
    return _checked(
        {k: f[f"observation.images.{k}"] for k in image_keys},
        f["observation.state"],
        f["action"],
        np.asarray(ds.episode_from, dtype=np.int64),
        np.asarray(ds.episode_to, dtype=np.int64),
        list(ds.episode_task),
    )


def _from_dict(d: Mapping, image_keys) -> TrainingFrames:
    need = ("images", "state", "action", "episode_index", "tasks")
    missing = [k for k in need if k not in d]
    if missing:
        raise ValueError(f"training dict lacks {missing}; it needs keys {list(need)}")
    imgs = d["images"]
    absent = [k for k in image_keys if k not in imgs]
    if absent:
        raise ValueError(f"training dict lacks images {absent}; it has {sorted(imgs)}")
    ep = np.asarray(d["episode_index"]).reshape(-1)
    if ep.size == 0:
        raise ValueError("the training set is empty")
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    ends = np.r_[starts[1:], ep.size]
    ids = ep[starts]
    if len(set(ids.tolist())) != len(ids):
        raise ValueError("frames of each episode must be contiguous (sort the frames by episode, then time)")
    tasks = d["tasks"]
    try:
        ep_task = [str(tasks[int(i)]) for i in ids]
    except (KeyError, IndexError) as e:
        raise ValueError(f"no task string for episode {e}; 'tasks' maps episode_index -> instruction") from e
    return _checked({k: imgs[k] for k in image_keys}, d["state"], d["action"], starts, ends, ep_task)


def _checked(images, state, action, ep_from, ep_to, ep_task, hw=None, root=None, episode_index=None) -> TrainingFrames:
    state = np.asarray(state, dtype=np.float32)
    action = np.asarray(action, dtype=np.float32)
    n = state.shape[0]
    if state.ndim != 2 or action.ndim != 2 or action.shape[0] != n:
        raise ValueError(f"state and action must be [N, D] with the same N, got {state.shape} and {action.shape}")
    if not (np.isfinite(state).all() and np.isfinite(action).all()):
        raise ValueError("state or action contains NaN or inf")
    out_imgs = None
    if images is not None:
        out_imgs, hw = {}, {}
        for k, im in images.items():
            im = np.asarray(im)
            if im.dtype != np.uint8 or im.ndim != 4 or im.shape[0] != n or im.shape[-1] != 3:
                raise ValueError(f"images[{k!r}] must be [N={n}, H, W, 3] uint8, got {im.dtype} {im.shape}")
            out_imgs[k] = im
            hw[k] = tuple(im.shape[1:3])
    if len(ep_from) != len(ep_to) or len(ep_task) != len(ep_from):
        raise ValueError("episode ranges and tasks disagree in length")
    if len(ep_from) == 0 or ep_from[0] != 0 or ep_to[-1] != n or np.any(ep_from[1:] != ep_to[:-1]) or np.any(ep_to <= ep_from):
        raise ValueError("episodes must be non-empty contiguous row ranges covering all frames")
    return TrainingFrames(
        out_imgs, state, action, np.asarray(ep_from), np.asarray(ep_to), list(ep_task), hw, root, episode_index
    )
