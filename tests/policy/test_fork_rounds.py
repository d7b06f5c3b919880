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
    ((str(CKPT), "14", "15", "STACK_EPS=a"), "STACK_EPS must be a number >= 0, got 'a'"),
])
def test_bad_arguments_are_refused_before_any_work(tmp_path, args, says):
    work = tmp_path / "w"
    env = dict(os.environ, **dict(a.split("=", 1) for a in args if "=" in a))
    args = [a for a in args if "=" not in a]
    run = subprocess.run(["bash", str(SCRIPT), *args, *([str(work)] if len(args) == 3 else [])],
                         env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert says in run.stderr
    assert not work.exists()


STUB = """#!/usr/bin/env bash
# Stands in for the corevla CLI and the Python of tools/fork_rounds.sh: logs its arguments
# and writes the files a finished stage leaves, so that only the script's own logic runs.
echo "$*" >> "$STUB_LOG"
out=""; prev=""
for a in "$@"; do [ "$prev" = "--out" ] && out=$a; prev=$a; done
case "$1" in
  data) mkdir -p "$out/meta"; touch "$out/meta/info.json" "$out/object_masks.npz" ;;
  train) mkdir -p "$out"; touch "$out/model.safetensors" "$out/train_config.json" ;;
  eval) mkdir -p "$out"; touch "$out/summary.md" ;;
  *) touch "$out" ;;
esac
"""


def _arg(call: list[str], flag: str) -> str:
    return call[call.index(flag) + 1]


@pytest.mark.parametrize("with_r14", [True, False])
def test_rounds_chain_seeds_by_round_and_aggregate_earlier_forks(tmp_path, with_r14):
    """Round R's fork seeds are 976000 + 1000 R whatever FIRST is, and round R trains warm from
    round R-1 on the demos plus every complete forks_rQ, Q <= R, left in the work dir; only a
    chain's first round (no earlier forks) trains STEPS_FIRST steps; every round scores 50
    stack episodes."""
    stub = tmp_path / "stub.sh"
    stub.write_text(STUB)
    stub.chmod(0o755)
    work, keep, log = tmp_path / "w", tmp_path / "keep", tmp_path / "calls.log"
    if with_r14:  # a complete round-14 recording
        (work / "forks_r14" / "meta").mkdir(parents=True)
        (work / "forks_r14" / "meta" / "info.json").touch()
        (work / "forks_r14" / "object_masks.npz").touch()
    (work / "forks_r12").mkdir(parents=True)  # an unfinished one: not aggregated
    env = dict(os.environ, CV=str(stub), PY=str(stub), KEEP_DIR=str(keep), STUB_LOG=str(log))

    def run():
        done = subprocess.run(["bash", str(SCRIPT), str(CKPT), "15", "16", str(work)], env=env,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        return [line.split() for line in log.read_text().splitlines()] if log.exists() else []

    calls = run()
    data = [c for c in calls if c[0] == "data"]
    train = [c for c in calls if c[0] == "train"]
    evals = [c for c in calls if c[0] == "eval"]
    assert [_arg(c, "--seed-start") for c in data] == ["100000", "870000", "991000", "992000"]
    assert [_arg(c, "--takeover-policy") for c in data[2:]] == [str(CKPT), str(work / "minivla_r15")]
    assert [_arg(c, "--init-from") for c in train] == [str(CKPT), str(work / "minivla_r15")]
    assert [_arg(c, "--steps") for c in train] == (["1200", "1200"] if with_r14 else ["1500", "1200"])
    sets = [[Path(p).name for p in c[c.index("--data") + 1:c.index("--out")]] for c in train]
    earlier = ["forks_r14"] if with_r14 else []
    assert sets[0] == ["demos40x", "stack40", *earlier, "forks_r15"]
    assert sets[1] == ["demos40x", "stack40", *earlier, "forks_r15", "forks_r16"]
    assert [(_arg(c, "--policy"), _arg(c, "--skills"), _arg(c, "--episodes"), _arg(c, "--out"))
            for c in evals] == [(str(work / f"minivla_r{r}"), "stack", "50", str(work / f"eval_r{r}_stack50"))
                                for r in (15, 16)]
    for r in (15, 16):
        assert (keep / f"minivla_r{r}_fork" / "model.safetensors").exists()
        assert (work / f"diag_r{r}.jsonl").exists()
    n = len(calls)
    assert len(run()) == n  # a rerun finds every stage done and runs nothing again
