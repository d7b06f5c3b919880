"""Session 49's relabelling of the perturbation stores when Eq. 4's joint-space anchor
became the default (``CoReConfig.anchor_space = "joint"``).

Before, a plain recovery method (``core``, ``core-no-subset``, ``core+oracle``) anchored an
unchanged-instruction recovery in TCP space and ``core+joint`` in joint space. Now the plain
name is the joint form and ``+tcp`` the TCP form, so in each store (``results.jsonl`` of
``corevla perturb run``):

* ``X`` (a recovery method without ``+joint``) becomes ``X+tcp``;
* ``X+joint`` becomes ``X``;
* ``bare`` and ``bare-k8`` keep their names.

The ``method`` field and ``episode_id`` change, ``relabelled_from`` keeps the old name, and
the record is sealed again (``check``). Nothing else is edited. Run once per store:

    .venv/bin/python tools/relabel_anchor_space.py results/perturb_s33_s47 ...

A store already relabelled (any record with ``relabelled_from``) is refused.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

from corevla.bench.perturbation import BARE_AS_CORE, episode_id
from corevla.bench.store import ResultStore, seal


def new_name(method: str) -> str:
    if method in ("bare", BARE_AS_CORE):
        return method
    if "+joint" in method:
        return method.replace("+joint", "")
    return method + "+tcp"


def relabel(folder: Path) -> dict[str, int]:
    path = folder / "results.jsonl"
    recs = ResultStore(path).records()  # every seal verified before any is made again
    if any("relabelled_from" in r for r in recs):
        raise SystemExit(f"{path}: already relabelled (records carry relabelled_from); nothing done")
    counts: Counter[str] = Counter()
    out = []
    for r in recs:
        m = new_name(r["method"])
        if m != r["method"]:
            counts[f"{r['method']} -> {m}"] += 1
            r = dict(r, relabelled_from=r["method"], method=m,
                     episode_id=episode_id(r["policy"], m, r["task"], r["timing"], r["seed"]))
        out.append(seal(r))
    if len({r["episode_id"] for r in out}) != len(out):
        raise SystemExit(f"{path}: relabelling would give two records one id; nothing done")
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r, sort_keys=True, ensure_ascii=False) + "\n" for r in out))
    tmp.replace(path)
    return dict(counts)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    for arg in sys.argv[1:]:
        print(arg, relabel(Path(arg)))
