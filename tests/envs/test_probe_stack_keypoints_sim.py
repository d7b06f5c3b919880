"""tools/probe_stack_keypoints.py on a committed checkpoint: one stack scene, both cameras."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[2]


def test_keypoints_are_measured_against_the_three_named_cubes(tmp_path):
    out = tmp_path / "kp.jsonl"
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "probe_stack_keypoints.py"), "--policy",
                          str(ROOT / "checkpoints" / "minivla_r4_s15"), "--seeds", "2000-2000", "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    (row,) = [json.loads(x) for x in out.read_text().splitlines()]
    assert row["seed"] == 2000 and "cube" in row["instruction"]
    assert set(row["base"]) == {"slot0", "slot1", "slot2"}
    for slot in row["base"].values():
        assert set(slot["dist"]) == {"T", "A", "B"}  # all three cubes are in view of the base camera at reset
        assert all(0.0 <= d <= 2.9 for d in slot["dist"].values())  # inside the [-1, 1] square's diagonal
        assert slot["nearest"] == min(slot["dist"], key=slot["dist"].get)
    assert "base: slot 0 nearest" in run.stdout and "wrist: slot 2 nearest" in run.stdout


def test_bad_seed_range_is_refused():
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "probe_stack_keypoints.py"), "--policy", "x",
                          "--seeds", "2000"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--seeds must be FIRST-LAST" in run.stderr
