"""Detection benchmark (issue 5) on recorded rollouts of the bundled policy.

Reads the suffix latents that ``corevla eval --method bare --record-latents 8`` saved
(unswitched No-Switch runs and switch-pair runs, at seeds disjoint from the bank's 0-500),
replays them through the detector for both threshold kinds (fixed 0.95 quantile and the
functional conformal band) and prints/writes:

* false triggers in the unswitched episodes;
* per switch pair and timing: trigger rate after the switch, median / p90 delay in
  queries, and the AUROC of s_t separating post-switch from pre-switch queries;
* ``scores.png``: s_t against time with tau_k for a few switch episodes;
* the fixed threshold's trade-off (``--quantiles``): false-trigger episodes and trigger
  rate after the switch with tau_k at other quantiles of the same calibration scores
  (``tradeoff.png``, and a table in ``detection.md``).

Task of a query (docs/detection.md): the current instruction's task, i.e. after the
switch the new task's bank scores the query.

    .venv/bin/python benchmarks/bench_detection.py --bank BANK.npz --runs DIR [DIR ...] --out OUT
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402

from corevla.detect import load_bank  # noqa: E402
from corevla.detect.evaluate import (  # noqa: E402
    LabelledEpisode,
    compare_thresholds,
    format_comparison,
    plot_scores,
    plot_tradeoff,
    summarize,
    sweep_quantiles,
)


def load_episodes(dirs: list[Path]) -> tuple[list[LabelledEpisode], list[dict]]:
    """Episodes with latents from eval folders; ``(episode, record)`` pairs, valid only."""
    eps, recs = [], []
    for d in dirs:
        for line in (d / "episodes.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if not rec.get("valid") or not rec.get("latents_file"):
                continue
            z = np.load(d / "latents" / rec["latents_file"])
            sq = int(z["switch_query"])
            if rec["switch_tick"] is not None and sq < 0:
                continue  # episode ended before a query under the new instruction
            lat = z["latents"]
            eps.append(LabelledEpisode(lat, tuple(str(t) for t in z["tasks"]), None if sq < 0 else sq,
                                       name=f"{rec['task']} {rec['timing'] or ''} seed {rec['seed']}".strip()))
            recs.append(rec)
    return eps, recs


def per_cell(traces, recs) -> dict[tuple[str, str], dict]:
    cells = defaultdict(list)
    for tr, rec in zip(traces, recs):
        if tr.switch_query is not None:
            cells[(rec["task"], rec["timing"])].append(tr)
    return {k: summarize(v) for k, v in sorted(cells.items())}


def markdown(metrics, cells_by_kind, n_unswitched) -> str:
    kinds = list(metrics)
    out = ["| metric | " + " | ".join(kinds) + " |", "|---|" + "---|" * len(kinds)]
    for r in metrics[kinds[0]]:
        vals = [metrics[k][r] for k in kinds]
        out.append(f"| {r} | " + " | ".join(f"{v:d}" if isinstance(v, int) else f"{v:.3f}" for v in vals) + " |")
    out += ["", f"Unswitched episodes: {n_unswitched}.", ""]
    for k in kinds:
        out += [f"### Per cell, threshold = {k}", "",
                "| pair | timing | n | trigger rate after switch | delay median | delay p90 | AUROC s_t |",
                "|---|---|---|---|---|---|---|"]
        for (pair, timing), m in cells_by_kind[k].items():
            out.append(f"| {pair} | {timing} | {m['n_switched']} | {m['trigger_rate_after_switch']:.2f} | "
                       f"{m['delay_median']:.1f} | {m['delay_p90']:.1f} | {m['auroc_score']:.3f} |")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bank", required=True)
    ap.add_argument("--runs", nargs="+", required=True, help="eval folders written with --record-latents")
    ap.add_argument("--out", required=True)
    ap.add_argument("--plot-episodes", type=int, default=4)
    ap.add_argument("--quantiles", default="0.95,0.97,0.98,0.99,0.995,1",
                    help="comma-separated quantiles in (0, 1] for the fixed threshold's trade-off ('' skips it)")
    a = ap.parse_args(argv)
    try:
        quantiles = [float(q) for q in a.quantiles.split(",") if q.strip()]
    except ValueError:
        raise SystemExit(f"--quantiles takes comma-separated numbers in (0, 1], got {a.quantiles!r}") from None
    if any(not 0 < q <= 1 for q in quantiles):
        raise SystemExit(f"--quantiles: every quantile must be in (0, 1], got {a.quantiles!r}")
    bank = load_bank(a.bank)
    eps, recs = load_episodes([Path(d) for d in a.runs])
    if not eps:
        raise SystemExit(f"no episodes with latents in {a.runs}: run `corevla eval --record-latents 8` first")
    kinds = ("quantile", "conformal") if bank.conformal.available else ("quantile",)
    if not bank.conformal.available:
        print(f"note: the bank has no conformal band ({bank.conformal.reason}); comparing the quantile only")
    metrics, traces = compare_thresholds(bank, eps, kinds=kinds)
    cells = {k: per_cell(traces[k], recs) for k in traces}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    n_un = sum(1 for e in eps if e.switch_query is None)
    md = markdown(metrics, cells, n_un)
    sweep = sweep_quantiles(bank, eps, quantiles) if quantiles else []
    if sweep:
        md += "\n".join(["### Fixed threshold at other quantiles of the calibration scores", "",
                         "| quantile | false-trigger episodes | trigger rate after switch | delay median | delay p90 |",
                         "|---|---|---|---|---|"]
                        + [f"| {r['quantile']:g} | {r['false_trigger_episodes']} / {r['n_unswitched']} | "
                           f"{r['trigger_rate_after_switch']:.2f} | {r['delay_median']:.1f} | {r['delay_p90']:.1f} |"
                           for r in sweep]) + "\n"
        plot_tradeoff(sweep, out / "tradeoff.png", title=f"fixed threshold tau_k at quantile q, {bank.policy_name}")
    (out / "detection.md").write_text(md)
    (out / "detection.json").write_text(json.dumps(
        {"overall": metrics, "cells": {k: {f"{p}/{t}": m for (p, t), m in v.items()} for k, v in cells.items()},
         "quantile_sweep": sweep},
        indent=1, default=float))
    # a few switch episodes, one per family of pair, for the picture
    picked, seen = [], set()
    for i, (e, rec) in enumerate(zip(eps, recs)):
        if e.switch_query is not None and rec.get("family") not in seen:
            seen.add(rec.get("family"))
            picked.append(i)
        if len(picked) >= a.plot_episodes:
            break
    if picked:
        shown = [traces["quantile"][i] for i in picked]
        if "conformal" in traces:
            shown.append(traces["conformal"][picked[0]])  # one with the band
        plot_scores(shown, out / "scores.png", title=f"suffix OOD score of {bank.policy_name} on switch episodes")
    print(format_comparison(metrics))
    for r in sweep:
        print(f"quantile {r['quantile']:<6g} false-trigger episodes {r['false_trigger_episodes']:3d} / {r['n_unswitched']}, "
              f"trigger rate after switch {r['trigger_rate_after_switch']:.2f}, delay median {r['delay_median']:.1f}")
    print(f"\nunswitched episodes: {n_un}; switched: {len(eps) - n_un}")
    print(f"wrote {out / 'detection.md'}, {out / 'detection.json'}" + (f", {out / 'scores.png'}" if picked else "")
          + (f", {out / 'tradeoff.png'}" if sweep else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
