"""When CoRe's first trigger fired, against how the episode ended: is a cell's loss detection
delay, no detection at all, or the recovery itself?

    .venv/bin/python tools/trigger_timing.py results/core_s33_pairs_s44 --tasks pick-pick,place-place \
        [--figure docs/img/trigger_timing.png]

Per task, from a CoRe eval store: the episodes with no trigger (by outcome), and the
control step of the first recovery's trigger for the successes and the failures (min,
median, max). Since the episode cap counts policy steps (docs/core.md), a recovery that
starts late leaves the policy little of its 600 steps after the handoff.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import numpy as np

from corevla.bench.store import ResultStore


def timing_rows(records: list[dict], tasks: list[str]) -> list[dict]:
    """One row per task: counts by (outcome, recovered) and the first trigger's step range."""
    rows = []
    for task in tasks:
        mine = [r for r in records if r["task"] == task and r.get("valid", True)]
        if not mine:
            raise SystemExit(f"no valid episodes of {task!r} in the store")
        row = {"task": task, "episodes": len(mine)}
        for outcome in (True, False):
            name = "success" if outcome else "failure"
            rec = [r["recoveries"][0]["trigger_step"] for r in mine if r["success"] == outcome and r.get("recoveries")]
            row[f"{name}_untriggered"] = sum(1 for r in mine if r["success"] == outcome and not r.get("recoveries"))
            row[f"{name}_recovered"] = len(rec)
            row[f"{name}_trigger_steps"] = (min(rec), statistics.median(rec), max(rec)) if rec else None
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    def span(t):
        return "-" if t is None else f"{t[0]} / {t[1]:g} / {t[2]}"

    lines = ["| task | episodes | successes: no trigger | with a recovery | its trigger step (min / median / max) "
             "| failures: no trigger | with a recovery | its trigger step (min / median / max) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['episodes']} | {r['success_untriggered']} | {r['success_recovered']} | "
                     f"{span(r['success_trigger_steps'])} | {r['failure_untriggered']} | {r['failure_recovered']} | "
                     f"{span(r['failure_trigger_steps'])} |")
    return "\n".join(lines)


def figure(records: list[dict], tasks: list[str], path: Path) -> Path:
    """One panel per task: each episode's first trigger step, successes above and failures
    below, episodes with no trigger right of the episode cap (dotted)."""
    from corevla.bench.plots import _PNG_META, _plt
    from corevla.envs.langswitch.pairs import CAP, CAP_STACK_STACK

    plt = _plt()
    fig, axes = plt.subplots(len(tasks), 1, figsize=(7.5, 1.5 + 1.2 * len(tasks)), squeeze=False)
    for ax, task in zip(axes[:, 0], tasks):
        cap = CAP_STACK_STACK if task == "stack-stack" else CAP
        none_x = 1.1 * cap
        mine = [r for r in records if r["task"] == task and r.get("valid", True)]
        for outcome, y, colour in ((True, 1, "tab:green"), (False, 0, "tab:red")):
            steps = [r["recoveries"][0]["trigger_step"] if r.get("recoveries") else none_x
                     for r in mine if r["success"] == outcome]
            jitter = 0.25 * ((np.arange(len(steps)) % 7) / 6 - 0.5)  # a fixed spread, no random draw
            ax.scatter(steps, y + jitter, s=14, color=colour, alpha=0.8)
        ax.axvline(cap, color="grey", lw=0.8, ls=":")
        ax.set_xlim(0, 1.18 * cap)
        ax.set_xticks(list(range(0, cap + 1, cap // 6)) + [none_x],
                      [str(x) for x in range(0, cap + 1, cap // 6)] + ["none"])
        ax.set_yticks([0, 1], ["failure", "success"])
        ax.set_ylim(-0.5, 1.5)
        ax.set_title(f"{task}: control step of the first trigger (dotted: the {cap}-step cap)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, metadata=_PNG_META)
    plt.close(fig)
    return path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", help="a `corevla eval --method core` folder (episodes.jsonl)")
    ap.add_argument("--tasks", required=True, help="comma list of tasks (pairs), e.g. pick-pick,place-place")
    ap.add_argument("--figure", default=None, help="also write the trigger steps as a PNG here")
    a = ap.parse_args(argv)
    path = Path(a.store) / "episodes.jsonl"
    if not path.is_file():
        raise SystemExit(f"{path} does not exist: pass a folder written by `corevla eval --out DIR`")
    recs = [r for r in ResultStore(path).records() if r["method"] != "bare"]
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    print(markdown(timing_rows(recs, tasks)))
    if a.figure:
        print(f"figure: {figure(recs, tasks, Path(a.figure))}")


if __name__ == "__main__":
    main()
