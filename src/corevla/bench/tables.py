"""The paper's LangSwitch table from episode records.

Per switch pair: mean +- sample std across the timings of the per-timing success rates;
Switch: the same over the per-timing averages of the nine pairs; No-Switch: mean over
the five base skills; All: macro average over the 14 settings (5 skills + 9 pairs).
"""

from __future__ import annotations

import csv
import io
import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from corevla.envs.langswitch.instructions import SKILLS
from corevla.envs.langswitch.pairs import FAMILIES, PAIRS, TIMINGS

ABBR = {"pick": "Pk", "push": "Ps", "place": "Pc", "pull": "Pl", "stack": "St"}


def pair_label(name: str) -> str:
    a, b = name.split("-")
    return f"{ABBR[a]}→{ABBR[b]}"


def _rate(recs: list[dict]) -> float | None:
    return 100.0 * float(np.mean([r["success"] for r in recs])) if recs else None


def _mean_std(xs: list[float]) -> str:
    if not xs:
        return "–"
    if len(xs) == 1:
        return f"{xs[0]:.1f}"
    return f"{np.mean(xs):.1f}±{np.std(xs, ddof=1):.1f}"


def cells(records: list[dict]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in records:
        if r.get("valid", True):
            out[(r["policy"], r["method"], r["task"], r.get("timing"))].append(r)
    return out


def langswitch_table(records: list[dict]) -> str:
    """Markdown table in the layout of the paper's LangSwitch table (see :func:`langswitch_rows`)."""
    t = langswitch_rows(records)
    lines = ["| " + " | ".join(t.header) + " |", "|" + "---|" * len(t.header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in t.rows])


def per_cell_table(records: list[dict]) -> str:
    """Success rate and episode count per (policy, method, task, timing) cell."""
    c = cells(records)
    lines = ["| Policy | Method | Task | Timing | Valid episodes | Success (%) |", "|---|---|---|---|---|---|"]
    for (pol, meth, task, timing), recs in sorted(c.items(), key=lambda kv: tuple(str(x) for x in kv[0])):
        lines.append(f"| {pol} | {meth} | {task} | {timing or '–'} | {len(recs)} | {_rate(recs):.1f} |")
    return "\n".join(lines)


def summary_markdown(records: list[dict], title: str = "LangSwitch") -> str:
    n_valid = sum(1 for r in records if r.get("valid", True))
    n_invalid = len(records) - n_valid
    return (
        f"# {title}\n\nSuccess rate (%). {n_valid} valid episodes ({n_invalid} invalid seeds skipped).\n\n"
        + langswitch_table(records)
        + "\n\n## Per cell\n\n"
        + per_cell_table(records)
        + "\n"
    )


# ---------------------------------------------------------------------------------------
# Structured tables for `corevla report` (Markdown, CSV and HTML from the same rows).
# Added for the report; the functions above keep their behaviour.
# ---------------------------------------------------------------------------------------
METHOD_LABELS = {
    "bare": "Bare",
    "core": "CoRe",
    "episode-reset": "Episode Reset",
    "anchor-rollback": "Anchor Rollback",
    "core-no-subset": "CoRe w/o Sub",
}
NO_SWITCH_ORDER = ("pick", "push", "place", "pull", "stack")  # the paper's No-Switch table rows
TIMING_LETTER = {"shallow": "S", "mid": "M", "deep": "D"}
DASH = "–"


CONFORMAL_SUFFIX = "+conformal"  # a recovery method detecting with SAFE's functional band
ORACLE_SUFFIX = "+oracle"  # detection ablation: the first query after the switch triggers
# Eq. 4's unchanged-instruction d_t in TCP space (CoReConfig.anchor_space = "tcp"), the
# paper's LIBERO form; the default is joint space
TCP_SUFFIX = "+tcp"
SUFFIX_NOTES = {CONFORMAL_SUFFIX: "conformal", ORACLE_SUFFIX: "oracle trigger",
                TCP_SUFFIX: "TCP-space anchor"}  # label order
# suffixes that once existed, and what to write instead
RETIRED_SUFFIXES = {"+joint": "the joint-space anchor is the default since session 49: drop '+joint' "
                              "(e.g. core); '+tcp' gives the TCP-space form that plain 'core' ran before"}


def split_method(method: str) -> tuple[str, frozenset[str]]:
    """``core+oracle+conformal`` -> ("core", {"+conformal", "+oracle"}): the method's suffixes,
    each stripped at most once from the end, in any order (validated by ``parse_method``)."""
    base, flags = method, set()
    while suffix := next((x for x in SUFFIX_NOTES if base.endswith(x) and x not in flags), None):
        flags.add(suffix)
        base = base[: -len(suffix)]
    return base, frozenset(flags)


def method_label(method: str) -> str:
    """``CoRe``, ``CoRe (conformal)``, ``CoRe (oracle trigger)``, ``CoRe (conformal, oracle trigger)``."""
    base, flags = split_method(method)
    notes = [note for suffix, note in SUFFIX_NOTES.items() if suffix in flags]
    label = METHOD_LABELS.get(base, base)
    return f"{label} ({', '.join(notes)})" if notes else label


def row_label(policy: str, method: str) -> str:
    """`pi0` for the bare policy, `pi0 + CoRe` for a method around it (the paper's rows)."""
    return policy if method == "bare" else f"{policy} + {method_label(method)}"


@dataclass
class Table:
    """A titled table of strings; ``notes`` are printed under it."""

    title: str
    header: list[str]
    rows: list[list[str]]
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        lines = ["| " + " | ".join(self.header) + " |", "|" + "---|" * len(self.header)]
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        if not self.rows:
            lines.append("| " + " | ".join(["(no episodes)"] + [""] * (len(self.header) - 1)) + " |")
        notes = "".join(f"\n\n{n}" for n in self.notes)
        return f"## {self.title}\n\n" + "\n".join(lines) + notes + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.header)
        w.writerows(self.rows)
        return buf.getvalue()


