"""Time-varying functional conformal band on s_t (the SAFE option).

SAFE (Gu et al., 2025) thresholds its failure score with functional conformal prediction
(Diquigiovanni, Fontana & Vantini, 2022): a band over the query index t, calibrated on
successful rollouts so that a whole in-distribution score curve stays under it with
probability >= 1 - alpha. We apply it to the Eq. 2 score, one-sided (upper):

    tau_k(t) = m_k(t) + c * g_k(t)

* m_k(t), g_k(t): per-query-index mean and std of *out-of-sample* score curves of the fit
  episodes of task k (cross-fitted: each fold is scored by a model fitted on the others),
  smoothed by a centred moving average and held constant beyond the last index that
  enough episodes reach.
* c: split conformal on the calibration episodes (never used for m, g or Eq. 2's fit):
  R_i = max_t (s_i(t) - m_k(t)) / g_k(t), and c = the ceil((n+1)(1-alpha))-th smallest R_i,
  pooled over tasks (a per-task c would need >= 19 calibration episodes per task at
  alpha = 0.05; a bank has 15).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from corevla.detect.mahalanobis import TaskScorer, fit_task_model

SMOOTH_WINDOW = 5  # queries, centred moving average of m(t) and g(t)
SUPPORT_FRACTION = 0.25  # m(t), g(t) are estimated where >= 25% of fit episodes reach t
SCALE_FLOOR = 0.05  # g(t) >= 5% of its median, so a narrow spot cannot blow up R_i
CROSSFIT_FOLDS = 5


@dataclass(frozen=True)
class Band:
    """The shape of one task's band: tau(t) = mean[t'] + c * scale[t'], t' = min(t, T-1)."""

    mean: np.ndarray  # [T] float64
    scale: np.ndarray  # [T] float64, > 0

    def at(self, t: int) -> tuple[float, float]:
        i = min(int(t), len(self.mean) - 1)
        return float(self.mean[i]), float(self.scale[i])

    def deviation(self, curve: np.ndarray) -> float:
        """Sup-normalised one-sided deviation max_t (s(t) - m(t)) / g(t) of one curve."""
        idx = np.minimum(np.arange(len(curve)), len(self.mean) - 1)
        return float(np.max((curve - self.mean[idx]) / self.scale[idx]))


def crossfit_curves(episodes: list[np.ndarray], ridge: float, folds: int = CROSSFIT_FOLDS):
    """Out-of-sample Eq. 2 score curves of fit episodes: fold j = episodes with rank % F == j,
    scored by a model fitted on the other folds (deterministic, no random draw)."""
    n = len(episodes)
    f = min(folds, n)
    curves: list[np.ndarray | None] = [None] * n
    for j in range(f):
        held = [i for i in range(n) if i % f == j]
        train = np.concatenate([episodes[i] for i in range(n) if i % f != j])
        scorer = TaskScorer(fit_task_model(train, ridge))
        for i in held:
            curves[i] = scorer.score_many(episodes[i])
    return curves


def estimate_band(curves: list[np.ndarray]) -> Band:
    """m(t), g(t) from score curves of unequal length (see module docstring)."""
    n = len(curves)
    if n < 2:
        raise ValueError(f"a conformal band needs >= 2 fit episodes per task, got {n}")
    lengths = np.array([len(c) for c in curves])
    support = max(2, math.ceil(SUPPORT_FRACTION * n))
    t_max = int(np.sort(lengths)[::-1][support - 1])  # indices 0..t_max-1 have >= support
    mean = np.empty(t_max)
    scale = np.empty(t_max)
    for t in range(t_max):
        vals = np.array([c[t] for c in curves if len(c) > t])
        mean[t] = vals.mean()
        scale[t] = vals.std(ddof=1)
    width = min(SMOOTH_WINDOW, t_max)
    kernel = np.ones(width - (width % 2 == 0))  # odd, so the average stays centred
    norm = np.convolve(np.ones(t_max), kernel, mode="same")
    mean = np.convolve(mean, kernel, mode="same") / norm
    scale = np.convolve(scale, kernel, mode="same") / norm
    med = float(np.median(scale))
    if not med > 0:
        raise ValueError("score curves have zero spread across episodes: cannot scale a band")
    return Band(mean=mean, scale=np.maximum(scale, SCALE_FLOOR * med))


def conformal_constant(deviations: np.ndarray, alpha: float) -> float | None:
    """Split-conformal c: the ceil((n+1)(1-alpha))-th smallest deviation; None when n is
    too small for a finite band at this alpha (needs n >= 1/alpha - 1)."""
    if not 0 < alpha < 1:
        raise ValueError(f"conformal alpha must lie in (0, 1), got {alpha}")
    r = np.sort(np.asarray(deviations, dtype=np.float64))
    rank = _rank(len(r), alpha)
    return float(r[rank - 1]) if rank <= len(r) else None


def min_conformal_episodes(alpha: float) -> int:
    """Smallest calibration-episode count with a finite band at this alpha."""
    n = 1
    while _rank(n, alpha) > n:
        n += 1
    return n


def _rank(n: int, alpha: float) -> int:
    """ceil((n + 1)(1 - alpha)), robust to float round-off (20 * 0.95 -> 19, not 20)."""
    return math.ceil((n + 1) * (1 - alpha) - 1e-9)
