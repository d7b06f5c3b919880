"""Episodes in the LeRobot dataset format v3.0, written and read without the `lerobot` package.

The layout and every field follow LeRobot 0.6.1 (`lerobot/datasets/`); docs/dataset.md
lists them. The pieces:

- `corevla.data.schema`: paths, default columns, feature specs, parquet / HF types.
- `corevla.data.writer`: `DatasetWriter` stages episodes from parallel workers (atomic,
  resumable); `consolidate` merges them into the v3 layout with global indices and stats.
- `corevla.data.reader`: `load_dataset` / `iter_episodes` into numpy arrays.
- `corevla.data.validate`: `validate` raises `DatasetFormatError` naming file and field.
- `corevla.data.video` / `corevla.data.stats`: ffmpeg mp4 I/O, LeRobot-style statistics.

Command line: `python -m corevla.data {validate,consolidate,info} ROOT`.
"""

from __future__ import annotations

import json
from pathlib import Path

from corevla.data.schema import INFO_PATH, DatasetFormatError
from corevla.data.validate import validate
from corevla.data.writer import consolidate, scan_staging


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    """`python -m corevla.data {validate,consolidate,info} ROOT` (or `-m corevla.data.lerobot_v3`)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m corevla.data", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    v = sub.add_parser("validate", help="check a directory against the LeRobot v3.0 schema")
    v.add_argument("root")
    v.add_argument("--no-decode", action="store_true", help="skip decoding every video frame")
    c = sub.add_parser("consolidate", help="merge staged episodes into the v3 layout")
    c.add_argument("root")
    c.add_argument("--remove-staging", action="store_true")
    i = sub.add_parser("info", help="print info.json and the staging state")
    i.add_argument("root")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "validate":
            print(json.dumps(validate(args.root, decode_videos=not args.no_decode, progress=True)))
        elif args.cmd == "consolidate":
            out = consolidate(args.root, remove_staging=args.remove_staging)
            print(f"{out['total_episodes']} episodes, {out['total_frames']} frames, {out['total_tasks']} tasks; "
                  f"skipped {len(out['skipped_unfinished'])} unfinished")  # fmt: skip
        else:
            done, unfinished = scan_staging(args.root)
            print(f"staged: {len(done)} finished, {len(unfinished)} unfinished")
            if (Path(args.root) / INFO_PATH).is_file():
                print((Path(args.root) / INFO_PATH).read_text())
    except (DatasetFormatError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
