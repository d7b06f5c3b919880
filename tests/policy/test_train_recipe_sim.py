"""tools/train_bundled.sh, the bundled policy's recipe, end to end at toy size (slow)."""

import json
import os
import subprocess
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sim, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def _recipe(work: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, EPS="1", STACK_EPS="1", TK_EPS="1", EVAL_EPS="1", STEPS0="2", STEPS="2",
               ROUNDS="1", WORKERS="1")
    return subprocess.run(["bash", str(ROOT / "tools" / "train_bundled.sh"), str(work)], env=env,
                          capture_output=True, text=True, timeout=1800)


def test_recipe_records_trains_takes_over_evaluates_and_resumes(tmp_path):
    from corevla.data import load_dataset
    from corevla.policy.minivla.weights import load_policy

    work = tmp_path / "recipe"
    run = _recipe(work)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert load_dataset(work / "demos").num_episodes == 5
    assert load_dataset(work / "demos_stack").num_episodes == 1
    assert load_dataset(work / "takeover_r1").num_episodes == 5
    for d in ("demos", "demos_stack", "takeover_r1"):
        assert (work / d / "object_masks.npz").is_file(), d

    def sources(d):
        return [json.loads(x)["extra"] for x in (work / d / "meta/corevla_sources.jsonl").read_text().splitlines()]

    assert [s["skill"] for s in sources("demos_stack")] == ["stack"]
    # the takeover round ran round 0's policy first
    assert {s["takeover_policy"] for s in sources("takeover_r1")} == {load_policy(work / "minivla_r0").metadata.name}
    for r in (0, 1):
        assert (work / f"minivla_r{r}" / "model.safetensors").is_file()
        for s in (2000, 2001):  # quick evals are keyed on the round's step count (2)
            assert "pick" in (work / f"eval_r{r}_n2_{s}" / "summary.md").read_text()
    # round 1 trained on all three sources, warm-started from round 0
    assert "takeover_r1" in run.stdout and "from " + str(work / "minivla_r0") in run.stdout
    # a rerun finds every stage complete: nothing is recorded or trained again
    stamp = (work / "minivla_r1" / "model.safetensors").stat().st_mtime_ns
    again = _recipe(work)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "takeover round" not in again.stdout and "stack demos" not in again.stdout
    assert (work / "minivla_r1" / "model.safetensors").stat().st_mtime_ns == stamp
