"""Compare the two thresholds on labelled episodes, and plot s_t against tau_k.

A ``LabelledEpisode`` is one rollout's latents with, per query, the task of the current
instruction and the index of the first query issued under the switched instruction
(None for an unswitched episode). Metrics per threshold kind (docs/detection.md):

* false_trigger_rate: unswitched episodes with >= 1 trigger / unswitched episodes;
* pre_switch_trigger_rate: switched episodes with a trigger before the switch;
* trigger_rate_after_switch: switched episodes with a trigger at t >= switch_query;
* delay: first trigger at t >= switch_query minus switch_query, in queries (median, p90);
* auroc_score: AUROC of raw s_t, post-switch queries (positives) against pre-switch
  queries of every episode (negatives; all queries of unswitched episodes are negatives).
  It does not depend on the threshold, so also auroc_margin: the same AUROC for s_t /
  tau_k(t), which does.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from corevla.config import CoReConfig
from corevla.detect.bank import Bank
from corevla.detect.trigger import THRESHOLD_KINDS, Detector, TriggerEvent


@dataclass(frozen=True)
class LabelledEpisode:
    latents: np.ndarray  # [T, D] mean-pooled (or [T, K, D])
    tasks: tuple[str, ...]  # [T] task of the current instruction at each query
    switch_query: int | None = None  # first query under the new instruction; None: unswitched
    name: str = ""

    def __post_init__(self):
        if len(self.tasks) != len(self.latents):
            raise ValueError(f"episode {self.name!r}: {len(self.tasks)} task labels for "
                             f"{len(self.latents)} queries")
        if self.switch_query is not None and not 0 <= self.switch_query < len(self.latents):
            raise ValueError(f"episode {self.name!r}: switch_query {self.switch_query} outside "
                             f"0..{len(self.latents) - 1}")


@dataclass(frozen=True)
class EpisodeTrace:
    """The detector's view of one episode under one threshold kind."""

    name: str
    kind: str
    scores: np.ndarray  # [T]
    thresholds: np.ndarray  # [T] tau_k(t) of the task scored at each query
    tasks: tuple[str, ...]
    switch_query: int | None
    events: tuple[TriggerEvent, ...]
    event_label: str = "switch"  # what happened at switch_query ("perturbation" in corevla perturb)


def run_episode(detector: Detector, episode: LabelledEpisode) -> EpisodeTrace:
    """Reset the detector and feed it one episode, query by query."""
    detector.reset()
    events = []
    for h, task in zip(episode.latents, episode.tasks):
        ev = detector.update(h, task)
        if ev is not None:
            events.append(ev)
    return EpisodeTrace(
        name=episode.name, kind=detector.kind,
        scores=np.array([r.score for r in detector.history]),
        thresholds=np.array([r.threshold for r in detector.history]),
        tasks=tuple(episode.tasks), switch_query=episode.switch_query, events=tuple(events),
    )


