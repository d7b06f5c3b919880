"""False-trigger episodes of unswitched runs, split by skill and by outcome (issue 5).

Replays the recorded K=8 latents through a bank with the detection benchmark's own loader
and detector (``benchmarks/bench_detection.py``), for both threshold kinds, and prints per
skill how many successful and failing episodes triggered: a trigger in a failing episode
may be a true out-of-distribution state, one in a successful episode is a false alarm.

    .venv/bin/python tools/false_trigger_split.py BANK.npz RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def main(argv=None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2:
        raise SystemExit(__doc__.strip().splitlines()[-1].strip())
    from bench_detection import load_episodes

    from corevla.detect import load_bank
    from corevla.detect.evaluate import compare_thresholds

    eps, recs = load_episodes([Path(d) for d in args[1:]])
    _, traces = compare_thresholds(load_bank(args[0]), eps)
    for kind, trs in traces.items():
        n, ft = Counter(), Counter()
        for tr, rec in zip(trs, recs):
            key = (rec["task"], "ok" if rec["success"] else "fail")
            n[key] += 1
            ft[key] += bool(tr.events)
        print(kind, {f"{k[0]}/{k[1]}": f"{ft[k]}/{n[k]}" for k in sorted(n)})
        ok = [k for k in n if k[1] == "ok"]
        print(kind, "successful episodes with a false trigger:", sum(ft[k] for k in ok), "/", sum(n[k] for k in ok))


if __name__ == "__main__":
    main()
