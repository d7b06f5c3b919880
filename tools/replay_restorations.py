"""Replay one episode of an eval store and log every physical restoration (issue 7 diagnosis).

Reruns the manifest line whose id contains KEY (e.g. ``place-pull/deep/2014``) in this
process, with the store's policy, method and seeds and today's code, and prints for each
``pick_and_place`` of a realignment the cube, its target (the rejoin pose), the live cube
poses and what is held before it, and the outcome after it (ok, placement error, reason,
where the cube ended up); then the episode's success and each recovery's sets and result.
Session 43 found the realignment order and planner bugs with it (docs/results.md).

    .venv/bin/python tools/replay_restorations.py results/core_s33_pairs_s42 place-pull/deep/2014 \
        [--bank BANK.npz]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def manifest_line(store: Path, key: str) -> tuple[dict, str | None]:
    """The episode line whose id contains ``key``, and the bank the manifest's header names."""
    path = store / "manifest.jsonl"
    if not path.is_file():
        raise SystemExit(f"{path} not found: pass an eval store (a folder with manifest.jsonl)")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    header = next((r for r in rows if "id" not in r), {})
    hits = [r for r in rows if key in r.get("id", "")]
    if len(hits) != 1:
        raise SystemExit(f"{len(hits)} manifest lines of {store} have an id containing {key!r}; "
                         "give TASK/TIMING/SEED, e.g. place-pull/deep/2014")
    return hits[0], header.get("bank")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", type=Path, help="eval store (folder with manifest.jsonl)")
    ap.add_argument("key", help="part of the episode id, e.g. place-pull/deep/2014")
    ap.add_argument("--bank", help="detection bank of recovery methods (default: the one the manifest names)")
    args = ap.parse_args(argv)
    line, bank = manifest_line(args.store, args.key)
    bank = args.bank or bank

    from corevla.bench.runner import EpisodeWorker
    from corevla.envs.langswitch.primitives import Primitives

    place = Primitives.pick_and_place

    def logged(self, color, position, closing=None, eps_verify=0.03, retries=1):
        live = {c: np.round(self.cube_pose(c)[0], 3).tolist() for c in self.env.layout.colors}
        print(f"[restore] {color} -> {np.round(position, 3).tolist()} live={live} holding={self.holding()}", flush=True)
        r = yield from place(self, color, position, closing, eps_verify, retries)
        err = None if r.error_m is None else round(r.error_m, 4)
        print(f"[restore]   ok={r.ok} error_m={err} reason={r.reason!r} now={np.round(self.cube_pose(color)[0], 3).tolist()}", flush=True)
        return r

    Primitives.pick_and_place = logged
    worker = EpisodeWorker()
    try:
        rec = worker.run({"kind": "episode", "line": line, "bank": bank})
    finally:
        worker.close()
    print(f"{line['id']}: success={rec['success']} steps={rec['steps']}")
    for x in rec.get("recoveries", []):
        print(f"  recovery at step {x['trigger_step']}: anchor {x['anchor_kind']}@{x['anchor_step']}, displaced {x['displaced']}, "
              f"restore {x['restore']}, result {x['result']}")


if __name__ == "__main__":
    sys.exit(main())
