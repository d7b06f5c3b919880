"""Trigger state machine and the online Detector (paper Sec. "Online Suffix OOD Detection",
Table "CoRe hyperparameters": n_consec = 3, plateau 5 @ 0.9 tau_k, refractory 16 queries).

Semantics (docs/detection.md):
* a query counts toward the main run when s_t > tau_k(t) (strict); the trigger fires when
  the run reaches n_consec consecutive queries ("consec");
* plateau backup: fires when plateau_count consecutive queries have s_t > plateau_frac *
  tau_k(t) ("plateau"); when both hold at the same query the reason is "consec";
* after a trigger at query t0 both runs restart from zero and queries t0+1 .. t0+R
  (R = refractory_queries) are scored but neither fire nor count toward a run, so the
  earliest next trigger is at t0 + R + n_consec;
* the task k is the task of the instruction the policy was queried with at this query
  (after a switch: the new instruction's task). When k changes between two queries both
  runs restart: a run is a run of one task's scores against that task's tau_k;
* ``reset()`` starts a new episode: query index 0, empty runs, no refractory;
* a task the bank has no model for is an error (``unbanked="error"``, the default), or,
  with ``unbanked="skip"``, its queries are not scored: s_t = NaN in the history, no run
  counts and no trigger fires under it (only ``force`` still fires, reason "oracle"), and
  ``unscored`` counts them (CoRe uses this for a skill its policy never completes, so it
  has no successful rollouts to calibrate on). Their latents are still validated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from corevla.config import CoReConfig
from corevla.detect.bank import Bank, pool_latent
from corevla.detect.mahalanobis import TaskScorer

THRESHOLD_KINDS = ("quantile", "conformal")
UNBANKED = ("error", "skip")


@dataclass(frozen=True)
class TriggerEvent:
    """One detector trigger: the entry point of a CoRe recovery."""

    query_index: int  # t, queries since reset()
    task: str  # task k whose bank scored the query
    score: float  # s_t at the trigger
    threshold: float  # tau_k(t) at the trigger
    reason: str  # "consec", "plateau" or "oracle" (forced: Detector.update(force=True))
    run: tuple[float, ...]  # the scores of the run that fired, oldest first


@dataclass(frozen=True)
class QueryRecord:
    """What the detector saw at one query (kept in Detector.history)."""

    query_index: int
    task: str
    score: float
    threshold: float
    refractory: bool  # True when the query fell in a refractory period
    event: TriggerEvent | None


class TriggerRule:
    """The n_consec / plateau / refractory state machine on (score, threshold) pairs."""

    def __init__(self, n_consec: int, plateau_count: int, plateau_frac: float, refractory: int):
        if n_consec < 1 or plateau_count < 1 or refractory < 0 or not 0 < plateau_frac <= 1:
            raise ValueError(
                f"bad trigger parameters n_consec={n_consec}, plateau_count={plateau_count}, "
                f"plateau_frac={plateau_frac}, refractory={refractory}")
        self.n_consec, self.plateau_count = n_consec, plateau_count
        self.plateau_frac, self.refractory = plateau_frac, refractory
        self.reset()

    @classmethod
    def from_config(cls, config: CoReConfig) -> "TriggerRule":
        return cls(config.n_consec, config.plateau_count, config.plateau_frac, config.refractory_queries)

    def reset(self) -> None:
        self.above: list[float] = []  # current run with s > tau
        self.plateau: list[float] = []  # current run with s > plateau_frac * tau
        self.refractory_left = 0
        self.task: str | None = None

    @property
    def in_refractory(self) -> bool:
        return self.refractory_left > 0

    def step(self, score: float, threshold: float, task: str) -> tuple[str, tuple[float, ...]] | None:
        """Advance one query; return (reason, run scores) when the trigger fires."""
        if task != self.task:
            self.above, self.plateau, self.task = [], [], task
        if self.refractory_left > 0:
            self.refractory_left -= 1
            return None
        self.above = self.above + [score] if score > threshold else []
        self.plateau = self.plateau + [score] if score > self.plateau_frac * threshold else []
        fired = None
        if len(self.above) >= self.n_consec:
            fired = ("consec", tuple(self.above[-self.n_consec:]))
        elif len(self.plateau) >= self.plateau_count:
            fired = ("plateau", tuple(self.plateau[-self.plateau_count:]))
        if fired:
            self.above, self.plateau = [], []
            self.refractory_left = self.refractory
        return fired

    def force(self) -> None:
        """An external trigger at this query (the detection oracle of ``core+oracle``): the
        runs restart and the refractory period starts, as after a trigger of the rule's own."""
        self.above, self.plateau = [], []
        self.refractory_left = self.refractory

    def skip(self, task: str) -> None:
        """Advance one query that has no score (a task without a bank): the runs restart, as
        at a task change, and the refractory countdown goes on."""
        self.above, self.plateau, self.task = [], [], task
        self.refractory_left = max(0, self.refractory_left - 1)


