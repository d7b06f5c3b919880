"""``corevla calibrate``: detection banks from the policy's own successful rollouts.

Paper, "Online Suffix OOD Detection" and Appendix "CoRe Hyperparameters and Calibration":
per base task (LangSwitch skill) the policy is rolled out bare with K = 8 samples per
query on seeds 0-500; only successful episodes are kept, up to ``episodes_per_task``; the
K-sample mean-pooled suffix latent h_t of every query is recorded; ``detect.fit_bank``
splits the episodes 70/30 by seed and fits mu_k, sigma_k, the ridge covariance and tau_k.
The per-dimension std of the executed actions over those rollouts is stored with the bank
(``extra["action_std"]``): it is the sigma of the anchor divergence (Eq. 3).

Every finished rollout is kept in ``OUT.rollouts/`` until the bank is written, so that an
interrupted run, or one whose fit fails (too few successes to split), resumes without
rolling those seeds out again; the folder is removed once the bank is saved.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
from tqdm import tqdm

from corevla.config import CoReConfig
from corevla.envs.langswitch.instructions import SKILLS
from corevla.runtime import guarded_worker_init, prepare_simulator, raise_worker_error

BANK_SEEDS = (0, 500)


_W: dict = {}


def _init_worker(policy_name: str, samples: int) -> None:
    import torch

    torch.set_num_threads(1)
    from corevla.bench.controllers import PolicyController
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.policy.registry import load_policy

    _W["ctrl"] = PolicyController(load_policy(policy_name), samples=samples, record_latents=True)
    _W["env"] = LangSwitchEnv()


def _rollout(job: tuple[str, int]):
    """One bare rollout; (skill, seed, success, latents [T, K, D], executed actions)."""
    from corevla.bench.episode import run_episode
    from corevla.envs.langswitch.pairs import make_spec

    raise_worker_error()
    skill, seed = job
    ctrl = _W["ctrl"]
    rec = run_episode(_W["env"], ctrl, make_spec(seed, skill, None, None))
    if not rec["success"]:
        return skill, seed, False, None, None
    return skill, seed, True, np.stack(ctrl.latents), np.concatenate(ctrl.executed)


class _Recorded:
    """A rollout read back from the rollouts folder, in place of a pool result."""

    def __init__(self, value):
        self.value = value

    def get(self):
        return self.value

    def wait(self):
        pass


class RolloutCache:
    """``OUT.rollouts/``: one ``SKILL_SEED.npz`` per finished rollout (success flag, latents
    [T, K, D], executed actions), and ``meta.json`` naming the policy, latent width and K
    they were recorded with (another policy's folder is refused, not mixed in)."""

    def __init__(self, out: Path, meta: dict):
        self.dir = Path(str(out) + ".rollouts")
        self.meta = meta
        have = self.dir / "meta.json"
        if have.is_file():
            old = json.loads(have.read_text())
            if old != meta:
                raise ValueError(f"{self.dir} holds rollouts recorded with {old}, not {meta}: delete it, or pass "
                                 "another --out")
        self.n_read = 0

    def _path(self, skill: str, seed: int) -> Path:
        return self.dir / f"{skill}_{seed}.npz"

    def get(self, skill: str, seed: int):
        p = self._path(skill, seed)
        if not p.is_file():
            return None
        with np.load(p) as z:
            ok = bool(z["ok"])
            self.n_read += 1
            return skill, seed, ok, (z["latents"] if ok else None), (z["actions"] if ok else None)

    def put(self, result) -> None:
        skill, seed, ok, lat, act = result
        if not self.dir.is_dir():
            self.dir.mkdir(parents=True)
            (self.dir / "meta.json").write_text(json.dumps(self.meta))
        tmp = self.dir / f".{skill}_{seed}.tmp.npz"
        empty = np.zeros(0, np.float32)
        np.savez(tmp, ok=ok, latents=lat if ok else empty, actions=act if ok else empty)
        os.replace(tmp, self._path(skill, seed))  # a file is whole or absent

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


def calibrate(policy_name: str, out: Path, episodes_per_task: int = 50, skills: list[str] | None = None,
              config: CoReConfig | None = None, seed_range: tuple[int, int] = BANK_SEEDS, workers: int = 1,
              max_tries_per_task: int | None = None):
    """Roll out, keep the first ``episodes_per_task`` successes per skill in seed order
    (the same bank for any number of ``workers``), fit and save the bank.

    ``max_tries_per_task`` caps the rollouts of one skill (default: the whole seed range):
    a skill the policy rarely succeeds at is then fitted on the successes among its first
    N seeds (warned; ``fit_bank`` refuses a task with too few to split), instead of
    rolling out for hours."""
    if max_tries_per_task is not None and max_tries_per_task < 1:
        raise ValueError(f"max_tries_per_task must be a positive number of rollouts, got {max_tries_per_task}")
    import multiprocessing as mp

    from corevla.detect import fit_bank
    from corevla.policy.registry import load_policy

    config = config or CoReConfig()
    skills = list(skills or SKILLS)
    probe = load_policy(policy_name)  # for its identity; the workers load their own
    meta = probe.metadata
    if hasattr(probe, "close"):  # a RemotePolicy: free the server's connection slot
        probe.close()
    if Path(out).suffix != ".npz":  # before any rollout
        raise ValueError(f"a bank is one .npz file: --out must end in .npz, got {out}")
    cache = RolloutCache(Path(out), dict(policy=meta.name, latent_dim=meta.latent_dim,
                                         samples=config.detection_samples))
    episodes: dict[str, list[np.ndarray]] = {s: [] for s in skills}
    seeds: dict[str, list[int]] = {s: [] for s in skills}
    actions: list[np.ndarray] = []
    tried = 0
    bar = tqdm(total=episodes_per_task * len(skills), desc=f"bank {policy_name}", unit="ep")
    prepare_simulator()
    ctx = mp.get_context("spawn")
    init = (_init_worker, policy_name, config.detection_samples)
    with ctx.Pool(workers, initializer=guarded_worker_init, initargs=init) as pool:
        for skill in skills:
            lo, hi = seed_range
            seed_iter = iter(range(lo, hi if max_tries_per_task is None else min(hi, lo + max_tries_per_task)))
            window: list = []  # in-flight rollouts of this skill, oldest seed first
            while len(episodes[skill]) < episodes_per_task:
                while len(window) < 2 * workers:
                    seed = next(seed_iter, None)
                    if seed is None:
                        break
                    recorded = cache.get(skill, seed)
                    window.append(_Recorded(recorded) if recorded else pool.apply_async(_rollout, ((skill, seed),)))
                if not window:
                    break  # seed range (or the cap on tries) exhausted
                job = window.pop(0)
                result = job.get()
                if not isinstance(job, _Recorded):
                    cache.put(result)
                _, seed, ok, lat, act = result
                tried += 1
                if ok:
                    actions.append(act)
                    episodes[skill].append(lat)
                    seeds[skill].append(seed)
                    bar.update(1)
                bar.set_postfix(skill=skill, tried=tried)
            for r in window:  # seeds past the last needed success: finished and kept, not used
                r.wait()
                if not isinstance(r, _Recorded):
                    cache.put(r.get())
    bar.close()
    if cache.n_read:
        tqdm.write(f"{cache.n_read} rollouts read back from {cache.dir} (recorded by an earlier run)")
    short = {s: len(v) for s, v in episodes.items() if len(v) < episodes_per_task}
    if short:
        cap = "" if max_tries_per_task is None else f" (at most {max_tries_per_task} tried per task)"
        tqdm.write(f"warning: fewer successful episodes than asked in seeds {seed_range}{cap}: {short}")
    kept = f"the {tried} rollouts are kept in {cache.dir} and read back when it runs again"
    if not actions:
        raise RuntimeError(f"{policy_name} succeeded in no calibration rollout ({tried} tried): a bank needs "
                           f"successful episodes ({kept})")
    action_std = np.concatenate(actions).std(axis=0)  # in-distribution action std (Eq. 3 sigma)
    try:
        bank = fit_bank(
            episodes, meta.name, meta.latent_dim, config.detection_samples, config,
            seeds_by_task=seeds, extra=dict(action_std=action_std.tolist(), bench="langswitch",
                                            seeds=list(seed_range), tried=tried, max_tries_per_task=max_tries_per_task),
        )
    except ValueError as e:  # too few successes to split, degenerate latents
        raise ValueError(f"{e} ({kept})") from None
    path = bank.save(out)
    cache.remove()  # the bank holds what the rollouts were for
    return path
