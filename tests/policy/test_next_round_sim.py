"""tools/next_round.sh, one more takeover round from a committed checkpoint on a bare machine."""

import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tools" / "next_round.sh"
CKPT = ROOT / "checkpoints" / "minivla_r2_s11"


def _round(*args: str, timeout: int = 1800, **extra_env: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, TK_EPS="1", DEMO_EPS="1", STEPS="2", EVAL_EPS="1", WORKERS="1", **extra_env)
    return subprocess.run(["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args, says", [
    ((), "usage"),
    (("/nonexistent/ckpt", "3"), "no checkpoint at /nonexistent/ckpt"),
    ((str(CKPT), "0"), "R must be a round number"),
    ((str(CKPT), "x"), "R must be a round number"),
])
def test_bad_arguments_are_refused_before_any_work(tmp_path, args, says):
    run = _round(*args, str(tmp_path / "w")) if len(args) == 2 else _round(*args)
    assert run.returncode == 2
    assert says in run.stderr
    assert not (tmp_path / "w").exists()


def test_extra_data_that_is_not_a_finished_dataset_is_refused_before_any_work(tmp_path):
    half = tmp_path / "half"  # an interrupted recording: meta but no object masks yet
    (half / "meta").mkdir(parents=True)
    (half / "meta" / "info.json").write_text("{}")
    run = _round(str(CKPT), "3", str(tmp_path / "w"), EXTRA_DATA=f"{half} {tmp_path / 'missing'}")
    assert run.returncode == 2
    assert f"EXTRA_DATA: {half} is not a finished dataset" in run.stderr
    assert not (tmp_path / "w").exists()


@pytest.mark.sim
@pytest.mark.slow
def test_round_records_takeovers_and_demos_trains_warm_and_evaluates(tmp_path):
    from corevla.data import load_dataset
    from corevla.policy.minivla.weights import load_policy

    work = tmp_path / "w"
    run = _round(str(CKPT), "3", str(work))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert load_dataset(work / "takeover_r3").num_episodes == 5
    assert load_dataset(work / "demos1").num_episodes == 5
    sources = [json.loads(x)["extra"] for x in (work / "takeover_r3/meta/corevla_sources.jsonl").read_text().splitlines()]
    assert {s["takeover_policy"] for s in sources} == {load_policy(CKPT).metadata.name}
    assert min(s["seed"] for s in sources) >= 400000  # round 3's seeds start at 100000 + 100000 * 3
    assert (work / "minivla_r3" / "model.safetensors").is_file()
    for s in (2000, 2001):
        assert "pick" in (work / f"eval_r3_n2_{s}" / "summary.md").read_text()
    # a rerun finds every stage complete: nothing is recorded or trained again
    stamp = (work / "minivla_r3" / "model.safetensors").stat().st_mtime_ns
    again = _round(str(CKPT), "3", str(work))
    assert again.returncode == 0, again.stderr[-3000:]
    assert "takeover round" not in again.stdout and "clean demos" not in again.stdout
    assert (work / "minivla_r3" / "model.safetensors").stat().st_mtime_ns == stamp
