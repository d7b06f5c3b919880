"""The paper's real-xArm6 table (Tab. "Real-world xArm6 results") with the stand-in on
LangSwitch, from committed stores: the same five conditions and the nominal row.

    .venv/bin/python tools/real_suite_table.py            # prints Markdown
    .venv/bin/python tools/real_suite_table.py --out F.md

Each condition pairs the bare policy (K = 1) with CoRe on the same seeds; every timing of
the store (shallow, mid, deep) counts, as the paper stratifies its 20 real trials over them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from corevla.bench.store import ResultStore

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
# condition, the paper's real counts (pi0.5, + CoRe, out of 20), the store ("switch": SWITCH_STORES), task
CONDITIONS = [
    ("Re-grounding (pick→pick)", (6, 18), "switch", "pick-pick"),
    ("Re-skilling (pick→push)", (1, 18), "switch", "pick-push"),
    ("Conflict (place→push)", (1, 18), "switch", "place-push"),
    ("Arm Collision (place)", (9, 17), "perturb_s33_s48_collision", "place+collision"),
    ("Scene Rearrangement (pick)", (4, 19), "perturb_s33_s48_rearrange", "pick+rearrange"),
]
SWITCH_STORES = ("bare_s33_pairs_s42", "core_s33_pairs_s54")  # the At a glance stores (issue 7)
NOMINAL = ("noswitch_s33_four_seed1000_s40", {"pick": 19, "place": 19, "push": 20})  # paper: of 20


def _records(store: str) -> list[dict]:
    """The sealed records of an eval store (``episodes.jsonl``) or a perturbation store."""
    name = "episodes.jsonl" if (RESULTS / store / "episodes.jsonl").is_file() else "results.jsonl"
    return ResultStore(RESULTS / store / name).records()


def paired(recs_a: list[dict], recs_b: list[dict], task: str) -> tuple[int, int, int]:
    """(successes of a, successes of b, n) over the seeds where both episodes are valid."""
    key = lambda r: (r["timing"], r["seed"])  # noqa: E731
    a = {key(r): r for r in recs_a if r["task"] == task and r["valid"]}
    b = {key(r): r for r in recs_b if r["task"] == task and r["valid"]}
    both = sorted(set(a) & set(b))
    if not both:
        raise SystemExit(f"no paired valid episodes of {task}: are the stores complete?")
    return sum(a[k]["success"] for k in both), sum(b[k]["success"] for k in both), len(both)


def table() -> str:
    bare_sw, core_sw = (_records(s) for s in SWITCH_STORES)
    lines = ["| condition | paper, real: π0.5 | + CoRe | Δ (pp) | here: stand-in | + CoRe | Δ (pp) |",
             "|---|---|---|---|---|---|---|"]
    for name, (p0, p1), store, task in CONDITIONS:
        if store == "switch":
            b, c, n = paired(bare_sw, core_sw, task)
        else:
            recs = _records(store)
            b, c, n = paired([r for r in recs if r["method"] == "bare"], [r for r in recs if r["method"] == "core"], task)
        lines.append(f"| {name} | {p0}/20 | {p1}/20 | {100 * (p1 - p0) / 20:+.0f} | {b}/{n} | {c}/{n} | "
                     f"{100 * (c - b) / n:+.0f} |")
    nom = _records(NOMINAL[0])
    cells = []
    for skill, paper in NOMINAL[1].items():
        eps = [r for r in nom if r["task"] == skill and r["valid"]]
        cells.append(f"{skill} {paper}/20 against {sum(r['success'] for r in eps)}/{len(eps)}")
    return "\n".join(lines) + "\n\nNominal (no switch, no perturbation), paper against here: " + ", ".join(cells) + ".\n"


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, help="also write the Markdown here")
    args = ap.parse_args()
    md = table()
    print(md)
    if args.out:
        args.out.write_text(md)
