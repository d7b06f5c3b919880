"""tools/latent_language_sensitivity.py: latents under the new and the old instruction after a switch."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "latent_language_sensitivity.py"


def test_sensitivity_is_the_instruction_shift_over_the_episode_spread(load_tool):
    rng = np.random.default_rng(0)
    new = rng.normal(size=(20, 8))
    tool = load_tool("latent_language_sensitivity")
    assert tool.sensitivity(new, new) == 0.0
    spread = np.linalg.norm(new - new.mean(0), axis=-1).mean()
    shift = np.zeros(8)
    shift[0] = 2 * spread
    assert tool.sensitivity(new, new + shift) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="at least 2"):
        tool.sensitivity(new[:1], new[:1])


@pytest.mark.sim
def test_tool_writes_per_step_and_pooled_sensitivity(tmp_path):
    out = tmp_path / "s.json"
    run = subprocess.run([sys.executable, str(TOOL), "--policy", "minivla-untrained", "--m-a-policy", "expert",
                          "--pairs", "pick-pick,pick-push", "--seeds", "3", "--every", "2", "--samples", "2",
                          "--max-steps", "90", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    res = json.loads(out.read_text())
    assert set(res["pairs"]) == {"pick-pick", "pick-push"}
    for r in res["pairs"].values():
        assert r["queries"] >= 2 and len(r["per_step"]) == res["euler_steps"]
        assert np.isfinite(r["pooled"]) and r["pooled"] > 0  # the instruction reaches the latent
    assert "pick-pick" in run.stdout and "pooled" in run.stdout


def test_tool_rejects_an_unknown_pair(tmp_path):
    run = subprocess.run([sys.executable, str(TOOL), "--policy", "minivla-untrained", "--pairs", "pick-pik",
                          "--out", str(tmp_path / "s.json")], capture_output=True, text=True, timeout=300)
    assert run.returncode != 0 and "unknown pairs ['pick-pik']" in run.stderr
