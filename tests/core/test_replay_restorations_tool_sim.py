"""tools/replay_restorations.py replays one manifest line of a committed store and logs its restorations."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))
from replay_restorations import differences, manifest_line, stored_record  # noqa: E402

pytestmark = pytest.mark.sim
STORE = ROOT / "results" / "core_s33_pairs_s42"


def test_manifest_line_needs_exactly_one_episode():
    line, bank = manifest_line(STORE, "place-push/shallow/2000")
    assert line["method"] == "core" and line["seed"] == 2000 and bank.endswith("bank.npz")
    with pytest.raises(SystemExit, match="20 manifest lines"):
        manifest_line(STORE, "place-push/shallow/")


def test_replay_logs_each_restoration_target_and_outcome():
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "replay_restorations.py"), str(STORE), "place-push/shallow/2000"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    targets = re.findall(r"\[restore\] (\w+) -> \[([-\d., ]+)\]", run.stdout)
    outcomes = re.findall(r"\[restore\]   ok=(True|False) error_m=([\d.]+|None)", run.stdout)
    assert targets and len(outcomes) == len(targets)
    assert all(len(t[1].split(",")) == 3 for t in targets)
    assert re.search(r"place-push/shallow/2000: success=(True|False) steps=\d+", run.stdout)
    assert "recovery at step" in run.stdout


def test_check_lists_what_a_replay_does_differently_from_the_stored_record():
    stored = stored_record(STORE, "langswitch/checkpoints/minivla_s33_robotface250/core/place-push/shallow/2000")
    assert stored["recoveries"] and differences(stored, stored) == []
    replayed = {**stored, "steps": stored["steps"] + 3,
                "recoveries": [{**stored["recoveries"][0], "restore": ["red"]}] + stored["recoveries"][1:]}
    diff = differences(stored, replayed)
    assert diff == [f"steps: stored {stored['steps']!r}, replayed {stored['steps'] + 3!r}",
                    f"recovery 0 restore: stored {stored['recoveries'][0]['restore']!r}, replayed ['red']"]
    with pytest.raises(SystemExit, match="no record"):
        stored_record(STORE, "langswitch/nothing/2000")


@pytest.mark.parametrize("key, native_steps", [("pick-pick/deep/2001", 307), ("push-push/shallow/2015", 133)])
def test_a_replay_repeats_the_store_of_another_cpu(key, native_steps):
    """Session 44's store was run on an AVX2-only VM. On an AVX-512 one, the libraries' own
    kernels replay these episodes in ``native_steps`` steps instead of the stored 314 and 138:
    the first differs through PyTorch's ATen kernels, the second through numpy's
    (docs/results.md, session 45). With both held to AVX2 (``runtime.pin_cpu_isa``, which the
    tool, the CLI and every eval worker call) the replay is the stored record, step for step."""
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "replay_restorations.py"),
                          str(ROOT / "results" / "core_s33_pairs_s44"), key, "--check"],
                         capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "the same" in run.stdout and f"steps={native_steps}" not in run.stdout