def _fmt(x: float | None, nd: int = 1) -> str:
    return DASH if x is None else f"{x:.{nd}f}"


def _policy_methods(records: list[dict]) -> list[tuple[str, str]]:
    """(policy, method) pairs in a stable order: policies sorted, bare first."""
    pm = {(r["policy"], r["method"]) for r in records if r.get("valid", True)}
    return sorted(pm, key=lambda k: (k[0], k[1] != "bare", k[1]))


def langswitch_rows(records: list[dict]) -> Table:
    """The paper's LangSwitch table: rows of (policy, method), cells as strings."""
    c = cells(records)
    head = ["Policy", "Method", "No-Switch"] + [pair_label(p.name) for p in PAIRS] + ["Switch", "All"]
    fam = ["", "", ""] + [p.family for p in PAIRS] + ["", ""]
    rows = [fam]
    for pol, meth in sorted({(k[0], k[1]) for k in c}):
        skill_rates = [x for x in (_rate(c.get((pol, meth, s, None), [])) for s in SKILLS) if x is not None]
        cols, pair_means, per_timing = [], [], defaultdict(list)
        for p in PAIRS:
            rates = []
            for t in TIMINGS:
                r = _rate(c.get((pol, meth, p.name, t), []))
                if r is not None:
                    rates.append(r)
                    per_timing[t].append(r)
            cols.append(_mean_std(rates))
            if rates:
                pair_means.append(float(np.mean(rates)))
        switch = _mean_std([float(np.mean(v)) for v in per_timing.values() if v])
        settings = skill_rates + pair_means
        rows.append([pol, meth, _fmt(float(np.mean(skill_rates)) if skill_rates else None)] + cols
                    + [switch, _fmt(float(np.mean(settings)) if settings else None)])  # fmt: skip
    return Table(
        "LangSwitch success rate (%)",
        head,
        rows,
        [
            "Per-pair cells and Switch: mean ± sample std across the timings (shallow, mid, deep). "
            "No-Switch: mean over the base skills; All: macro average over the settings present "
            "(5 No-Switch + 9 pairs in the full protocol)."
        ],
    )


