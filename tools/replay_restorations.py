"""Replay one episode of an eval store and log every physical restoration (issue 7 diagnosis).

Reruns the manifest line whose id contains KEY (e.g. ``place-pull/deep/2014``) in this
process, with the store's policy, method and seeds and today's code, and prints for each
``pick_and_place`` of a realignment the cube, its target (the rejoin pose), the live cube
poses and what is held before it, and the outcome after it (ok, placement error, reason,
where the cube ended up); then the episode's success and each recovery's sets and result.
Session 43 found the realignment order and planner bugs with it (docs/results.md).

With ``--check`` it then compares the replay with the store's own record of the episode
(success, steps, recovery motion, restored objects, and per recovery its trigger, anchor,
rejoin, restored subset and outcome), prints what differs, and exits 1 if anything does:
an episode is a function of its manifest line (session 44 seeded the planner).

    .venv/bin/python tools/replay_restorations.py results/core_s33_pairs_s42 place-pull/deep/2014 \
        [--bank BANK.npz] [--check]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from corevla.runtime import pin_cpu_isa

pin_cpu_isa()  # before numpy's import: the eval workers' kernels (worker_setup pins torch's too)
import numpy as np  # noqa: E402


def manifest_line(store: Path, key: str) -> tuple[dict, str | None]:
    """The episode line whose id contains ``key``, and the bank the manifest's header names."""
    from corevla.bench.manifest import Manifest, ManifestError

    try:
        manifest = Manifest.read(store / "manifest.jsonl")
    except ManifestError as e:
        raise SystemExit(f"{e} (pass an eval store: a folder with manifest.jsonl)") from None
    hits = [e for e in manifest.episodes if key in e.id]
    if len(hits) != 1:
        raise SystemExit(f"{len(hits)} manifest lines of {store} have an id containing {key!r}; "
                         "give TASK/TIMING/SEED, e.g. place-pull/deep/2014")
    return hits[0].to_json(), manifest.header.get("bank")


EPISODE_FIELDS = ("valid", "success", "steps", "recovery_steps", "n_restored", "n_recoveries", "first_trigger_step")
RECOVERY_FIELDS = ("trigger_step", "anchor_step", "anchor_kind", "rollout_ticks", "rejoin_offset", "restore", "result",
                   "physical_steps")
RETIRED_RESULT_KEYS = ("steps",)  # RealignResult.steps: always 0, dropped in session 54


def stored_record(store: Path, episode_id: str) -> dict:
    """The store's good record of ``episode_id`` (``ResultStore.scan``: checksummed, the
    first of duplicates, corrupt or foreign lines left out)."""
    from corevla.bench.store import ResultStore

    good, _ = ResultStore(store / "episodes.jsonl").scan()
    if episode_id not in good:
        raise SystemExit(f"{store / 'episodes.jsonl'} holds no record of {episode_id} that passes its checks: nothing to --check against")
    return good[episode_id]


def _current(rec: dict) -> dict:
    """A recovery record without the fields a later corevla dropped."""
    if isinstance(rec.get("result"), dict):
        rec = {**rec, "result": {k: v for k, v in rec["result"].items() if k not in RETIRED_RESULT_KEYS}}
    return rec


def differences(stored: dict, replayed: dict) -> list[str]:
    """What a replayed episode record does differently from the stored one (empty: the same)."""
    out = [f"{k}: stored {stored.get(k)!r}, replayed {replayed.get(k)!r}" for k in EPISODE_FIELDS
           if stored.get(k) != replayed.get(k)]
    for i, (a, b) in enumerate(zip(stored.get("recoveries", []), replayed.get("recoveries", []))):
        a, b = _current(a), _current(b)
        out += [f"recovery {i} {k}: stored {a.get(k)!r}, replayed {b.get(k)!r}" for k in RECOVERY_FIELDS if a.get(k) != b.get(k)]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", type=Path, help="eval store (folder with manifest.jsonl)")
    ap.add_argument("key", help="part of the episode id, e.g. place-pull/deep/2014")
    ap.add_argument("--bank", help="detection bank of recovery methods (default: the one the manifest names)")
    ap.add_argument("--check", action="store_true", help="compare with the store's record; exit 1 if they differ")
    args = ap.parse_args(argv)
    line, bank = manifest_line(args.store, args.key)
    bank = args.bank or bank

    from corevla.bench.runner import EpisodeWorker, worker_setup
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
    worker_setup()  # one torch thread, as the eval's workers: the episode depends on it
    worker = EpisodeWorker()
    try:
        rec = worker.run({"kind": "episode", "line": line, "bank": bank})
    finally:
        worker.close()
    print(f"{line['id']}: success={rec['success']} steps={rec['steps']}")
    for x in rec.get("recoveries", []):
        print(f"  recovery at step {x['trigger_step']}: anchor {x['anchor_kind']}@{x['anchor_step']}, displaced {x['displaced']}, "
              f"restore {x['restore']}, result {x['result']}")
    if args.check:
        diff = differences(stored_record(args.store, line["id"]), rec)
        print(f"check against {args.store / 'episodes.jsonl'}: " + ("the same" if not diff else f"{len(diff)} differences"))
        for d in diff:
            print(f"  {d}")
        return 1 if diff else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
