"""tools/capture_resolution.py: a second synthesizer fed captures above the policy's size."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[2]
TOOL = str(ROOT / "tools" / "capture_resolution.py")


def test_both_synthesizers_roll_out_and_the_larger_captures_fill_more_voxels(tmp_path):
    out = tmp_path / "cap.jsonl"
    small_steps = str(ROOT / "benchmarks" / "bench_rollout_fidelity.py") + ":untrained_minivla"  # random, 0.05 rad
    run = subprocess.run([sys.executable, TOOL, "--policy", small_steps, "--seeds", "0",
                          "--capture-size", "192", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    rec = json.loads(out.read_text().splitlines()[0])
    assert rec["seed"] == 0 and rec["capture_size"] == 192
    assert set(rec["div_cm"]) == {"policy_size", "capture_size"}
    assert all(0.0 <= v < 50.0 for v in rec["div_cm"].values())  # both synthesize and roll out
    vox = rec["background_voxels"]
    assert vox["capture_size"] > 1.2 * vox["policy_size"]  # 2.25x the pixels see more of the table's 2 mm cells
    assert "1 anchors, 1 with both rollouts" in run.stdout


def test_a_capture_size_too_small_is_refused(tmp_path):
    run = subprocess.run([sys.executable, TOOL, "--policy", "minivla-untrained", "--seeds", "0",
                          "--capture-size", "8", "--out", str(tmp_path / "c.jsonl")], capture_output=True, text=True)
    assert run.returncode != 0 and "--capture-size must be at least 16 px, got 8" in run.stderr