def per_cell_paper_table(records: list[dict]) -> Table:
    """Per-cell success (%) in the paper's layout: Family, Pair, then S/M/D per method."""
    c = cells(records)
    pms = _policy_methods([r for r in records if r.get("timing")])
    methods = sorted({m for _, m in pms}, key=lambda m: (m != "bare", m))
    head = ["Policy", "Family", "Pair"] + [f"{method_label(m)} {TIMING_LETTER[t]}" for m in methods for t in TIMINGS]
    rows = []
    for pol in sorted({p for p, _ in pms}):
        per_timing: dict[tuple[str, str], list[float]] = defaultdict(list)
        for p in PAIRS:
            vals, any_ = [], False
            for m in methods:
                for t in TIMINGS:
                    recs = c.get((pol, m, p.name, t), [])
                    r = _rate(recs)
                    any_ |= r is not None
                    if r is not None:
                        per_timing[(m, t)].append(r)
                    vals.append(f"{_fmt(r)} ({len(recs)})" if r is not None else DASH)
            if any_:
                rows.append([pol, p.family, p.name.replace("-", "→")] + vals)
        mean = [_fmt(float(np.mean(per_timing[(m, t)])) if per_timing[(m, t)] else None) for m in methods for t in TIMINGS]
        rows.append([pol, "Mean (per timing)", ""] + mean)
    return Table(
        "LangSwitch per-cell success rate (%)",
        head,
        rows,
        ["Each cell: success rate over its valid episodes (count in parentheses). S/M/D: shallow/mid/deep switch timing."],
    )


def no_switch_table(records: list[dict]) -> Table:
    """No-Switch per-skill success (%), one column per (policy, method), with the Mean row."""
    c = cells(records)
    pms = _policy_methods([r for r in records if r.get("timing") is None and r["task"] in SKILLS])
    head = ["Skill"] + [row_label(p, m) for p, m in pms]
    rows, cols = [], defaultdict(list)
    for s in NO_SWITCH_ORDER if pms else ():  # no No-Switch episodes: no rows, the page says so
        row = [s]
        for pm in pms:
            recs = c.get((*pm, s, None), [])
            r = _rate(recs)
            if r is not None:
                cols[pm].append(r)
            row.append(f"{_fmt(r)} ({len(recs)})" if r is not None else DASH)
        rows.append(row)
    if pms:
        rows.append(["Mean"] + [_fmt(float(np.mean(cols[pm])) if cols[pm] else None) for pm in pms])
    return Table("No-Switch per-skill success rate (%)", head, rows,
                 ["Episode counts in parentheses. Mean: over the skills present."])  # fmt: skip


def _switch_records(records: list[dict]) -> list[dict]:
    return [r for r in records if r.get("valid", True) and r.get("timing")]


def _has_recovery(r: dict) -> bool:
    recs = r.get("recoveries")
    return bool(recs) if recs is not None else r.get("post_handoff_steps") is not None


def ablation_stats(records: list[dict]) -> dict[tuple[str, str], dict]:
    """Per (policy, method) over switch episodes: SR (macro over cells), #Restored per episode,
    post-handoff steps (episodes with >= 1 recovery that end in success; mean per cell, then
    macro average over cells), as defined in the paper's Appendix "Evaluation Metrics"."""
    by_pm: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in _switch_records(records):
        by_pm[(r["policy"], r["method"])].append(r)
    out = {}
    for pm, recs in by_pm.items():
        cellwise: dict[tuple, list[dict]] = defaultdict(list)
        for r in recs:
            cellwise[(r["task"], r["timing"])].append(r)
        sr = float(np.mean([_rate(v) for v in cellwise.values()]))
        restored = [r["n_restored"] for r in recs if r.get("n_restored") is not None]
        post_cells = []
        for v in cellwise.values():
            steps = [r["post_handoff_steps"] for r in v if r.get("success") and _has_recovery(r) and r.get("post_handoff_steps") is not None]
            if steps:
                post_cells.append(float(np.mean(steps)))
        fam: dict[str, list[float]] = defaultdict(list)
        for r in recs:
            if r.get("n_restored") is not None:
                fam[r["family"]].append(r["n_restored"])
        out[pm] = dict(
            sr=sr,
            n_episodes=len(recs),
            restored=float(np.mean(restored)) if restored else None,
            post_handoff=float(np.mean(post_cells)) if post_cells else None,
            restored_by_family={f: float(np.mean(fam[f])) for f in FAMILIES if fam[f]},
        )
    return out


