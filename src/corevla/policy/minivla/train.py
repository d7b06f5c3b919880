"""Train minivla on CPU: ``corevla train --data DIR --out CKPT`` (issue 3).

The frozen encoders' outputs are computed once per frame and instruction and cached
(``CKPT/cache/``), so a training step only runs the small trainable prefix and action
expert. Training minimises the flow-matching loss (see modeling.py) with AdamW, linear
warm-up and cosine decay. Every ``ckpt_every`` steps and at the end the checkpoint
directory is rewritten atomically (``model.safetensors`` + ``train_state.pt``); running
the same command again resumes from it, and a resumed run gives bit-identical weights to
an uninterrupted one (same data, config and total steps, same torch thread count).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from corevla.data.schema import MASKS_FILE, join_mask_rows
from corevla.policy.minivla.configuration import MiniVLAConfig, TrainConfig, parse_drop, parse_weight
from corevla.policy.minivla.data import TrainingFrames, concat_frames, load_training_frames
from corevla.policy.minivla.encoders import colour_channels
from corevla.policy.minivla.modeling import MiniVLA, sample_flow_time
from corevla.policy.minivla.normalization import Normalizer
from corevla.policy.minivla.policy import encoders_for
from corevla.policy.minivla.weights import (
    TRAIN_STATE_FILE,
    WEIGHTS_FILE,
    load_train_state,
    load_weights,
    save_train_state,
    save_weights,
)

# Config fields that may change when a run is resumed (they do not change the maths
# of the steps already taken; a changed `steps` changes the cosine schedule from there on).
_RESUMABLE_CHANGES = {"steps", "ckpt_every", "log_every", "feature_batch"}


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to cfg.lr, then cosine decay to cfg.min_lr_frac * cfg.lr at cfg.steps."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    frac = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.lr * (cfg.min_lr_frac + (1 - cfg.min_lr_frac) * 0.5 * (1 + math.cos(math.pi * frac)))


def _per_frame_cache(
    frames: TrainingFrames, cfg: MiniVLAConfig, path: Path, batch: int, progress: bool, desc: str,
    dtype, dim: int, encode,
) -> np.ndarray:
    """Memory-mapped [N, n_cam, G, dim] array of ``encode(images [n_cam*b, H, W, 3] uint8)
    -> [n_cam*b, G, dim]`` over every frame, cached at ``path``. An interrupted computation
    leaves only a temporary file and starts over."""
    if path.exists():
        arr = np.load(path, mmap_mode="r")
        if arr.shape[0] == frames.num_frames:
            return arr
    path.parent.mkdir(parents=True, exist_ok=True)
    n, n_cam, g = frames.num_frames, len(cfg.image_keys), cfg.vision_grid**2
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=(n, n_cam, g, dim))
    bar = tqdm(total=n, desc=desc, unit="frame", disable=not progress)
    with torch.inference_mode():
        for a, b, imgs in frames.iter_images(tuple(cfg.image_keys), batch):
            stacked = np.concatenate([imgs[k] for k in cfg.image_keys])  # [n_cam*(b-a), H, W, 3]
            tokens = encode(torch.from_numpy(np.ascontiguousarray(stacked)))  # [n_cam*(b-a), G, dim]
            out[a:b] = tokens.view(n_cam, b - a, g, -1).transpose(0, 1).numpy().astype(dtype)
            bar.update(b - a)
    bar.close()
    out.flush()
    del out
    os.replace(tmp, path)
    return np.load(path, mmap_mode="r")


def _cache_key(parts: list) -> str:
    return hashlib.blake2b(json.dumps(parts).encode(), digest_size=10).hexdigest()


def vision_feature_cache(
    frames: TrainingFrames, cfg: MiniVLAConfig, cache_dir: Path, batch: int, progress: bool = True,
    fingerprint: str | None = None,
) -> np.ndarray:
    """Frozen EfficientNet tokens of every frame, [N, n_cam, G, C] float16, cached on disk
    under a name hashing the frames and the encoder settings."""
    vis, _ = encoders_for(cfg)
    key = _cache_key([fingerprint or frames.fingerprint(), list(cfg.image_keys), list(cfg.image_size),
                      list(cfg.vision_blocks), cfg.vision_grid])
    return _per_frame_cache(frames, cfg, cache_dir / f"vision-{key}.npy", batch, progress,
                            "frozen vision features", np.float16, vis.feature_dim, vis.features)


def colour_cache(
    frames: TrainingFrames, cfg: MiniVLAConfig, cache_dir: Path, batch: int, progress: bool = True,
    fingerprint: str | None = None,
) -> np.ndarray | None:
    """Raw colour cells of every frame, [N, n_cam, G, 3 r^2] uint8, cached beside the
    vision features (None when ``colour_cells`` = 0)."""
    if not cfg.colour_cells:
        return None
    vis, _ = encoders_for(cfg)
    key = _cache_key([fingerprint or frames.fingerprint(), list(cfg.image_keys), list(cfg.image_size),
                      cfg.vision_grid, cfg.colour_cells])
    return _per_frame_cache(frames, cfg, cache_dir / f"colour-{key}.npy", batch, progress,
                            "colour cells", np.uint8, vis.colour_dim, vis.colour_cells_u8)


def _joined(caches: list):
    """One per-frame cache array from each source's (the single one as is, no copy)."""
    if caches[0] is None:
        return None
    return caches[0] if len(caches) == 1 else np.concatenate(caches)


