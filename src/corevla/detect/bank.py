"""Calibration bank of the suffix OOD detector (paper Sec. "Online Suffix OOD Detection").

Per task k, from successful episodes only: a fixed 70/30 split into fit and calibration
episodes, Eq. 2's statistics (mu_k, sigma_k, zbar_k, Sigma~_k) on the fit queries, and
tau_k = the 0.95 quantile of the calibration queries' scores. Optionally the SAFE-style
functional conformal band (``corevla.detect.band``). Stored as one ``.npz`` (arrays plus
a JSON metadata blob, no pickle); see docs/detection.md for the format.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

import corevla
from corevla.config import CoReConfig
from corevla.detect.band import (
    Band,
    conformal_constant,
    crossfit_curves,
    estimate_band,
    min_conformal_episodes,
)
from corevla.detect.mahalanobis import TaskModel, TaskScorer, fit_task_model

BANK_FORMAT = "corevla.detect.bank"
BANK_VERSION = 1
# CoReConfig fields that shape a bank's numbers; a detector run under a config that
# differs in any of them would not mean what the config says, so it is refused.
BANK_FIELDS = ("detection_samples", "cov_ridge", "tau_quantile", "bank_fit_fraction")
MIN_SPLIT_EPISODES = 2  # at least 2 fit and 2 calibration episodes per task
CONFORMAL_ALPHA = 0.05
SPLIT_RULE = (
    "per task, episodes sorted by seed ascending (stable; list order when no seeds are "
    "given); the first floor(f * n + 0.5) are fit episodes, the rest calibration episodes, "
    "f = bank_fit_fraction"
)


class BankMismatchError(ValueError):
    """A bank used with a policy, latent width, K or config it was not calibrated for."""


@dataclass(frozen=True)
class TaskBank:
    """Everything the bank holds for one task k."""

    name: str
    model: TaskModel  # Eq. 2 statistics from the fit episodes
    tau: float  # tau_k, quantile of cal_scores
    cal_scores: np.ndarray  # [n_cal_queries] Eq. 2 scores of the calibration queries
    fit_seeds: tuple[int, ...]
    cal_seeds: tuple[int, ...]
    cal_lengths: tuple[int, ...]  # queries per calibration episode (cal_scores is their concat)
    band: Band | None = None  # conformal band shape, None when not fitted
    band_deviations: np.ndarray | None = None  # [n_cal_episodes] R_i of the band


@dataclass(frozen=True)
class ConformalInfo:
    """The pooled split-conformal constant c of the functional band."""

    available: bool
    alpha: float
    c: float | None
    n_episodes: int  # calibration episodes pooled over tasks
    reason: str | None = None  # why the band is unavailable


@dataclass(frozen=True)
class Bank:
    """A calibration bank: per-task statistics plus the identity of what made it."""

    policy_name: str
    latent_dim: int  # D
    samples: int  # K, latents mean-pooled per query
    config: dict  # CoReConfig.to_dict() of the config that made the bank
    config_digest: str
    tasks: dict[str, TaskBank]
    conformal: ConformalInfo
    seeds_given: bool = True
    extra: dict = field(default_factory=dict)  # free-form provenance (e.g. bench, seed band)

    # ---- identity -------------------------------------------------------------------
    def check_compatible(
        self,
        policy_name: str | None = None,
        latent_dim: int | None = None,
        samples: int | None = None,
        config: CoReConfig | None = None,
    ) -> None:
        """Raise BankMismatchError when the bank was not calibrated for these."""
        problems = []
        if policy_name is not None and policy_name != self.policy_name:
            problems.append(f"policy {policy_name!r} != bank policy {self.policy_name!r}")
        if latent_dim is not None and int(latent_dim) != self.latent_dim:
            problems.append(f"latent width {latent_dim} != bank latent width {self.latent_dim}")
        if samples is not None and int(samples) != self.samples:
            problems.append(f"K={samples} samples per query != bank K={self.samples}")
        if config is not None:
            for f in BANK_FIELDS:
                if getattr(config, f) != self.config.get(f):
                    problems.append(f"config.{f}={getattr(config, f)!r} != bank {self.config.get(f)!r}")
        if problems:
            raise BankMismatchError(
                "calibration bank does not match: " + "; ".join(problems)
                + ". Recalibrate a bank for this policy and config (`corevla calibrate`)."
            )

    def task(self, name: str) -> TaskBank:
        try:
            return self.tasks[name]
        except KeyError:
            raise KeyError(
                f"task {name!r} has no calibration bank; the bank covers {sorted(self.tasks)}. "
                "Pass the task of the current instruction, or calibrate that task."
            ) from None

    def metadata(self) -> dict:
        """The JSON metadata stored with the arrays."""
        return {
            "format": BANK_FORMAT,
            "version": BANK_VERSION,
            "corevla_version": corevla.__version__,
            "policy": self.policy_name,
            "latent_dim": self.latent_dim,
            "samples": self.samples,
            "config": self.config,
            "config_digest": self.config_digest,
            "split_rule": SPLIT_RULE,
            "seeds_given": self.seeds_given,
            "conformal": {
                "available": self.conformal.available,
                "alpha": self.conformal.alpha,
                "c": self.conformal.c,
                "n_episodes": self.conformal.n_episodes,
                "reason": self.conformal.reason,
            },
            "tasks": [
                {
                    "name": tb.name,
                    "tau": tb.tau,
                    "fit_seeds": list(tb.fit_seeds),
                    "cal_seeds": list(tb.cal_seeds),
                    "cal_lengths": list(tb.cal_lengths),
                    "n_fit_queries": tb.model.n_samples,
                    "n_active_dims": int(tb.model.active.sum()),
                    "has_band": tb.band is not None,
                }
                for tb in self.tasks.values()
            ],
            "extra": self.extra,
        }

    # ---- file format ----------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the bank as one .npz: arrays ``t{i}__<name>`` plus JSON bytes ``meta``."""
        path = Path(path)
        if path.suffix != ".npz":
            raise ValueError(f"bank files end in .npz, got {path}")
        arrays: dict[str, np.ndarray] = {}
        for i, tb in enumerate(self.tasks.values()):
            m = tb.model
            arrays.update({
                f"t{i}__mu": m.mu, f"t{i}__sigma": m.sigma, f"t{i}__active": m.active,
                f"t{i}__zbar": m.zbar, f"t{i}__cov": m.cov, f"t{i}__cal_scores": tb.cal_scores,
            })
            if tb.band is not None:
                arrays[f"t{i}__band_mean"] = tb.band.mean
                arrays[f"t{i}__band_scale"] = tb.band.scale
                arrays[f"t{i}__band_deviations"] = tb.band_deviations
        meta = json.dumps(self.metadata(), sort_keys=True).encode("utf-8")
        arrays["meta"] = np.frombuffer(meta, dtype=np.uint8)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Bank":
        """Read a bank written by ``save`` (no pickle); raise ValueError on a bad file."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no calibration bank at {path}; build one with `corevla calibrate`")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:
            raise ValueError(f"{path} is not a readable .npz calibration bank: {e}") from e
        if "meta" not in arrays:
            raise ValueError(f"{path} has no 'meta' entry: not a corevla calibration bank")
        try:
            meta = json.loads(arrays["meta"].tobytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: its 'meta' entry is not JSON ({e}): not a corevla calibration bank") from e
        if not isinstance(meta, dict):
            raise ValueError(f"{path}: its 'meta' entry is not a JSON object: not a corevla calibration bank")
        if meta.get("format") != BANK_FORMAT or meta.get("version") != BANK_VERSION:
            raise ValueError(
                f"{path} has format {meta.get('format')!r} v{meta.get('version')}, expected "
                f"{BANK_FORMAT!r} v{BANK_VERSION}; recalibrate with this corevla version"
            )
        try:
            return cls._from_arrays(path, arrays, meta)
        except (KeyError, TypeError) as e:
            raise ValueError(f"{path}: the bank's metadata lacks or garbles {e}: the file is damaged or "
                             "not written by Bank.save; recalibrate with `corevla calibrate`") from e

    @classmethod
    def _from_arrays(cls, path: Path, arrays: dict, meta: dict) -> "Bank":
        """The bank that ``meta`` and the per-task arrays describe, each checked against the other."""
        d = int(meta["latent_dim"])
        tasks = {}
        for i, tm in enumerate(meta["tasks"]):
            def arr(name, i=i):
                key = f"t{i}__{name}"
                if key not in arrays:
                    raise ValueError(f"{path} lacks array {key!r}: the bank file is truncated")
                return arrays[key]
            active = arr("active").astype(bool)
            da = int(active.sum())
            model = TaskModel(mu=arr("mu"), sigma=arr("sigma"), active=active,
                              zbar=arr("zbar"), cov=arr("cov"), n_samples=int(tm["n_fit_queries"]))
            if model.mu.shape != (d,) or model.sigma.shape != (d,) or active.shape != (d,) \
                    or model.zbar.shape != (da,) or model.cov.shape != (da, da):
                raise ValueError(f"{path}: task {tm['name']!r} arrays do not match latent_dim={d}")
            band = devs = None
            if tm["has_band"]:
                band = Band(mean=arr("band_mean"), scale=arr("band_scale"))
                devs = arr("band_deviations")
            tau, cal_scores, cal_lengths = float(tm["tau"]), arr("cal_scores"), tuple(tm["cal_lengths"])
            if not np.isfinite(tau) or sum(cal_lengths) != len(cal_scores):
                raise ValueError(f"{path}: task {tm['name']!r} has tau={tau} and {len(cal_scores)} calibration "
                                 f"scores for episodes of {sum(cal_lengths)} queries: the file is damaged")
            tasks[tm["name"]] = TaskBank(
                name=tm["name"], model=model, tau=tau, cal_scores=cal_scores,
                fit_seeds=tuple(tm["fit_seeds"]), cal_seeds=tuple(tm["cal_seeds"]),
                cal_lengths=cal_lengths, band=band, band_deviations=devs,
            )
        c = meta["conformal"]
        return cls(
            policy_name=meta["policy"], latent_dim=d, samples=int(meta["samples"]),
            config=meta["config"], config_digest=meta["config_digest"], tasks=tasks,
            conformal=ConformalInfo(available=c["available"], alpha=c["alpha"], c=c["c"],
                                    n_episodes=c["n_episodes"], reason=c["reason"]),
            seeds_given=meta["seeds_given"], extra=meta.get("extra", {}),
        )


def load_bank(
    path: str | Path,
    *,
    policy_name: str | None = None,
    latent_dim: int | None = None,
    samples: int | None = None,
    config: CoReConfig | None = None,
) -> Bank:
    """Load a bank and check it was made for this policy / latent width / K / config."""
    bank = Bank.load(path)
    bank.check_compatible(policy_name, latent_dim, samples, config)
    return bank


# ---- input validation -------------------------------------------------------------------
def pool_latent(h, latent_dim: int, samples: int, where: str = "latent") -> np.ndarray:
    """Validate one query's latent and mean-pool it: [D] or [K, D] -> float64 [D]."""
    a = np.asarray(h, dtype=np.float64)
    if a.ndim == 2:
        if a.shape[0] != samples:
            raise ValueError(
                f"{where}: got {a.shape[0]} latent samples, the bank was calibrated with "
                f"K={samples} mean-pooled samples; query the policy with samples={samples}"
            )
        a = a.mean(axis=0)
    elif a.ndim != 1:
        raise ValueError(f"{where}: expected a latent of shape [D] or [K, D], got {a.shape}")
    if a.shape[0] != latent_dim:
        raise ValueError(
            f"{where}: latent width mismatch, got D={a.shape[0]}, the bank has D={latent_dim} "
            "(a bank is tied to one policy's latent; use the bank of this policy)"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(
            f"{where}: the suffix latent contains NaN or inf; refusing to score it (a NaN "
            "score never exceeds tau and would hide an OOD state). Check the policy output."
        )
    return a


def _episode(x, latent_dim: int, samples: int, where: str) -> np.ndarray:
    """Validate one episode: [T, D] (or [T, K, D], mean-pooled over K) -> float64 [T, D]."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 3:
        if a.shape[1] != samples:
            raise ValueError(f"{where}: {a.shape[1]} samples per query, expected K={samples}")
        a = a.mean(axis=1)
    if a.ndim != 2 or a.shape[0] < 1:
        raise ValueError(f"{where}: expected latents of shape [T, D] with T >= 1, got {a.shape}")
    if a.shape[1] != latent_dim:
        raise ValueError(f"{where}: latent width mismatch, got D={a.shape[1]}, expected latent_dim={latent_dim}")
    bad = ~np.all(np.isfinite(a), axis=1)
    if bad.any():
        raise ValueError(
            f"{where}: NaN or inf latent at query {int(np.argmax(bad))} "
            f"({int(bad.sum())} of {len(a)} queries); drop or recollect this episode"
        )
    return a


def split_count(n: int, fit_fraction: float) -> int:
    """Number of fit episodes of the fixed split: floor(f * n + 0.5)."""
    return int(math.floor(fit_fraction * n + 0.5))


# ---- fitting ----------------------------------------------------------------------------
def fit_bank(
    episodes_by_task: dict[str, list[np.ndarray]],
    policy_name: str,
    latent_dim: int,
    samples: int,
    config: CoReConfig | None = None,
    *,
    seeds_by_task: dict[str, list[int]] | None = None,
    conformal: bool = True,
    conformal_alpha: float = CONFORMAL_ALPHA,
    extra: dict | None = None,
    progress: bool = True,
) -> Bank:
    """Fit a calibration bank from successful episodes only.

    ``episodes_by_task[k]`` is a list of episodes, each the mean-pooled suffix latents
    h_t of one successful rollout, shape [T_e, D] (or [T_e, K, D], pooled here).
    ``seeds_by_task[k]`` gives each episode's environment seed; the split is by seed order
    (``SPLIT_RULE``). ``conformal`` also fits the SAFE-style band (``band.py``).
    """
    config = config or CoReConfig()
    if not isinstance(policy_name, str) or not policy_name:
        raise ValueError("policy_name must be the policy's identity string (PolicyMetadata.name)")
    if int(latent_dim) < 1:
        raise ValueError(f"latent_dim must be >= 1 (policy exposes no suffix latent?), got {latent_dim}")
    if int(samples) != config.detection_samples:
        raise ValueError(
            f"samples={samples} but config.detection_samples={config.detection_samples}: the "
            "bank must be calibrated with the K the detector will run with"
        )
    if not episodes_by_task:
        raise ValueError("episodes_by_task is empty: no successful episodes to calibrate on")
    q = config.tau_quantile
    if not 0.0 < q <= 1.0:
        raise ValueError(f"config.tau_quantile must be in (0, 1] (the paper's is 0.95), got {q}")
    min_cal_queries = 1 if q == 1.0 else math.ceil(1.0 / (1.0 - q) - 1e-9)
    tasks: dict[str, TaskBank] = {}
    cal_episodes: dict[str, list[np.ndarray]] = {}
    fit_episodes: dict[str, list[np.ndarray]] = {}
    for k, eps in tqdm(episodes_by_task.items(), desc="fit bank", unit="task", disable=not progress):
        eps = [_episode(e, latent_dim, samples, f"task {k!r} episode {i}") for i, e in enumerate(eps)]
        n = len(eps)
        if seeds_by_task is not None:
            if k not in seeds_by_task or len(seeds_by_task[k]) != n:
                raise ValueError(f"task {k!r}: seeds_by_task must give one seed per episode ({n})")
            seeds = [int(s) for s in seeds_by_task[k]]
            if len(set(seeds)) != n:
                raise ValueError(f"task {k!r}: duplicate episode seeds {sorted(seeds)}")
        else:
            seeds = list(range(n))
        order = sorted(range(n), key=lambda i: seeds[i])
        n_fit = split_count(n, config.bank_fit_fraction)
        if n_fit < MIN_SPLIT_EPISODES or n - n_fit < MIN_SPLIT_EPISODES:
            raise ValueError(
                f"task {k!r}: {n} successful episodes split {n_fit} fit / {n - n_fit} calibration; "
                f"need >= {MIN_SPLIT_EPISODES} of each (paper: 50 per task). Collect more successes."
            )
        fit_idx, cal_idx = order[:n_fit], order[n_fit:]
        fit_eps, cal_eps = [eps[i] for i in fit_idx], [eps[i] for i in cal_idx]
        h_fit = np.concatenate(fit_eps)
        model = fit_task_model(h_fit, config.cov_ridge)
        n_const = int((~model.active).sum())
        if n_const:
            warnings.warn(
                f"task {k!r}: {n_const} of {latent_dim} latent dimensions are constant over the "
                "fit episodes and are excluded from the score (recorded in the bank)", stacklevel=2)
        if model.n_samples <= int(model.active.sum()):
            warnings.warn(
                f"task {k!r}: {model.n_samples} fit queries <= {int(model.active.sum())} latent "
                "dimensions; the covariance is rank-deficient and only the ridge keeps it "
                "invertible. Collect more episodes for a reliable score.", stacklevel=2)
        scorer = TaskScorer(model)
        cal_scores = np.concatenate([scorer.score_many(e) for e in cal_eps])
        if len(cal_scores) < min_cal_queries:
            raise ValueError(
                f"task {k!r}: {len(cal_scores)} calibration queries, need >= {min_cal_queries} "
                f"for a {q} quantile; collect more successful episodes"
            )
        tasks[k] = TaskBank(
            name=k, model=model, tau=float(np.quantile(cal_scores, q)), cal_scores=cal_scores,
            fit_seeds=tuple(seeds[i] for i in fit_idx), cal_seeds=tuple(seeds[i] for i in cal_idx),
            cal_lengths=tuple(len(e) for e in cal_eps),
        )
        fit_episodes[k], cal_episodes[k] = fit_eps, cal_eps
    info = ConformalInfo(False, conformal_alpha, None, 0, "not requested (fit_bank(conformal=False))")
    if conformal:
        tasks, info = _fit_conformal(tasks, fit_episodes, cal_episodes, config.cov_ridge,
                                     conformal_alpha, progress)
    return Bank(
        policy_name=policy_name, latent_dim=int(latent_dim), samples=int(samples),
        config=config.to_dict(), config_digest=config.digest(), tasks=tasks, conformal=info,
        seeds_given=seeds_by_task is not None, extra=dict(extra or {}),
    )


def replace_tasks(bank: Bank, other: Bank) -> Bank:
    """``bank`` with the tasks of ``other`` (same policy, latent width, K and config)
    replacing or adding its own; the pooled conformal constant is recomputed over every
    task's calibration deviations. For recalibrating one task with more successes (for
    instance stack, whose successes a capped calibration run kept few of) without
    rolling the others out again."""
    bank.check_compatible(other.policy_name, other.latent_dim, other.samples)
    if other.config_digest != bank.config_digest:
        raise BankMismatchError(f"config digest {other.config_digest} != {bank.config_digest}: the two banks were "
                                "made with different configs; recalibrate one of them")
    tasks = dict(bank.tasks) | dict(other.tasks)
    alpha, n_cal = bank.conformal.alpha, sum(len(t.cal_lengths) for t in tasks.values())
    if any(t.band_deviations is None for t in tasks.values()):
        info = ConformalInfo(False, alpha, None, n_cal, "a task has no conformal band")
    else:
        info = _pooled_conformal(tasks, alpha, n_cal)
    extra = dict(bank.extra, replaced_tasks=sorted(other.tasks), replaced_from=dict(other.extra))
    return dataclasses.replace(bank, tasks=tasks, conformal=info, extra=extra)


def _pooled_conformal(tasks: dict[str, TaskBank], alpha: float, n_cal: int) -> ConformalInfo:
    """The split-conformal constant c pooled over every task's calibration deviations."""
    c = conformal_constant(np.concatenate([tb.band_deviations for tb in tasks.values()]), alpha)
    if c is None:
        reason = f"{n_cal} calibration episodes pooled over tasks; alpha={alpha} needs >= {min_conformal_episodes(alpha)}"
        return ConformalInfo(False, alpha, None, n_cal, reason)
    return ConformalInfo(True, alpha, c, n_cal, None)


def _fit_conformal(tasks, fit_episodes, cal_episodes, ridge, alpha, progress):
    """Band shape per task from cross-fitted fit curves; pooled split-conformal c."""
    n_cal = sum(len(v) for v in cal_episodes.values())
    out = {}
    try:
        for k, tb in tqdm(tasks.items(), desc="conformal band", unit="task", disable=not progress):
            band = estimate_band(crossfit_curves(fit_episodes[k], ridge))
            scorer = TaskScorer(tb.model)
            devs = np.array([band.deviation(scorer.score_many(e)) for e in cal_episodes[k]])
            out[k] = dataclasses.replace(tb, band=band, band_deviations=devs)
    except ValueError as e:
        return tasks, ConformalInfo(False, alpha, None, n_cal, f"band could not be fitted: {e}")
    return out, _pooled_conformal(out, alpha, n_cal)
