"""tools/openloop_error.py on a committed checkpoint: the policy queried on one expert episode."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[2]
TOOL = str(ROOT / "tools" / "openloop_error.py")


def test_policy_chunks_are_compared_with_the_expert_by_stage(tmp_path):
    out = tmp_path / "ol.jsonl"
    run = subprocess.run([sys.executable, TOOL, "--policy", str(ROOT / "checkpoints" / "minivla_r10v_s20"),
                          "--skill", "pick", "--seeds", "2000-2000", "--samples", "4", "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert rows and all(r["seed"] == 2000 and r["expert_success"] for r in rows)
    steps = [r["step"] for r in rows]
    assert steps == list(range(0, 8 * len(rows), 8))  # one query per executed prefix of the expert's run
    stages = [r["stage"] for r in rows]
    assert stages[0] == "reach 0" and "hold C" in stages  # the expert carries the named cube
    for r in rows[:-2]:
        assert 0.0 <= r["bias_cm_7"] < 50.0 and 0.0 <= r["spread_cm_15"] < 50.0
        assert 0.0 <= r["grip_err_7"] <= 1.0
    # a trained pick policy imitates the expert's reach closely on the expert's own states
    reach = [r["bias_cm_7"] for r in rows if r["stage"] == "reach 0"]
    assert sorted(reach)[len(reach) // 2] < 3.0
    assert "hold C" in run.stdout and "bias@7" in run.stdout


def test_bad_chunk_steps_are_refused():
    run = subprocess.run([sys.executable, TOOL, "--policy", str(ROOT / "checkpoints" / "minivla_r10v_s20"),
                          "--steps", "7,x"], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "--steps takes comma-separated chunk steps" in run.stderr