def named_slot0(maps: np.ndarray, index: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """``index`` with every slot-0 label dropped (-1) whose map equals another slot's map
    of the same frame and camera: in live masks slot 0 is the cube the expert handles, for
    a pyramid first the base cube it moves, which slot 1 or 2 labels as well. What is left
    labels slot 0 with the instruction's named cube, the one its first colour word names in
    every skill (``TrainConfig.keypoint_slot0 = "named"``), except while the expert sets
    another cube aside (that cube is in no other slot, so its labels stay)."""
    out = index.copy()
    flat = out.reshape(-1, out.shape[-1])
    for lo in range(0, len(flat), chunk):
        rows = flat[lo : lo + chunk]
        dup = np.zeros(len(rows), bool)
        for s in range(1, rows.shape[1]):
            both = (rows[:, 0] >= 0) & (rows[:, s] >= 0)
            i = np.nonzero(both)[0]
            if len(i):
                dup[i] |= (maps[rows[i, 0]] == maps[rows[i, s]]).reshape(len(i), -1).all(1)
        rows[dup, 0] = -1
    return out


def keypoint_mask_targets(path: str | os.PathLike, frames, mcfg: MiniVLAConfig, slot0: str = "handled") -> dict:
    """Heatmap targets of one source from its object-masks file (either format of
    envs/langswitch/object_masks.py): ``maps`` [M, S*S] float16 and ``index``
    [n_frames, n_cam, slots] int64, the row of ``maps`` of each (frame, camera, slot) or
    -1 where unlabelled. ``slot0="named"``: see ``named_slot0`` (live masks only; the
    reset-scene masks label the named cube already)."""
    d = np.load(path)
    e = len(frames.episode_from)
    n_ep = len(d["episode_index"])
    if n_ep != e or list(d["cameras"]) != list(mcfg.image_keys):
        raise ValueError(f"{path}: masks of {n_ep} episodes / cameras {list(d['cameras'])}, the data "
                         f"has {e} episodes / cameras {list(mcfg.image_keys)}; record them for this dataset")
    if frames.episode_index is not None and not np.array_equal(d["episode_index"], frames.episode_index):
        raise ValueError(f"{path}: episode indices differ from the dataset's; record the masks again")
    per_frame = "format" in d and str(d["format"]) == "frames"
    maps = d["maps"] if per_frame else d["masks"][d["valid"]]  # [M, S, S]
    slots = d["index"].shape[2] if per_frame else d["masks"].shape[2]
    if mcfg.keypoint_heads < slots:
        raise ValueError(f"object masks label {slots} cubes; the model has {mcfg.keypoint_heads} keypoint_heads")
    side = mcfg.vision_grid * mcfg.colour_cells
    if maps.shape[-1] != side:
        raise ValueError(f"{path}: {maps.shape[-1]}-pixel masks, the keypoint heatmaps are {side}")
    if per_frame:
        if not np.array_equal(d["episode_length"], frames.episode_to - frames.episode_from):
            raise ValueError(f"{path}: episode lengths differ from the dataset's; record the masks again")
        index = d["index"].astype(np.int64)
        if slot0 == "named":
            index = named_slot0(maps, index)
    else:  # one map per episode, labelled on its first ``until`` frames
        row = np.full(d["valid"].shape, -1, np.int64)
        row[d["valid"]] = np.arange(len(maps))
        ep = np.repeat(np.arange(e), frames.episode_to - frames.episode_from)
        offset = np.arange(frames.num_frames) - frames.episode_from[ep]
        until = d["until"] if d["until"].ndim == 3 else d["until"][:, :, None]  # [E, n_cam(, slots)]
        index = np.where(offset[:, None, None] < until[ep], row[ep], -1)
    return dict(maps=torch.from_numpy(maps.reshape(len(maps), -1).astype(np.float16)), index=torch.from_numpy(index))


def join_mask_targets(targets: list, sizes: list[int]) -> dict | None:
    """One target set for several sources of ``sizes`` frames in order (None: that source
    is unlabelled; None back when all are): ``corevla.data.schema.join_mask_rows``."""
    joined = join_mask_rows([None if t is None else (t["maps"].numpy(), t["index"].numpy()) for t in targets], sizes)
    if joined is None:
        return None
    return dict(maps=torch.from_numpy(joined[0]), index=torch.from_numpy(joined[1]))


def keypoint_mask_loss(heatmaps: torch.Tensor, targets: dict, idx: torch.Tensor) -> torch.Tensor:
    """Cross-entropy between the first instruction keypoints' heatmaps [B, n_cam, Q, S, S]
    and the labelled object masks of frames ``idx`` (mean over labelled maps; 0 if none)."""
    row = targets["index"][idx]  # [B, n_cam, slots]
    logp = heatmaps[:, :, : row.shape[-1]].flatten(3).log_softmax(dim=-1)
    ce = -(targets["maps"][row.clamp_min(0)].to(logp.dtype) * logp).sum(-1)  # [B, n_cam, slots]
    w = (row >= 0).to(ce.dtype)
    return (ce * w).sum() / w.sum().clamp_min(1.0)


def _check_source(i: int, n: int, field: str, spec: str) -> None:
    """A TrainConfig "SOURCE=..." entry must name one of the ``n`` --data sources."""
    if i >= n:
        raise ValueError(f"{field} entry {spec!r} names source {i}, but there are {n} --data sources (0-{n - 1})")


def batch_pool(parts: list[TrainingFrames], drop_episodes: tuple[str, ...], horizon: int | None = None,
               snippet_skip: int = 0) -> np.ndarray:
    """Rows of the joined sources that batches are drawn from: every frame, less the
    episodes that ``drop_episodes`` ("SOURCE=REGEX", TrainConfig) leaves out; given the
    chunk ``horizon``, less the last ``horizon - 1`` frames of each fork snippet cut off at
    its length (their padded targets would teach the arm to stop where the expert went on);
    and less the first ``snippet_skip`` frames of every fork snippet (TrainConfig)."""
    keep = np.ones(sum(q.num_frames for q in parts), bool)
    offsets = np.cumsum([0] + [q.num_frames for q in parts])
    if horizon is not None or snippet_skip:
        for q, o in zip(parts, offsets):
            snip, cut = q.fork_snippets()
            for a, b, c in zip(q.episode_from[snip], q.episode_to[snip], cut[snip]):
                last = max(a + 1, b - horizon + 1) if c and horizon is not None else b  # one past the last kept
                keep[o + a : o + min(a + snippet_skip, last - 1)] = False
                keep[o + last : o + b] = False
    for spec in drop_episodes:
        i, rx = parse_drop(spec)
        _check_source(i, len(parts), "drop_episodes", spec)
        for a, b, task in zip(parts[i].episode_from, parts[i].episode_to, parts[i].episode_task):
            if rx.search(task):
                keep[offsets[i] + a : offsets[i] + b] = False
    if not keep.any():
        raise ValueError(f"drop_episodes {list(drop_episodes)} leaves no frame to train on")
    return np.flatnonzero(keep)


def batch_weights(parts: list[TrainingFrames], pool: np.ndarray,
                  source_weights: tuple[str, ...]) -> tuple[torch.Tensor | None, list[float]]:
    """Draw weights of the ``pool`` rows under ``source_weights`` ("SOURCE=W", TrainConfig)
    and each source's expected share of the batches. No weights: None (uniform draws, the
    random stream of every earlier run)."""
    offsets = np.cumsum([0] + [q.num_frames for q in parts])
    src = np.searchsorted(offsets, pool, side="right") - 1  # the source of each pool row
    w = np.ones(len(parts))
    for spec in source_weights:
        i, weight = parse_weight(spec)
        _check_source(i, len(parts), "source_weights", spec)
        w[i] = weight
    mass = w * np.bincount(src, minlength=len(parts))
    share = [round(float(m / mass.sum()), 4) for m in mass]
    return (torch.from_numpy(w[src]) if source_weights else None), share


def _check_resume(state: dict, cfg: TrainConfig, fingerprint: str, out: Path) -> None:
    old = TrainConfig.from_dict(state["config"]).to_dict()
    new = cfg.to_dict()
    diff = sorted(k for k in new if k not in _RESUMABLE_CHANGES and old.get(k) != new.get(k))
    if diff:
        raise ValueError(
            f"{out} holds a run with different settings ({', '.join(diff)}); resume with the same settings, "
            "pass --no-resume to start over in that directory, or choose another --out"
        )
    if state["data_fingerprint"] != fingerprint:
        raise ValueError(
            f"{out} was trained on different data (fingerprint {state['data_fingerprint']} != {fingerprint}); "
            "use the same --data, or --no-resume / another --out"
        )


def train(
    data: Any,
    out: str | os.PathLike,
    steps: int | None = None,
    *,
    config: TrainConfig | None = None,
    stop_after: int | None = None,
    resume: bool = True,
    progress: bool = True,
    init_from: str | os.PathLike | None = None,
    object_masks: str | os.PathLike | list | None = None,
) -> dict:
    """Train minivla on ``data`` into the checkpoint directory ``out``.

    data: a LeRobot v3 dataset directory, a ``LoadedDataset`` or a dict of arrays (see
    data.py), or a list of them (e.g. demonstrations + takeover episodes), trained on as
    one set. steps: total optimiser steps (overrides config.steps). stop_after: stop this
    invocation once the global step reaches it (time-sliced training; rerun to continue).
    resume: continue from ``out`` if it holds a checkpoint (default), else start over.
    init_from: a fresh run starts from this checkpoint's tensors where names and shapes
    match (e.g. after adding a head); ignored when resuming.
    object_masks: masks of the instructed cubes and goals (envs/langswitch/object_masks.py);
    adds a cross-entropy between them and the instruction keypoints' heatmaps, weight
    ``keypoint_mask_weight`` (training-only supervision; inference never sees them). One
    file labels the first source; a list gives one per source (None: unlabelled).
    Returns a summary: step, steps, losses [(step, loss)], seconds, paths.
    """
    cfg = config or TrainConfig()
    if steps is not None:
        cfg = replace(cfg, steps=int(steps))
    mcfg = cfg.model
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    sources = list(data) if isinstance(data, (list, tuple)) else [data]
    parts = [load_training_frames(d, tuple(mcfg.image_keys), progress=progress) for d in sources]
    part_fp = [q.fingerprint() for q in parts]  # each source's, for its feature caches
    frames = parts[0] if len(parts) == 1 else concat_frames(parts, part_fp)
    for k in mcfg.image_keys:
        if tuple(frames.image_hw[k]) != tuple(mcfg.image_size):
            raise ValueError(
                f"camera {k!r} frames are {frames.image_hw[k]}, the model expects {mcfg.image_size}; "
                "record the data at the policy resolution or change MiniVLAConfig.image_size"
            )
    if frames.state.shape[1] != mcfg.state_dim or frames.action.shape[1] != mcfg.action_dim:
        raise ValueError(
            f"data has state dim {frames.state.shape[1]} and action dim {frames.action.shape[1]}, the model "
            f"expects {mcfg.state_dim} and {mcfg.action_dim}"
        )
    fingerprint = part_fp[0] if len(parts) == 1 else frames.fingerprint()

    state_path, weights_file = out / TRAIN_STATE_FILE, out / WEIGHTS_FILE
    resumed = None
    if resume and state_path.exists() and weights_file.exists():
        resumed = load_train_state(state_path)
        _check_resume(resumed, cfg, fingerprint, out)

    # ---- frozen features (cached) and training targets
    pool = batch_pool(parts, cfg.drop_episodes, mcfg.chunk_length, cfg.snippet_skip)
    draw_w, share = batch_weights(parts, pool, cfg.source_weights)
    if len(parts) > 1:  # a fact of the run, printed with or without the bars
        print("batch share per source: " + ", ".join(f"{i}: {100 * x:.1f} %" for i, x in enumerate(share)))
    chunk_idx = frames.chunk_index(mcfg.chunk_length)
    norm = Normalizer.fit(frames.state[pool], frames.action, chunk_idx[pool], mcfg.relative_dims)
    vis_feats = _joined([vision_feature_cache(q, mcfg, out / "cache", cfg.feature_batch, progress, f)
                         for q, f in zip(parts, part_fp)])
    col_cells = _joined([colour_cache(q, mcfg, out / "cache", 256, progress, f) for q, f in zip(parts, part_fp)])
    vision_dim = vis_feats.shape[-1] + (0 if col_cells is None else col_cells.shape[-1])
    _, text_enc = encoders_for(mcfg)
    tasks, task_id = frames.frame_tasks()
    text_feats, text_mask = text_enc.batch(tasks)
    state_t = torch.from_numpy(frames.state)
    state_n = norm.normalize_state(state_t)
    targets = norm.chunk_to_target(torch.from_numpy(frames.action)[torch.from_numpy(chunk_idx)], state_t)
    task_id_t = torch.from_numpy(task_id)
    subgoal = None
    if mcfg.subgoal_horizons:
        sg = frames.subgoal_deltas(tuple(mcfg.subgoal_horizons))
        subgoal = torch.from_numpy((sg - sg.mean(0)) / np.maximum(sg.std(0), 1e-3))

    masks = None
    if object_masks is not None:
        files = list(object_masks) if isinstance(object_masks, (list, tuple)) else [object_masks]
        if len(files) > len(parts) or (len(files) > 1 and len(files) != len(parts)):
            raise ValueError(f"{len(files)} object-mask files for {len(parts)} data sources: give one file (it "
                             "labels the first source) or one per source (None / '-' for an unlabelled one)")
        files += [None] * (len(parts) - len(files))
        per_source = [None if f is None else keypoint_mask_targets(f, q, mcfg, cfg.keypoint_slot0) for f, q in zip(files, parts)]
        masks = join_mask_targets(per_source, [q.num_frames for q in parts])

    # ---- model, optimiser, random stream
    model = MiniVLA(mcfg, vision_dim, seed=cfg.seed)
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and not n.endswith("_pos")]
    no_decay = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and not n.endswith("_pos"))]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr, betas=(0.9, 0.95), foreach=False,
    )
    gen = torch.Generator().manual_seed(cfg.seed + 1)  # batches, flow noise and flow times
    step, losses, seconds = 0, [], 0.0
    if resumed is None and init_from is not None:  # warm start: every tensor whose name and shape match
        _, init_sd, _, _, _ = load_weights(init_from)
        own = model.state_dict()
        match = {k: v for k, v in init_sd.items() if k in own and own[k].shape == v.shape}
        model.load_state_dict(match, strict=False)
        print(f"initialised {len(match)}/{len(own)} tensors from {init_from}")
    if resumed is not None:
        _, model_sd, _, _, _ = load_weights(weights_file)
        model.load_state_dict(model_sd, strict=True)
        opt.load_state_dict(resumed["optimizer"])
        gen.set_state(resumed["rng"])
        step = int(resumed["step"])
        losses = [(int(s), float(v)) for s, v in resumed["losses"]]
        seconds = float(resumed.get("seconds", 0.0))

    end = cfg.steps if stop_after is None else min(cfg.steps, int(stop_after))

    def checkpoint(at: int, run_seconds: float) -> None:
        info = {
            "step": at,
            "steps": cfg.steps,
            "train_seconds": round(run_seconds, 1),
            "frames": frames.num_frames,
            "episodes": len(frames.episode_task),
            "frames_trained_on": int(len(pool)),
            "source_share": share,
            "tasks": len(tasks),
            "data_fingerprint": fingerprint,
            "seed": cfg.seed,
            "last_loss": losses[-1][1] if losses else None,
        }
        save_weights(weights_file, model, norm, mcfg, info)
        save_train_state(
            state_path,
            {
                "config": cfg.to_dict(),
                "data_fingerprint": fingerprint,
                "step": at,
                "optimizer": opt.state_dict(),
                "rng": gen.get_state(),
                "losses": [[s, v] for s, v in losses],
                "seconds": run_seconds,
            },
        )
        (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n")

    model.train()
    pool_t = torch.from_numpy(pool)
    t_loop = time.perf_counter()
    bar = tqdm(total=end, initial=min(step, end), desc="train minivla", unit="step", disable=not progress)
    window: list[float] = []
    while step < end:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        if draw_w is None:
            idx = pool_t[torch.randint(len(pool_t), (cfg.batch_size,), generator=gen)]
        else:
            idx = pool_t[torch.multinomial(draw_w, cfg.batch_size, replacement=True, generator=gen)]
        noise = torch.randn(cfg.batch_size, mcfg.chunk_length, mcfg.action_dim, generator=gen)
        tau = sample_flow_time(cfg.batch_size, mcfg.time_beta_alpha, gen)
        vis = torch.from_numpy(np.asarray(vis_feats[idx.numpy()], dtype=np.float32))
        if col_cells is not None:
            vis = torch.cat([vis, colour_channels(torch.from_numpy(np.asarray(col_cells[idx.numpy()])))], dim=-1)
        tid = task_id_t[idx]
        prefix, bias, aux = model.embed_prefix(vis, text_feats[tid], text_mask[tid], state_n[idx], with_aux=True)
        kp = aux.get("keypoints")
        loss = model.flow_matching_loss(prefix, bias, targets[idx], noise, tau)
        if masks is not None:
            loss = loss + cfg.keypoint_mask_weight * keypoint_mask_loss(aux["heatmaps"], masks, idx)
        if subgoal is not None:
            mse = torch.nn.functional.mse_loss
            loss = loss + mcfg.subgoal_weight * mse(model.subgoal(prefix), subgoal[idx])
            if hasattr(model, "keypoint_subgoal_head"):
                loss = loss + mcfg.subgoal_weight * mse(model.keypoint_subgoal(kp, state_n[idx]), subgoal[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip, foreach=False)
        opt.step()
        step += 1
        lv = float(loss.detach())
        losses.append((step, lv))
        window.append(lv)
        if step % cfg.log_every == 0 or step == end:
            bar.set_postfix(loss=f"{np.mean(window):.4f}", lr=f"{lr_at(step - 1, cfg):.2e}")
            window = []
        bar.update(1)
        if step % cfg.ckpt_every == 0 or step == end:
            checkpoint(step, seconds + time.perf_counter() - t_loop)
    bar.close()
    return {
        "step": step,
        "steps": cfg.steps,
        "losses": losses,
        "seconds": seconds + time.perf_counter() - t_loop,
        "wall_seconds": time.perf_counter() - t_start,
        "weights": str(weights_file),
        "train_state": str(state_path),
    }


def build_parser() -> argparse.ArgumentParser:
    d = TrainConfig()
    m = d.model
    ap = argparse.ArgumentParser(
        prog="corevla train",
        description="Train minivla (pi0-style VLA with a flow-matching action expert) on CPU. "
        "Rerunning the same command resumes from the checkpoint in --out.",
    )
    ap.add_argument("--data", required=True, nargs="+",
                    help="LeRobot v3 dataset directory (corevla data langswitch --out); several are trained on as one set")
    ap.add_argument("--out", required=True, help="checkpoint directory (model.safetensors, train_state.pt, cache/)")
    ap.add_argument("--steps", type=int, default=d.steps, help=f"total optimiser steps (default {d.steps})")
    ap.add_argument("--batch-size", type=int, default=d.batch_size)
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--ckpt-every", type=int, default=d.ckpt_every)
    ap.add_argument("--threads", type=int, default=d.threads, help="torch threads (default 1)")
    ap.add_argument("--stop-after", type=int, default=None, help="stop at this global step (rerun to continue)")
    ap.add_argument("--no-resume", action="store_true", help="start over even if --out holds a checkpoint")
    ap.add_argument("--chunk-length", type=int, default=m.chunk_length, help="H, actions per chunk")
    ap.add_argument("--executed-steps", type=int, default=m.executed_steps, help="N, executed per query")
    ap.add_argument("--euler-steps", type=int, default=m.euler_steps)
    ap.add_argument("--vision-grid", type=int, default=m.vision_grid, help="vision tokens per camera: grid x grid")
    ap.add_argument("--keypoint-heads", type=int, default=m.keypoint_heads,
                    help="instruction-conditioned keypoints per camera (0 = off)")
    ap.add_argument("--keypoint-static", type=int, default=m.keypoint_static, help="learned keypoints per camera")
    ap.add_argument("--object-masks", nargs="+", default=None, metavar="MASKS",
                    help="masks of the instructed cubes and goals (`corevla data langswitch --object-masks`) "
                    "that supervise the keypoints: one file (labels the first --data source), one per source "
                    "('-' = none), or 'auto' (each source's DIR/object_masks.npz where it exists)")
    ap.add_argument("--keypoint-mask-weight", type=float, default=d.keypoint_mask_weight)
    ap.add_argument("--keypoint-slot0", choices=("handled", "named"), default=d.keypoint_slot0,
                    help="what slot 0 of live object masks labels: the cube the expert handles at each frame "
                    "(default; a pyramid's base first) or only the instruction's named cube")
    ap.add_argument("--drop", nargs="+", default=[], metavar="DIR=REGEX",
                    help="leave out the episodes of --data source DIR whose instruction matches REGEX "
                    "(Python re.search), e.g. after the expert's rule for a skill changed: "
                    "'W/demos40=^(stack|build) ' (the frames stay in the feature caches)")
    ap.add_argument("--source-weight", nargs="+", default=[], metavar="DIR=W",
                    help="draw each frame of --data source DIR W times as often as a frame of an unweighted "
                    "source (as if it were repeated W times), e.g. 'W/demos40x=2' so that many stack recordings "
                    "do not crowd out the other skills; the shares are printed at the start")
    ap.add_argument("--snippet-skip", type=int, default=d.snippet_skip, metavar="N",
                    help="leave the first N frames of every fork snippet out of the batches (the expert's "
                    "re-planned trajectory starts from rest there; default 0)")
    ap.add_argument("--init-from", default=None,
                    help="start a fresh run from this checkpoint's matching tensors (warm start)")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def _mask_files(values: list[str] | None, data: list[str]) -> list | None:
    """--object-masks values as train()'s list (see build_parser)."""
    if values is None:
        return None
    if values == ["auto"]:
        found = [str(Path(d) / MASKS_FILE) if (Path(d) / MASKS_FILE).is_file() else None for d in data]
        if not any(found):
            raise ValueError(f"--object-masks auto: no {MASKS_FILE} in any --data directory")
        return found
    return [None if v == "-" else v for v in values]


def _source_specs(values: list[str], data: list[str], flag: str, what: str, example: str) -> tuple[str, ...]:
    """``--flag DIR=WHAT`` values as TrainConfig's "SOURCE=WHAT" entries (SOURCE: the --data index)."""
    out = []
    for v in values:
        d, sep, x = v.partition("=")
        if not sep or not x:
            raise ValueError(f"{flag} {v!r}: expected DIR={what}, e.g. '{example}'")
        hits = [i for i, p in enumerate(data) if Path(p).resolve() == Path(d).resolve()]
        if not hits:
            raise ValueError(f"{flag} {v!r}: {d} is not one of the --data directories ({', '.join(data)})")
        out += [f"{i}={x}" for i in hits]
    return tuple(out)


def _drop_specs(values: list[str], data: list[str]) -> tuple[str, ...]:
    """--drop DIR=REGEX values as TrainConfig.drop_episodes ("SOURCE=REGEX")."""
    return _source_specs(values, data, "--drop", "REGEX", "W/demos40=^(stack|build) ")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:  # the configs check their own fields: a bad option is one line, before any data is read
        model = replace(
            MiniVLAConfig(), chunk_length=args.chunk_length, executed_steps=args.executed_steps,
            euler_steps=args.euler_steps, vision_grid=args.vision_grid,
            keypoint_heads=args.keypoint_heads, keypoint_static=args.keypoint_static,
        )
        cfg = TrainConfig(
            steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
            seed=args.seed, ckpt_every=args.ckpt_every, threads=args.threads, model=model,
            keypoint_mask_weight=args.keypoint_mask_weight, keypoint_slot0=args.keypoint_slot0,
            snippet_skip=args.snippet_skip,
        )
        cfg = replace(cfg, drop_episodes=_drop_specs(args.drop, args.data),
                      source_weights=_source_specs(args.source_weight, args.data, "--source-weight", "W",
                                                    "W/demos40x=2"))
        data = args.data[0] if len(args.data) == 1 else args.data
        masks = _mask_files(args.object_masks, args.data)
        res = train(data, args.out, config=cfg, stop_after=args.stop_after, resume=not args.no_resume,
                    progress=not args.no_progress, init_from=args.init_from, object_masks=masks)
    except (ValueError, FileNotFoundError) as e:
        print(f"corevla train: error: {e}", file=sys.stderr)
        return 2
    last = np.mean([v for _, v in res["losses"][-100:]]) if res["losses"] else float("nan")
    print(
        f"minivla: step {res['step']}/{res['steps']}, loss (last 100) {last:.4f}, "
        f"{res['seconds']:.0f} s of training; weights {res['weights']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
