"""Synthetic evaluation folders for the report tests: real manifests and a real store,
records drawn from a seeded generator (what the CoRe loop will write, fields included)."""

from pathlib import Path

import numpy as np
from corevla.bench.manifest import Cell, build_manifest
from corevla.bench.store import ResultStore
from corevla.envs.langswitch.instructions import SKILLS
from corevla.envs.langswitch.pairs import PAIRS, TIMINGS, load_min_completion

ALL_CELLS = [Cell(s, None) for s in SKILLS] + [Cell(p.name, t) for p in PAIRS for t in TIMINGS]
SUCCESS_P = {"bare": 0.25, "core": 0.9, "episode-reset": 0.8, "core-no-subset": 0.85}


def write_synthetic_run(out: Path, policy: str, methods: list[str], episodes: int, seed: int, videos: int = 0,
                        seed_start: int = 0) -> Path:
    m = build_manifest(policy, methods, ALL_CELLS, episodes, m_a=load_min_completion("expert"), validity="static",
                       seed_start=seed_start)
    m.write(out / "manifest.jsonl")
    store = ResultStore(out / "episodes.jsonl", m)
    rng = np.random.default_rng(seed)
    made_videos = 0
    for e in m.episodes:
        p = 0.95 if e.timing is None else SUCCESS_P[e.method]
        rec = dict(
            bench=e.bench, policy=e.policy, method=e.method, task=e.task, family=e.family, timing=e.timing,
            seed=e.seed, instruction=e.instruction, new_instruction=e.new_instruction, switch_tick=e.switch_tick,
            valid=True, invalid_reason=None, success=bool(rng.random() < p), steps=int(rng.integers(100, 600)),
            wall_s=float(rng.uniform(1, 5)), episode_id=e.id, policy_seed=e.policy_seed, config_hash=e.config_hash,
            camera_size=e.camera_size,
        )  # fmt: skip
        if e.method != "bare" and e.timing is not None:
            n_rec = int(rng.integers(1, 3))
            rec["recoveries"] = [
                dict(planning_s=float(rng.uniform(5, 15)), physical_s=float(rng.uniform(15, 50))) for _ in range(n_rec)
            ]
            rec["n_restored"] = int(rng.integers(0, 3)) if e.method == "core" else int(rng.integers(1, 3))
            rec["post_handoff_steps"] = int(rng.integers(50, 120))
            rec.update(n_triggers=n_rec, false_triggers=0, unscored_queries=0,
                       first_trigger_step=e.switch_tick + int(rng.integers(8, 40)))
        if e.method == "bare" and e.timing is not None:
            rec["recoveries"] = []
        if e.seed == 1 and e.task == "pick-pick" and e.timing == "mid":
            rec.update(valid=False, invalid_reason="post-switch goal already satisfied at switch time", success=False)
        if made_videos < videos and e.timing == "mid":
            rec["video"] = f"videos/{e.task}_{e.method}_{e.seed}.mp4"
            _write_video(out / rec["video"], rng)
            made_videos += 1
        store.append(rec)
    return out


def _write_video(path: Path, rng) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [np.full((64, 64, 3), int(c), np.uint8) for c in rng.integers(0, 255, size=10)]
    imageio.mimwrite(path, frames, fps=10, codec="libx264", macro_block_size=8)