class Detector:
    """Online suffix OOD detector: Eq. 2 score against a bank plus the trigger rule.

    ``threshold="quantile"`` uses the paper's fixed tau_k; ``"conformal"`` the SAFE-style
    time-varying band tau_k(t) = m_k(t) + c g_k(t) (t = queries since ``reset()``).
    ``config`` supplies the trigger parameters (default: the config the bank was made
    with); its bank-shaping fields must match the bank's.
    """

    def __init__(self, bank: Bank, config: CoReConfig | None = None, threshold: str = "quantile",
                 keep_history: bool = True, unbanked: str = "error"):
        if threshold not in THRESHOLD_KINDS:
            raise ValueError(f"threshold must be one of {THRESHOLD_KINDS}, got {threshold!r}")
        if unbanked not in UNBANKED:
            raise ValueError(f"unbanked must be one of {UNBANKED}, got {unbanked!r}")
        self.unbanked = unbanked
        if config is None:
            config = CoReConfig.from_dict(bank.config)
        bank.check_compatible(config=config)
        if threshold == "conformal" and not bank.conformal.available:
            raise ValueError(
                f"this bank has no conformal band ({bank.conformal.reason}); use "
                "threshold='quantile' or refit the bank with more calibration episodes")
        self.bank, self.config, self.kind = bank, config, threshold
        self.scorers = {k: TaskScorer(tb.model) for k, tb in bank.tasks.items()}
        self.rule = TriggerRule.from_config(config)
        self.keep_history = keep_history
        self.reset()

    def reset(self) -> None:
        """Start a new episode: query index 0, no run, no refractory, empty history."""
        self.rule.reset()
        self.t = 0
        self.unscored = 0  # queries under a task without a bank (unbanked="skip")
        self.history: list[QueryRecord] = []

    def _scorer(self, task: str) -> TaskScorer:
        if task not in self.scorers:
            self.bank.task(task)  # raises the explanatory KeyError
        return self.scorers[task]

    def score(self, h, task: str) -> float:
        """s_t of Eq. 2 for latent h ([D] pooled, or [K, D] raw) under task k; no state change."""
        scorer = self._scorer(task)
        x = pool_latent(h, self.bank.latent_dim, self.bank.samples, f"task {task!r} query {self.t}")
        return scorer.score(x)

    def threshold(self, task: str, t: int | None = None) -> float:
        """tau_k (quantile) or tau_k(t) (conformal) at query index t (default: the next query)."""
        tb = self.bank.task(task)
        if self.kind == "quantile":
            return tb.tau
        m, g = tb.band.at(self.t if t is None else t)
        return m + self.bank.conformal.c * g

    def update(self, h, task: str, force: bool = False) -> TriggerEvent | None:
        """Score one policy query under the current instruction's task; return a
        TriggerEvent when the trigger fires. ``force`` makes this query trigger whatever
        its score (reason "oracle", unless the rule fires on its own here)."""
        if self.unbanked == "skip" and task not in self.scorers:
            pool_latent(h, self.bank.latent_dim, self.bank.samples, f"task {task!r} query {self.t}")  # refuse bad input here too
            refractory = self.rule.in_refractory
            self.rule.skip(task)
            self.unscored += 1
            event = None
            if force:
                self.rule.force()
                event = TriggerEvent(self.t, task, float("nan"), float("nan"), "oracle", ())
            if self.keep_history:
                self.history.append(QueryRecord(self.t, task, float("nan"), float("nan"), refractory, event))
            self.t += 1
            return event
        s = self.score(h, task)
        thr = self.threshold(task)
        refractory = self.rule.in_refractory
        fired = self.rule.step(s, thr, task)
        if force and not fired:
            self.rule.force()
            fired = ("oracle", (s,))
        event = None
        if fired:
            event = TriggerEvent(self.t, task, s, thr, fired[0], fired[1])
        if self.keep_history:
            self.history.append(QueryRecord(self.t, task, s, thr, refractory, event))
        self.t += 1
        return event

    def scores(self) -> np.ndarray:
        """s_t of the queries since reset() (needs keep_history)."""
        return np.array([r.score for r in self.history])
