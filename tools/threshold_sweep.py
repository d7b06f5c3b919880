"""The paper's threshold sensitivity (App. "Ablation Protocols", "Threshold Sensitivity"):
CoRe with another anchor-divergence threshold delta (Eq. 3-4) or trajectory-equivalence
threshold epsilon (Eq. 7), everything else as in ``CoReConfig``.

Each candidate is a method of one's own (``--method FILE.py:FACTORY``), so that every
candidate plays the same manifest episodes (seeds, switch ticks, policy noise)::

    M=tools/threshold_sweep.py
    .venv/bin/corevla eval --policy checkpoints/minivla_s33_robotface250 \\
        --method $M:delta_0p03,$M:delta_0p09,$M:delta_0p15,$M:delta_0p24,$M:eps_0p016,$M:eps_0p2 \\
        --pairs pick-push,place-pull,push-pull,place-push --timings mid --episodes 6 \\
        --seed-start 500 --validity static --workers 2 --out runs/delta_sweep
    .venv/bin/python tools/threshold_sweep.py runs/delta_sweep --out runs/delta_sweep/sweep.png

The second command prints success, objects restored per episode and post-handoff steps per
candidate (the report's mechanism-ablation statistics) and plots them against the threshold.
``delta_0p09`` is plain CoRe (both defaults), so it is also the epsilon sweep's 0.05 point.
The paper sweeps on validation seeds 500-800, 90 episodes per candidate; delta peaks at
0.09, epsilon has a plateau over 0.016-0.050.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

DELTAS = (0.03, 0.06, 0.09, 0.12, 0.15, 0.24)  # anchor_delta candidates (the paper's default 0.09)
EPSILONS = (0.008, 0.016, 0.05, 0.1, 0.2)  # subset_eps candidates (the paper's default 0.050)
FIELD = {"delta": "anchor_delta", "eps": "subset_eps"}
DEFAULT = {"delta": 0.09, "eps": 0.05}  # CoReConfig's (the paper's): that candidate is plain CoRe


def _name(kind: str, value: float) -> str:
    return f"{kind}_{value:g}".replace(".", "p")


def core_with(policy, bank, **overrides):
    """CoRe around ``policy`` with ``CoReConfig`` fields replaced (e.g. ``anchor_delta=0.15``)."""
    from corevla.config import CoReConfig
    from corevla.core import CoReController
    from corevla.detect import load_bank

    if bank is None:
        raise ValueError("CoRe needs a detection bank: pass --bank or use a policy with one beside it")
    return CoReController(policy, load_bank(bank), config=dataclasses.replace(CoReConfig(), **overrides))


def _factory(kind: str, value: float):
    def make(policy, bank=None):
        return core_with(policy, bank, **{FIELD[kind]: value})

    make.__doc__ = f"CoRe with {FIELD[kind]} = {value}"
    return make


for _kind, _values in (("delta", DELTAS), ("eps", EPSILONS)):
    for _v in _values:
        globals()[_name(_kind, _v)] = _factory(_kind, _v)


def candidate(method: str) -> tuple[str, float] | None:
    """(``delta`` or ``eps``, value) of a method string naming one of this file's factories."""
    m = re.search(r"threshold_sweep\.py:(delta|eps)_([0-9p]+)$", method)
    return (m.group(1), float(m.group(2).replace("p", "."))) if m else None


def sweep_table(records: list[dict]) -> list[dict]:
    """Per candidate: kind, value, success (%, macro over cells), restored per episode,
    post-handoff steps and episodes (``tables.ablation_stats``), sorted by kind and value.
    A candidate at its kind's default is plain CoRe, so it also stands as the other kind's
    default point when that sweep has none of its own."""
    from corevla.bench.tables import ablation_stats

    rows = []
    for (_, method), s in ablation_stats(records).items():
        c = candidate(method)
        if c is not None:
            rows.append(dict(kind=c[0], value=c[1], sr=s["sr"], restored=s["restored"],
                             post_handoff=s["post_handoff"], episodes=s["n_episodes"]))
    for r in list(rows):
        other = "eps" if r["kind"] == "delta" else "delta"
        if r["value"] == DEFAULT[r["kind"]] and not any(x["kind"] == other and x["value"] == DEFAULT[other] for x in rows):
            if any(x["kind"] == other for x in rows):
                rows.append(dict(r, kind=other, value=DEFAULT[other]))
    return sorted(rows, key=lambda r: (r["kind"], r["value"]))


def plot(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = [k for k in ("delta", "eps") if any(r["kind"] == k for r in rows)]
    fig, axes = plt.subplots(1, len(kinds), figsize=(5.2 * len(kinds), 3.6), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        mine = [r for r in rows if r["kind"] == kind]
        xs = [r["value"] for r in mine]
        ax.plot(xs, [r["sr"] for r in mine], "o-", color="tab:blue", label="success (%)")
        ax.set_xlabel({"delta": "anchor-divergence threshold delta", "eps": "trajectory-equivalence epsilon"}[kind])
        ax.set_ylabel("success (%)", color="tab:blue")
        ax.set_ylim(0, 105)
        ax.axvline(DEFAULT[kind], color="grey", ls=":", lw=1)
        ax2 = ax.twinx()
        restored = [r["restored"] or 0 for r in mine]
        ax2.plot(xs, restored, "s--", color="tab:orange")
        ax2.set_ylim(0, max(1.0, 1.25 * max(restored)))  # from zero: small differences look small
        ax2.set_ylabel("objects restored / episode", color="tab:orange")
        ax.set_title(f"{mine[0]['episodes']} episodes per candidate")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="success, restorations and post-handoff steps per threshold candidate")
    p.add_argument("run", type=Path, help="a `corevla eval` folder whose methods are this file's factories")
    p.add_argument("--out", type=Path, default=None, help="PNG of the sweep")
    a = p.parse_args(argv)
    from corevla.bench.report import load_runs

    try:
        records = [r for r, _ in load_runs([a.run])[0]]
    except FileNotFoundError as e:  # the folder is no eval run
        raise SystemExit(str(e)) from None
    rows = sweep_table(records)
    if not rows:
        raise SystemExit(f"{a.run} has no episodes of tools/threshold_sweep.py's candidates")
    print("| threshold | value | success (%) | restored / ep | post-handoff steps | episodes |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        post = "-" if r["post_handoff"] is None else f"{r['post_handoff']:.1f}"
        restored = "-" if r["restored"] is None else f"{r['restored']:.2f}"
        print(f"| {FIELD[r['kind']]} | {r['value']:g} | {r['sr']:.1f} | {restored} | {post} | {r['episodes']} |")
    if a.out:
        print(f"figure: {plot(rows, a.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
