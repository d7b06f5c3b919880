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

from corevla.bench.plots import first_trigger_step
from corevla.bench.report import load_runs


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
            rec = [first_trigger_step(r) for r in mine if r["success"] == outcome and r.get("recoveries")]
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
    """The steps as a PNG (``corevla report`` draws the same figure, ``trigger_timing.png``)."""
    from corevla.bench.plots import trigger_timing_figure  # matplotlib only when a figure is asked for

    return trigger_timing_figure(records, tasks, path)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", help="a `corevla eval --method core` folder (episodes.jsonl)")
    ap.add_argument("--tasks", required=True, help="comma list of tasks (pairs), e.g. pick-pick,place-place")
    ap.add_argument("--figure", default=None, help="also write the trigger steps as a PNG here")
    a = ap.parse_args(argv)
    try:
        runs = load_runs([Path(a.store)])[0]  # the store's checked records, as `corevla report` reads them
    except FileNotFoundError as e:
        raise SystemExit(str(e)) from None
    recs = [r for r, _ in runs if r["method"] != "bare"]
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    print(markdown(timing_rows(recs, tasks)))
    if a.figure:
        print(f"figure: {figure(recs, tasks, Path(a.figure))}")


if __name__ == "__main__":
    main()
