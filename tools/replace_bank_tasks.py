"""Replace tasks of a detection bank with those of another bank of the same policy (issue 5).

For recalibrating one task with more successes without rolling out the others again,
e.g. stack, of which a calibration capped at 80 tries per task kept 14 successes (how the
stand-in's current ``bank.npz`` was made from ``bank_s35.npz``, docs/detection.md):

    .venv/bin/corevla calibrate --policy CKPT --skills stack --episodes-per-task 50 --workers 2 --out STACK.npz
    .venv/bin/python tools/replace_bank_tasks.py CKPT/bank_s35.npz STACK.npz --out CKPT/bank.npz

The pooled conformal constant is recomputed over all tasks (``corevla.detect.replace_tasks``).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bank", type=Path, help="the bank to start from")
    ap.add_argument("other", type=Path, help="a bank of the same policy whose tasks replace or join the first's")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    from corevla.detect import load_bank, replace_tasks

    bank, other = load_bank(args.bank), load_bank(args.other)
    merged = replace_tasks(bank, other)
    path = merged.save(args.out)
    for k, t in sorted(merged.tasks.items()):
        src = "replaced" if k in other.tasks else "kept"
        print(f"{k:6s} {src:8s} fit {len(t.fit_seeds):3d} cal {len(t.cal_seeds):3d} episodes  tau {t.tau:.2f}")
    print(f"conformal c {merged.conformal.c} over {merged.conformal.n_episodes} calibration episodes -> {path}")


if __name__ == "__main__":
    main()
