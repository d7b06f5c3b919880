"""tools/fidelity_attribution.py: same-noise rollouts on mixed observations, one JSON line per anchor."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[2]
TOOL = str(ROOT / "tools" / "fidelity_attribution.py")


def test_attribution_replays_gt_exactly_and_records_each_variant(tmp_path):
    out = tmp_path / "attr.jsonl"
    run = subprocess.run([sys.executable, TOOL, "--policy", "minivla-untrained", "--seeds", "1",
                          "--variants", "gt,synth,reg_bg", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    rec = json.loads(out.read_text().splitlines()[0])
    assert rec["seed"] == 1 and set(rec["variants"]) == {"gt", "synth", "reg_bg"}
    assert rec["variants"]["gt"]["div_cm"] == 0.0  # the same noise seed on GT renders replays the reference
    for v in ("synth", "reg_bg"):
        assert isinstance(rec["variants"][v], str) or rec["variants"][v]["div_cm"] >= 0.0


def test_attribution_rejects_an_unknown_variant(tmp_path):
    run = subprocess.run([sys.executable, TOOL, "--policy", "minivla-untrained", "--seeds", "1",
                          "--variants", "synth,wrist", "--out", str(tmp_path / "a.jsonl")], capture_output=True, text=True)
    assert run.returncode != 0 and "unknown variants ['wrist']" in run.stderr
