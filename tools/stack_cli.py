"""Command line shared by the stack diagnosis tools (diagnose_stack.py, probe_stack_keypoints.py,
openloop_error.py)."""

from __future__ import annotations

import argparse
import json


def parse_args(doc: str, policy_help: str, argv=None, add=None) -> tuple[argparse.Namespace, range]:
    """--policy, --seeds FIRST-LAST (inclusive) and --out, plus what ``add(parser)`` adds;
    returns the arguments and the seeds."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--policy", required=True, help=policy_help)
    ap.add_argument("--seeds", default="2000-2007", help="first-last (inclusive)")
    ap.add_argument("--out", default=None, help="also write one JSON line per episode here")
    if add is not None:
        add(ap)
    args = ap.parse_args(argv)
    try:
        first, last = (int(s) for s in args.seeds.split("-"))
    except ValueError:
        ap.error(f"--seeds must be FIRST-LAST, e.g. 2000-2007, got {args.seeds!r}")
    return args, range(first, last + 1)


def write_jsonl(path: str | None, rows: list[dict]) -> None:
    """One JSON line per row at ``path`` (nothing when None)."""
    if path:
        from pathlib import Path

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
