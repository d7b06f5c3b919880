"""``examples/core_loop.py``: CoRe in a control loop of one's own gives the committed CoRe
table's episode (results/core_s33_pairs_s54, place->push shallow, seed 2019) step for step."""

import importlib.util
import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim
ROOT = Path(__file__).resolve().parents[2]


def test_the_example_loop_repeats_the_eval_record(capsys):
    spec = importlib.util.spec_from_file_location("core_loop", ROOT / "examples" / "core_loop.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    stored = next(r for line in (ROOT / "results/core_s33_pairs_s54/episodes.jsonl").read_text().splitlines()
                  if (r := json.loads(line))["task"] == "place-push" and r["timing"] == "shallow" and r["seed"] == 2019)
    info = example.run("place-push", "shallow", 2019)
    assert stored["success"] and info["success"]
    assert info["policy_steps"] + info["recovery_steps"] == stored["steps"]
    assert info["recovery_steps"] == stored["recovery_steps"] and info["n_recoveries"] == stored["n_recoveries"]
    for mine, theirs in zip(info["recoveries"], stored["recoveries"], strict=True):
        for k in ("trigger_step", "anchor_step", "restore", "rollout_ticks", "physical_steps"):
            assert mine[k] == theirs[k], k
    out = capsys.readouterr().out
    assert "trigger (consec" in out and "handoff to the policy" in out and "success: True" in out
