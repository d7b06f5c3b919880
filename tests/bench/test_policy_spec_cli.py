"""A ``--policy`` no loader accepts is refused by every command before any work starts:
one clear line naming the forms tried, and nothing written to the output folder."""

from __future__ import annotations

import pytest

from corevla.cli import main
from corevla.policy.registry import PolicySpecError, resolve_policy


@pytest.mark.parametrize("cmd", [
    ["eval", "--skills", "pick", "--episodes", "1"],
    ["eval", "--method", "bare,core", "--pairs", "pick-push", "--timings", "mid", "--episodes", "1"],
    ["perturb", "run", "--method", "bare,core", "--tasks", "pick+displace", "--episodes", "1"],
    ["calibrate", "--episodes-per-task", "2"],
])
def test_unknown_policy_is_refused_before_any_output(cmd, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match=rf"corevla {cmd[0]}.*unknown policy 'no-such-policy'.*minivla"):
        main([*cmd, "--policy", "no-such-policy", "--out", str(out)])
    assert not out.exists()


def test_resolve_policy_names_each_failure_and_loads_nothing(tmp_path):
    with pytest.raises(PolicySpecError, match="cannot be loaded: No module named 'no_such_module'"):
        resolve_policy("no_such_module:factory")
    with pytest.raises(PolicySpecError, match="neither a minivla checkpoint"):
        resolve_policy(str(tmp_path))  # an empty folder
    (tmp_path / "model.safetensors").write_bytes(b"not weights")  # resolves: the loader checks the bytes later
    assert callable(resolve_policy(str(tmp_path)))
    assert callable(resolve_policy("ws://127.0.0.1:1"))  # connects only when called


@pytest.mark.parametrize("cmd, expected", [
    (["eval", "--skills", "pick", "--camera-size", "0"], "argument --camera-size: want a whole number >= 1, got 0"),
    (["eval", "--skills", "pick", "--episodes", "x"], "argument --episodes: want a whole number >= 1, got 'x'"),
    (["perturb", "run", "--workers", "0"], "argument --workers: want a whole number >= 1, got 0"),
])
def test_counts_and_sizes_below_one_are_refused_by_the_parser(cmd, expected, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([*cmd, "--out", str(tmp_path / "out")])
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flag, value, expected", [
    ("--pair", "pick-nope", "corevla demo: unknown pair 'pick-nope'; valid pairs: pick-pick"),
    ("--timing", "late", "corevla demo: unknown timing 'late'; valid timings: shallow, mid, deep"),
])
def test_demo_refuses_an_unknown_pair_or_timing(flag, value, expected, tmp_path):
    with pytest.raises(SystemExit, match=expected):
        main(["demo", flag, value, "--out", str(tmp_path / "demo")])
    assert not (tmp_path / "demo").exists()


@pytest.mark.parametrize("cmd", [
    ["eval", "--policy", "expert"],
    ["calibrate", "--policy", "minivla"],
    ["mincomp", "--policy", "expert"],
    ["perturb", "phases", "--policy", "minivla"],
    ["data", "langswitch", "--episodes-per-skill", "1"],
])
def test_an_unknown_skill_is_refused_before_any_rollout(cmd, tmp_path):
    out = [] if cmd[0] == "mincomp" else ["--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit, match="unknown skill 'stak'; valid skills: pick, push, pull, place, stack"):
        main([*cmd, "--skills", "pick,stak", *out])
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("cmd", [
    ["eval", "--method", "core", "--skills", "pick", "--episodes", "1"],
    ["perturb", "run", "--method", "bare,core", "--tasks", "pick+displace", "--episodes", "1"],
])
def test_a_file_that_is_no_bank_is_refused_before_any_episode(cmd, tmp_path):
    from corevla.policy.minivla.weights import STAND_IN

    bad = tmp_path / "bad.npz"
    bad.write_text("not a bank")
    with pytest.raises(SystemExit, match=rf"corevla {cmd[0]}.*{bad} is not a readable .npz calibration bank"):
        main([*cmd, "--policy", str(STAND_IN), "--bank", str(bad), "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_mincomp_from_a_folder_that_is_no_run_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="corevla mincomp: .* has no episodes.jsonl: pass folders written by"):
        main(["mincomp", "--policy", "expert", "--from-run", str(tmp_path)])


def test_version(capsys):
    with pytest.raises(SystemExit):
        main(["--version"])
    from importlib.metadata import version

    assert capsys.readouterr().out.strip() == f"corevla {version('corevla')}"  # pyproject.toml's version
