"""The report's figures (matplotlib, Agg backend, PNG).

* timing figure: success per injection timing (shallow/mid/deep; the per-cell table's
  "Mean (per timing)" row), one line per method, one panel per policy;
* restoration by family: #Restored per episode per switch family and method (the bottom
  of the paper's mechanism ablation figure);
* planning vs physical time per recovery: median with a 90th-percentile whisker (the
  paper's "virtual probing versus physical execution" figure);
* trigger timing: each switch episode's first trigger step against its outcome, one panel
  per pair, the episode cap dotted (is a cell lost to late detection, none, or the recovery?).

Each function returns the path written, or None when the records hold no data for it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from corevla.bench.tables import ablation_stats, method_label, recovery_times, row_label, timing_series
from corevla.envs.langswitch.pairs import CAP, CAP_STACK_STACK, FAMILIES, PAIRS, TIMINGS

_PNG_META = {"Software": None}  # no matplotlib version in the file: same records -> same bytes


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_timing(records: list[dict], path: Path) -> Path | None:
    series = timing_series(records)
    series = {k: v for k, v in series.items() if v}
    if not series:
        return None
    plt = _plt()
    policies = sorted({p for p, _ in series})
    fig, axes = plt.subplots(1, len(policies), figsize=(4.2 * len(policies), 3.4), squeeze=False, sharey=True)
    x = np.arange(len(TIMINGS))
    for ax, pol in zip(axes[0], policies):
        for (p, m), s in sorted(series.items(), key=lambda kv: (kv[0][1] != "bare", kv[0][1])):
            if p != pol:
                continue
            ys = [s.get(t, np.nan) for t in TIMINGS]
            ax.plot(x, ys, marker="o", linestyle="--" if m == "bare" else "-", label=method_label(m))
        ax.set_xticks(x, list(TIMINGS))
        ax.set_ylim(0, 105)
        ax.set_title(pol)
        ax.set_xlabel("switch timing")
        ax.grid(alpha=0.3)
        ax.legend(loc="center left", fontsize=8)  # bare lies low, recovery methods high
    axes[0][0].set_ylabel("success (%), mean over pairs")
    fig.suptitle("Success per injection timing")
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata=_PNG_META)
    plt.close(fig)
    return Path(path)


def plot_restoration_by_family(records: list[dict], path: Path) -> Path | None:
    st = {k: v for k, v in ablation_stats(records).items() if v["restored_by_family"]}
    if not st:
        return None
    plt = _plt()
    keys = sorted(st, key=lambda k: (k[0], k[1] != "bare", k[1]))
    fig, ax = plt.subplots(figsize=(7.6, 3.4))
    x = np.arange(len(FAMILIES))
    w = 0.8 / len(keys)
    for i, k in enumerate(keys):
        ys = [st[k]["restored_by_family"].get(f, np.nan) for f in FAMILIES]
        ax.bar(x - 0.4 + w * (i + 0.5), ys, w, label=row_label(*k))
    ax.set_xticks(x, list(FAMILIES))
    ax.set_ylabel("#Restored per episode")
    ax.set_title("Restoration by switch family")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata=_PNG_META)
    plt.close(fig)
    return Path(path)


def plot_planning_vs_physical(records: list[dict], path: Path) -> Path | None:
    times = recovery_times(records)
    if not times:
        return None
    plt = _plt()
    keys = sorted(times, key=lambda k: (k[0], k[1]))
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    x = np.arange(len(keys))
    for j, (field, label) in enumerate((("planning_s", "virtual planning"), ("physical_s", "physical execution"))):
        med, lo, hi = [], [], []
        for k in keys:
            v = np.asarray(times[k][field], dtype=float)
            m = float(np.median(v)) if v.size else np.nan
            p90 = float(np.percentile(v, 90)) if v.size else np.nan
            med.append(m)
            lo.append(0.0)
            hi.append(p90 - m if v.size else 0.0)
        ax.bar(x + (j - 0.5) * 0.38, med, 0.38, yerr=[lo, hi], capsize=3, label=label)
    ax.set_xticks(x, [row_label(*k) for k in keys], fontsize=8)
    ax.set_ylabel("seconds per recovery")
    ax.set_title("Planning vs physical time (median, whisker: p90)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata=_PNG_META)
    plt.close(fig)
    return Path(path)


def first_trigger_step(r: dict) -> int | None:
    """The control step of the trigger that started an episode's first recovery (None: no
    recovery): the record's ``first_trigger_step``, else its first recovery's own field."""
    if not r.get("recoveries"):
        return None
    return r.get("first_trigger_step", r["recoveries"][0].get("trigger_step"))


def trigger_timing_figure(records: list[dict], tasks: list[str], path: Path, title: str | None = None) -> Path:
    """One panel per task: each valid episode's first trigger step (:func:`first_trigger_step`),
    successes above and failures below, episodes with no trigger right of the cap (dotted)."""
    plt = _plt()
    fig, axes = plt.subplots(len(tasks), 1, figsize=(7.5, 1.5 + 1.2 * len(tasks)), squeeze=False)
    for ax, task in zip(axes[:, 0], tasks):
        cap = CAP_STACK_STACK if task == "stack-stack" else CAP
        none_x = 1.1 * cap
        mine = [r for r in records if r["task"] == task and r.get("valid", True)]
        for outcome, y, colour in ((True, 1, "tab:green"), (False, 0, "tab:red")):
            steps = [none_x if (t := first_trigger_step(r)) is None else t for r in mine if r["success"] == outcome]
            jitter = 0.25 * ((np.arange(len(steps)) % 7) / 6 - 0.5)  # a fixed spread, no random draw
            ax.scatter(steps, y + jitter, s=14, color=colour, alpha=0.8)
        ax.axvline(cap, color="grey", lw=0.8, ls=":")
        ax.set_xlim(0, 1.18 * cap)
        ticks = list(range(0, cap + 1, cap // 6))
        ax.set_xticks(ticks + [none_x], [str(x) for x in ticks] + ["none"])
        ax.set_yticks([0, 1], ["failure", "success"])
        ax.set_ylim(-0.5, 1.5)
        ax.set_title(f"{task}: control step of the first trigger (dotted: the {cap}-step cap)", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, metadata=_PNG_META)
    plt.close(fig)
    return Path(path)


def plot_trigger_timing(records: list[dict], path: Path) -> Path | None:
    """:func:`trigger_timing_figure` of the first recovery method's switch episodes, every
    pair it ran (the report's figure)."""
    rec = [r for r in records if r.get("timing") and r.get("valid", True) and r["method"] != "bare"
           and "recoveries" in r]
    if not rec:
        return None
    pm = next(iter(dict.fromkeys((r["policy"], r["method"]) for r in rec)))
    mine = [r for r in rec if (r["policy"], r["method"]) == pm]
    tasks = [p.name for p in PAIRS if any(r["task"] == p.name for r in mine)]
    return trigger_timing_figure(mine, tasks, path, title=row_label(*pm))