def ablation_table(records: list[dict]) -> Table:
    """The mechanism ablation table: SR, #Restored per episode, post-handoff steps."""
    st = ablation_stats(records)
    rows = [
        [pol, method_label(m), _fmt(s["sr"]), _fmt(s["restored"], 2), _fmt(s["post_handoff"]), str(s["n_episodes"])]
        for (pol, m), s in sorted(st.items(), key=lambda kv: (kv[0][0], kv[0][1] != "bare", kv[0][1]))
    ]
    return Table(
        "Mechanism ablation",
        ["Policy", "Method", "SR (%)", "#Restored", "Post-hand Steps", "Episodes"],
        rows,
        [
            "Over the valid switch episodes of each method. SR: macro average over (pair, timing) cells. "
            "#Restored: objects physically restored per episode (record field `n_restored`). Post-hand Steps: "
            "control steps after the first trigger excluding recovery motion (`post_handoff_steps`), over episodes "
            f"with >= 1 recovery that end in success, mean per cell then macro average. {DASH}: not in the records."
        ],
    )


def mcnemar_exact_p(gained: int, lost: int) -> float:
    """Two-sided exact McNemar p-value of ``gained`` vs ``lost`` discordant pairs: the
    binomial test of ``min(gained, lost)`` successes in ``gained + lost`` fair trials."""
    if gained < 0 or lost < 0:
        raise ValueError(f"discordant pair counts must be >= 0, got gained={gained}, lost={lost}")
    n = gained + lost
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(gained, lost) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def _switch_outcomes(records: list[dict]) -> dict[tuple[str, str], dict[tuple, bool]]:
    """Per (policy, method), the success of each valid switch episode keyed (task, timing, seed)."""
    runs: dict[tuple[str, str], dict[tuple, bool]] = defaultdict(dict)
    for r in _switch_records(records):
        runs[(r["policy"], r["method"])][(r["task"], r["timing"], r["seed"])] = bool(r["success"])
    return runs


def paired_outcomes(baseline: dict[tuple, bool], other: dict[tuple, bool]) -> dict[str, list[int]]:
    """Per switch pair (and "switch" over all nine), the paired outcomes of ``other`` against
    ``baseline`` (outcomes from :func:`_switch_outcomes`) on the episodes both ran.
    Returns {pair: [paired episodes, gained, lost]}; gained = ``other`` succeeds where
    ``baseline`` fails."""
    out: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0])
    for key in sorted(set(baseline) & set(other)):
        for name in (key[0], "switch"):
            cell = out[name]
            cell[0] += 1
            cell[1] += int(other[key] and not baseline[key])
            cell[2] += int(baseline[key] and not other[key])
    return dict(out)


def paired_table(records: list[dict]) -> Table:
    """Every two methods of a policy on their paired switch episodes: gained / lost per pair,
    and the exact McNemar p-value overall. The baseline of a row is the method that sorts
    first (``bare`` before all others, then by name: :func:`_policy_methods`)."""
    runs = _switch_outcomes(records)
    pms = _policy_methods(_switch_records(records))
    rows = []
    for i, base in enumerate(pms):
        for other in pms[i + 1:]:
            if other[0] != base[0]:
                continue
            po = paired_outcomes(runs[base], runs[other])
            if not po:
                continue
            n, g, lo = po["switch"]
            cols = [f"{po[p.name][1]}/{po[p.name][2]}" if p.name in po else DASH for p in PAIRS]
            rows.append([base[0], f"{method_label(other[1])} vs {method_label(base[1])}"] + cols
                        + [f"{g}/{lo}", f"{mcnemar_exact_p(g, lo):.3g}", str(n)])
    return Table(
        "Paired comparison on the same episodes",
        ["Policy", "Methods"] + [pair_label(p.name) for p in PAIRS] + ["Switch", "McNemar p", "Paired episodes"],
        rows,
        [
            "Episodes paired by (pair, timing, seed) across the two methods' runs. Cells: gained / lost, i.e. "
            "episodes the first-named method solves and the second does not, and the reverse. McNemar p: "
            "two-sided exact test on all paired switch episodes. Every two methods of a policy are compared; "
            "the second-named is the one that sorts first (`bare`, then by name)."
        ],
    )


