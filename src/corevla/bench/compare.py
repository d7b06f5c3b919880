"""Two runs of the same episodes side by side: did a rerun reproduce? (``corevla compare A B``)

Episodes of the two evaluation folders are matched by (task, timing, seed), whatever their
method or policy, so the same call compares a rerun on another machine, a code change, or
two methods. Per cell (switch pair or No-Switch skill) and overall it counts the matched
episodes, each run's successes, how many have the same outcome and the same step count, and
the episodes B solves that A does not (gained) and the reverse (lost), with the exact
McNemar p-value of the two (:func:`corevla.bench.tables.mcnemar_exact_p`). Every episode
that differs in validity, outcome, steps, recoveries or objects restored is listed.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path

from corevla.bench.report import load_runs
from corevla.bench.tables import Table, mcnemar_exact_p, pair_label
from corevla.envs.langswitch.instructions import SKILLS
from corevla.envs.langswitch.pairs import PAIRS

# Fields of a record compared episode by episode; the first two decide "same outcome".
COMPARED = ("valid", "success", "steps", "n_recoveries", "n_restored")


class CompareError(ValueError):
    """The two folders cannot be compared; the message says why and what to pass instead."""


def _key(r: dict) -> tuple:
    return (r["task"], r.get("timing"), int(r["seed"]))


def _n_recoveries(r: dict) -> int | None:
    if "n_recoveries" in r:
        return int(r["n_recoveries"])
    return len(r["recoveries"]) if isinstance(r.get("recoveries"), list) else None


def _fields(r: dict) -> dict:
    return dict(valid=bool(r.get("valid", True)), success=bool(r["success"]), steps=int(r["steps"]),
                n_recoveries=_n_recoveries(r), n_restored=r.get("n_restored"))


@dataclass
class CellCount:
    """Counts of one cell over its matched episodes (both valid, for the outcome columns)."""

    matched: int = 0
    both_valid: int = 0
    success_a: int = 0
    success_b: int = 0
    same_outcome: int = 0
    same_steps: int = 0
    gained: int = 0
    lost: int = 0

    def add(self, a: dict, b: dict) -> None:
        self.matched += 1
        if not (a["valid"] and b["valid"]):
            return
        self.both_valid += 1
        self.success_a += a["success"]
        self.success_b += b["success"]
        self.same_outcome += a["success"] == b["success"]
        self.same_steps += a["success"] == b["success"] and a["steps"] == b["steps"]
        self.gained += b["success"] and not a["success"]
        self.lost += a["success"] and not b["success"]


@dataclass
class Comparison:
    """What :func:`compare_runs` found; ``differences`` lists every episode that differs."""

    label_a: str
    label_b: str
    cells: dict[str, CellCount]
    differences: list[dict] = field(default_factory=list)
    only_a: int = 0
    only_b: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return not self.differences and not self.only_a and not self.only_b

    def table(self) -> Table:
        header = ["Cell", "Matched", "SR A (%)", "SR B (%)", "Same outcome", "Same outcome and steps",
                  "B gained / lost", "McNemar p"]
        rows = []
        for name, c in self.cells.items():
            n = c.both_valid
            sr = (lambda k: f"{100.0 * k / n:.1f}") if n else (lambda k: "–")
            rows.append([name, str(c.matched), sr(c.success_a), sr(c.success_b), f"{c.same_outcome}/{n}",
                         f"{c.same_steps}/{n}", f"{c.gained}/{c.lost}", f"{mcnemar_exact_p(c.gained, c.lost):.3g}"])
        notes = [f"A: {self.label_a}. B: {self.label_b}. Episodes matched by (task, timing, seed); the outcome "
                 "columns count the matched episodes valid in both runs. Same outcome and steps: the same success "
                 "and the same number of control steps. McNemar p: two-sided exact test of gained against lost.",
                 f"{len(self.differences)} matched episodes differ in one of {', '.join(COMPARED)}; "
                 f"{self.only_a} episodes are only in A, {self.only_b} only in B."] + self.notes
        return Table("Run against run on the same episodes", header, rows, notes)

    def differences_csv(self) -> str:
        buf = io.StringIO()
        cols = ["task", "timing", "seed"] + [f"{f}_{s}" for f in COMPARED for s in "ab"]
        w = csv.DictWriter(buf, cols, lineterminator="\n")
        w.writeheader()
        for d in self.differences:
            w.writerow(d)
        return buf.getvalue()


def _cell_name(task: str, timing: str | None) -> str:
    return pair_label(task) if timing is not None else f"No-Switch {task}"


def _order(names: set[str]) -> list[str]:
    ranked = [pair_label(p.name) for p in PAIRS] + [f"No-Switch {s}" for s in SKILLS]
    return [n for n in ranked if n in names] + sorted(names - set(ranked))


def _load(d: Path) -> tuple[dict[tuple, dict], list[str]]:
    pairs, infos = load_runs([d])
    problems = [f"{d}: {p}" for i in infos for p in i.problems]
    recs: dict[tuple, dict] = {}
    for r, _ in pairs:
        recs.setdefault(_key(r), r)
    return recs, problems


def _label(d: Path, recs: dict[tuple, dict]) -> str:
    """The folder and the method / policy of its records, e.g. ``runs/a (core / pi0)``."""
    return f"{d} ({', '.join(sorted({r['method'] + ' / ' + r['policy'] for r in recs.values()}))})"


def compare_runs(dir_a: Path, dir_b: Path) -> Comparison:
    """Compare the records of two ``corevla eval`` folders episode by episode."""
    a, prob_a = _load(Path(dir_a))
    b, prob_b = _load(Path(dir_b))
    for d, recs in ((dir_a, a), (dir_b, b)):
        if not recs:
            raise CompareError(f"{d} holds no episode record yet: run `corevla eval --out {d}` first")
    common = sorted(set(a) & set(b), key=lambda k: (k[0], str(k[1]), k[2]))
    if not common:
        raise CompareError(f"{dir_a} and {dir_b} share no episode (task, timing, seed): compare two runs of the "
                           "same cells and seeds, e.g. two `corevla eval` runs with the same --pairs/--skills, "
                           "--timings, --episodes and --seed-start")
    per: dict[str, CellCount] = {}
    switch, noswitch = CellCount(), CellCount()
    diffs = []
    for k in common:
        fa, fb = _fields(a[k]), _fields(b[k])
        name = _cell_name(k[0], k[1])
        per.setdefault(name, CellCount()).add(fa, fb)
        (switch if k[1] is not None else noswitch).add(fa, fb)
        if fa != fb:
            diffs.append(dict(task=k[0], timing=k[1], seed=k[2],
                              **{f"{f}_{s}": (fa if s == "a" else fb)[f] for f in COMPARED for s in "ab"}))
    cells = {n: per[n] for n in _order(set(per))}
    if switch.matched:
        cells["Switch (all pairs)"] = switch
    if noswitch.matched:
        cells["No-Switch (all skills)"] = noswitch
    notes = [f"store problems (records not used): {'; '.join(prob_a + prob_b)}"] if prob_a or prob_b else []
    return Comparison(_label(dir_a, a), _label(dir_b, b), cells, diffs,
                      only_a=len(set(a) - set(b)), only_b=len(set(b) - set(a)), notes=notes)


def write_comparison(c: Comparison, out: Path) -> None:
    """``compare.md``, ``compare.csv`` and ``differences.csv`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    t = c.table()
    (out / "compare.md").write_text(t.markdown())
    (out / "compare.csv").write_text(t.csv())
    (out / "differences.csv").write_text(c.differences_csv())
