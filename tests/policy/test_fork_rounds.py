"""tools/fork_rounds.sh, the stack fork-snippet DAgger rounds from a committed checkpoint: its guards.

The rounds themselves take hours (docs/results.md, sessions 25-26); the pieces they run are
tested where they live (fork snippets and the training frames drawn from them:
tests/envs/test_demos_sim.py; the stage trace: tests/envs/test_diagnose_stack_sim.py)."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tools" / "fork_rounds.sh"
CKPT = ROOT / "checkpoints" / "minivla_r10v_s20"


@pytest.mark.parametrize("args, says", [
    ((), "usage"),
    (("/nonexistent/ckpt", "14", "15"), "no checkpoint at /nonexistent/ckpt"),
    ((str(CKPT), "0", "2"), "rounds must be numbers >= 1, got '0'"),
    ((str(CKPT), "14", "x"), "rounds must be numbers >= 1, got 'x'"),
    ((str(CKPT), "15", "14"), "LAST (14) is before FIRST (15)"),
])
def test_bad_arguments_are_refused_before_any_work(tmp_path, args, says):
    work = tmp_path / "w"
    run = subprocess.run(["bash", str(SCRIPT), *args, *([str(work)] if len(args) == 3 else [])],
                         env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert says in run.stderr
    assert not work.exists()