def restored_by_family_table(records: list[dict]) -> Table:
    st = ablation_stats(records)
    rows = [
        [pol, method_label(m)] + [_fmt(s["restored_by_family"].get(f), 2) for f in FAMILIES]
        for (pol, m), s in sorted(st.items(), key=lambda kv: (kv[0][0], kv[0][1] != "bare", kv[0][1]))
    ]
    return Table("#Restored per episode by switch family", ["Policy", "Method", *FAMILIES], rows)


def timing_series(records: list[dict]) -> dict[tuple[str, str], dict[str, float]]:
    """Per (policy, method): per timing, the mean over pairs of per-cell success (the paper's
    "Mean (per timing)" row)."""
    c = cells(records)
    out: dict[tuple[str, str], dict[str, float]] = {}
    for pol, meth in _policy_methods(_switch_records(records)):
        series = {}
        for t in TIMINGS:
            rates = [r for r in (_rate(c.get((pol, meth, p.name, t), [])) for p in PAIRS) if r is not None]
            if rates:
                series[t] = float(np.mean(rates))
        out[(pol, meth)] = series
    return out


LANGSWITCH_CONTROL_DT = 0.05  # s per control step (20 Hz)


def recovery_times(records: list[dict]) -> dict[tuple[str, str], dict[str, list[float]]]:
    """Per (policy, method): planning_s and physical_s per recovery, from the ``recoveries``
    items (physical time from ``physical_s``, else ``physical_steps`` x 0.05 s), or from the
    record's own fields when it has no ``recoveries`` list."""
    out: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: {"planning_s": [], "physical_s": []})
    for r in records:
        if not r.get("valid", True):
            continue
        items = r.get("recoveries")
        items = items if items is not None else [r]
        for it in items:
            if not isinstance(it, dict):
                continue
            phys = it.get("physical_s")
            if phys is None and it.get("physical_steps") is not None and it is not r:
                phys = it["physical_steps"] * LANGSWITCH_CONTROL_DT
            for k, v in (("planning_s", it.get("planning_s")), ("physical_s", phys)):
                if v is not None:
                    out[(r["policy"], r["method"])][k].append(float(v))
    return {k: v for k, v in out.items() if v["planning_s"] or v["physical_s"]}


def _pct(xs: list[float], q: float) -> str:
    return DASH if not xs else f"{np.percentile(xs, q):.0f}"


def detection_table(records: list[dict]) -> Table:
    """Online detection as the recovery methods saw it, per (policy, method) and switch family
    plus the unswitched episodes: episodes, share with a trigger after the switch, delay from
    the switch to the first recovery trigger (control steps, median and p90), episodes with a
    false trigger (before a switch, or in an unswitched episode), queries left unscored (a
    task without a bank)."""
    groups: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for r in records:
        if r.get("valid", True) and r["method"] != "bare" and "n_triggers" in r:
            groups[(r["policy"], r["method"], r["family"] if r.get("timing") else "no switch")].append(r)
    order = {f: i for i, f in enumerate([*FAMILIES, "no switch"])}
    rows = []
    for (pol, m, fam), recs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], order.get(kv[0][2], 99))):
        switched = fam != "no switch"
        fired = [r for r in recs if r.get("first_trigger_step") is not None]
        delay = [r["first_trigger_step"] - r["switch_tick"] for r in fired if r.get("switch_tick") is not None]
        rows.append([pol, method_label(m), fam, str(len(recs)),
                     _fmt(100.0 * len(fired) / len(recs)) if switched else DASH,
                     _pct(delay, 50) if switched else DASH, _pct(delay, 90) if switched else DASH,
                     str(sum(1 for r in recs if r.get("false_triggers"))),
                     str(sum(int(r.get("unscored_queries") or 0) for r in recs))])
    return Table(
        "Detection",
        ["Policy", "Method", "Family", "Episodes", "Triggered after switch (%)", "Delay median (steps)",
         "Delay p90 (steps)", "Episodes with false triggers", "Unscored queries"],
        rows,
        ["Delay: control steps from the switch to the first trigger that starts a recovery (the policy queries "
         "every N steps). False trigger: a trigger before the switch or in an unswitched episode (it starts no "
         "recovery). Unscored: queries under a skill the detection bank has no model for."],
    )