def auroc(positives, negatives) -> float:
    """Area under the ROC curve (Mann-Whitney U with average ranks for ties)."""
    pos, neg = np.asarray(positives, float).ravel(), np.asarray(negatives, float).ravel()
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    x = np.concatenate([pos, neg])
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    xs = x[order]
    i = 0
    while i < len(xs):  # average ranks over tie blocks
        j = i
        while j + 1 < len(xs) and xs[j + 1] == xs[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    u = ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0
    return float(u / (len(pos) * len(neg)))


def summarize(traces: list[EpisodeTrace]) -> dict:
    """The metrics of the module docstring for the traces of one threshold kind."""
    unswitched = [tr for tr in traces if tr.switch_query is None]
    switched = [tr for tr in traces if tr.switch_query is not None]
    delays, pre = [], 0
    pos_s, neg_s, pos_m, neg_m = [], [], [], []
    for tr in traces:
        sw = len(tr.scores) if tr.switch_query is None else tr.switch_query
        margin = tr.scores / tr.thresholds
        neg_s.append(tr.scores[:sw]); pos_s.append(tr.scores[sw:])
        neg_m.append(margin[:sw]); pos_m.append(margin[sw:])
    for tr in switched:
        if any(e.query_index < tr.switch_query for e in tr.events):
            pre += 1
        after = [e.query_index for e in tr.events if e.query_index >= tr.switch_query]
        if after:
            delays.append(after[0] - tr.switch_query)
    d = np.array(delays, float)

    def rate(a, b):
        return a / b if b else float("nan")

    return {
        "n_unswitched": len(unswitched),
        "false_trigger_episodes": sum(1 for tr in unswitched if tr.events),
        "false_trigger_rate": rate(sum(1 for tr in unswitched if tr.events), len(unswitched)),
        "n_switched": len(switched),
        "pre_switch_trigger_rate": rate(pre, len(switched)),
        "trigger_rate_after_switch": rate(len(delays), len(switched)),
        "delay_median": float(np.median(d)) if len(d) else float("nan"),
        "delay_p90": float(np.percentile(d, 90)) if len(d) else float("nan"),
        "auroc_score": auroc(np.concatenate(pos_s + [[]]), np.concatenate(neg_s + [[]])),
        "auroc_margin": auroc(np.concatenate(pos_m + [[]]), np.concatenate(neg_m + [[]])),
    }


def compare_thresholds(
    bank: Bank,
    episodes: list[LabelledEpisode],
    config: CoReConfig | None = None,
    kinds: tuple[str, ...] = THRESHOLD_KINDS,
) -> tuple[dict[str, dict], dict[str, list[EpisodeTrace]]]:
    """Run every episode under each threshold kind; return ({kind: metrics}, {kind: traces})."""
    metrics, traces = {}, {}
    for kind in kinds:
        det = Detector(bank, config, threshold=kind)
        traces[kind] = [run_episode(det, ep) for ep in episodes]
        metrics[kind] = summarize(traces[kind])
    return metrics, traces


def with_quantile(bank: Bank, q: float) -> Bank:
    """The bank with every tau_k re-set to the q-quantile of its own calibration scores
    (q = 1: the largest calibration score), and its config saying so."""
    if not 0.0 < q <= 1.0:
        raise ValueError(f"a threshold quantile must be in (0, 1], got {q}")
    tasks = {k: replace(tb, tau=float(np.quantile(tb.cal_scores, q))) for k, tb in bank.tasks.items()}
    config = {**bank.config, "tau_quantile": float(q)}
    # the digest follows the config, so replace_tasks refuses to merge banks of two quantiles
    return replace(bank, tasks=tasks, config=config, config_digest=CoReConfig.from_dict(config).digest())


def sweep_quantiles(
    bank: Bank, episodes: list[LabelledEpisode], quantiles: list[float], config: CoReConfig | None = None,
) -> list[dict]:
    """The fixed threshold's trade-off: for each quantile q of the calibration scores,
    ``summarize``'s metrics with tau_k at that quantile (the paper's rule is q = 0.95)."""
    rows = []
    for q in quantiles:
        b = with_quantile(bank, q)
        if config is not None:
            config = replace(config, tau_quantile=float(q))
        metrics, _ = compare_thresholds(b, episodes, config, kinds=("quantile",))
        rows.append({"quantile": float(q), **metrics["quantile"]})
    return rows


def _figure(size: tuple[float, float]):
    """A headless matplotlib figure (Agg canvas, 110 dpi) of ``size`` inches."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path: str | Path) -> Path:
    """Lay out ``fig`` and write it as a PNG at ``path`` (parents created)."""
    path = Path(path)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def plot_tradeoff(rows: list[dict], path: str | Path, title: str | None = None) -> Path:
    """Write a PNG of false-trigger episodes (unswitched) against the trigger rate after
    the switch, one point per quantile of ``sweep_quantiles``."""
    if not rows:
        raise ValueError("plot_tradeoff needs at least one quantile row")
    fig = _figure((5.5, 4.0))
    ax = fig.subplots()
    x = [r["false_trigger_episodes"] for r in rows]
    y = [r["trigger_rate_after_switch"] for r in rows]
    ax.plot(x, y, marker="o", color="C0")
    for r, xi, yi in zip(rows, x, y):
        ax.annotate(f"q={r['quantile']:g}", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=8)
    n = rows[0]["n_unswitched"]
    ax.set_xlabel(f"unswitched episodes with a false trigger (of {n})")
    ax.set_ylabel("switched episodes triggered after the switch")
    ax.set_ylim(0, 1.02)
    ax.set_xlim(left=-0.5)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=9)
    return _save_png(fig, path)


def format_comparison(metrics: dict[str, dict]) -> str:
    """A plain-text table of compare_thresholds' metrics, one column per kind."""
    kinds = list(metrics)
    rows = list(next(iter(metrics.values())))
    lines = [f"{'metric':28s}" + "".join(f"{k:>12s}" for k in kinds)]
    for r in rows:
        cells = []
        for k in kinds:
            v = metrics[k][r]
            cells.append(f"{v:12d}" if isinstance(v, int) else f"{v:12.3f}")
        lines.append(f"{r:28s}" + "".join(cells))
    return "\n".join(lines)


def plot_scores(traces: list[EpisodeTrace], path: str | Path, title: str | None = None) -> Path:
    """Write a PNG of s_t against the query index with tau_k(t), 0.9 tau_k(t) (plateau
    level), the switch query and the triggers; one panel per trace."""
    if not traces:
        raise ValueError("plot_scores needs at least one episode trace")
    fig = _figure((9.5, 2.2 * len(traces)))
    axes = fig.subplots(len(traces), 1, squeeze=False)[:, 0]
    for ax, tr in zip(axes, traces):
        t = np.arange(len(tr.scores))
        ax.plot(t, tr.scores, color="C0", lw=1.2, label="$s_t$ (Eq. 2)")
        ax.step(t, tr.thresholds, where="mid", color="C3", lw=1.0, label=f"$\\tau_k$ ({tr.kind})")
        ax.step(t, 0.9 * tr.thresholds, where="mid", color="C3", lw=0.7, ls=":", label="0.9 $\\tau_k$")
        if tr.switch_query is not None:
            ax.axvline(tr.switch_query, color="k", ls="--", lw=0.9, label=tr.event_label)
        for e in tr.events:
            ax.plot(e.query_index, e.score, marker="v", color="C1", ms=8, ls="none")
        ax.set_ylabel("score")
        ax.set_title(f"{tr.name} [{tr.kind}]: {len(tr.events)} trigger(s)", fontsize=9)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    axes[-1].set_xlabel("policy query t")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save_png(fig, path)
