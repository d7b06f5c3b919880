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


@pytest.mark.parametrize("cmd, expected", [
    (["eval", "--pairs", "pick-nope"], "corevla eval: unknown pair 'pick-nope'; valid pairs: pick-pick"),
    (["eval", "--pairs", "pick-push", "--timings", "mid,late"], "corevla eval: unknown timing 'late'"),
    (["eval", "--bench", "libero", "--skills", "pick"], "corevla eval: unknown bench 'libero'; available: langswitch"),
    (["eval"], "corevla eval: nothing to evaluate: give --skills and/or --pairs"),
    (["perturb", "run", "--method", "bare", "--timings", "late"], "corevla perturb run: unknown timing 'late'"),
    (["calibrate", "--bench", "libero", "--policy", "minivla"], "corevla calibrate: unknown bench 'libero'"),
])
def test_an_unknown_option_value_is_one_line_naming_the_command(cmd, expected, tmp_path):
    with pytest.raises(SystemExit, match=expected):
        main([*cmd, "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("cmd", [
    ["eval", "--policy", "expert"],
    ["calibrate", "--policy", "minivla"],
    ["mincomp", "--policy", "expert"],
    ["perturb", "phases", "--policy", "minivla"],
    ["data", "langswitch", "--episodes-per-skill", "1"],
])
def test_an_unknown_skill_is_refused_before_any_rollout(cmd, tmp_path):
    out = [] if cmd[0] == "mincomp" else ["--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit, match=rf"corevla {cmd[0]}.*: unknown skill 'stak'; valid skills: pick, push, pull, place, stack"):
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


@pytest.mark.parametrize("method", ["bare,bogus", "bogus"])
def test_perturb_refuses_an_unknown_method_before_the_bank_lookup(method, tmp_path):
    """Not "needs a detection bank" (the misleading miss of before), nor seeds run with a bank given."""
    from corevla.policy.minivla.weights import STAND_IN

    bank = STAND_IN / "bank.npz"
    for extra in ([], ["--bank", str(bank)]):
        with pytest.raises(SystemExit, match=r"corevla perturb run: unknown method 'bogus'; valid: bare, core.*; or bare-k8"):
            main(["perturb", "run", "--policy", str(STAND_IN), "--method", method, "--tasks", "pick+displace",
                  "--episodes", "1", *extra, "--out", str(tmp_path / "out")])
        assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("cmd", [
    ["eval", "--pairs", "pick-push", "--episodes", "1"],
    ["demo", "--bank", "checkpoints/minivla_s33_robotface250/bank.npz"],
])
def test_a_policy_without_min_completion_times_is_refused_with_what_to_run(cmd, tmp_path):
    """Switch ticks are fractions of M_A: a policy of one's own has none until `corevla mincomp`."""
    with pytest.raises(SystemExit, match=rf"corevla {cmd[0]}: no minimum completion times M_A for policy "
                                         r"'examples/own_policy.py:make' .*`corevla mincomp --policy"):
        main([*cmd, "--policy", "examples/own_policy.py:make", "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_the_per_policy_tables_find_a_checkpoint_by_its_absolute_path():
    from corevla.envs.langswitch.pairs import load_min_completion
    from corevla.envs.langswitch.perturb import load_phases
    from corevla.policy.minivla.weights import STAND_IN, STAND_IN_KEY

    assert STAND_IN.is_absolute() and str(STAND_IN) != STAND_IN_KEY
    assert load_min_completion(str(STAND_IN)) == load_min_completion(STAND_IN_KEY)
    assert load_phases(str(STAND_IN)) == load_phases(STAND_IN_KEY)


def test_calibrate_refuses_an_out_that_is_no_npz_before_any_rollout(tmp_path):
    from corevla.policy.minivla.weights import STAND_IN

    with pytest.raises(SystemExit, match=r"corevla calibrate: a bank is one .npz file: --out must end in .npz"):
        main(["calibrate", "--policy", str(STAND_IN), "--out", str(tmp_path / "bank.json")])
    assert list(tmp_path.iterdir()) == []


def test_mincomp_from_a_folder_that_is_no_run_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="corevla mincomp: .* has no episodes.jsonl: pass folders written by"):
        main(["mincomp", "--policy", "expert", "--from-run", str(tmp_path)])


def test_version(capsys):
    with pytest.raises(SystemExit):
        main(["--version"])
    from importlib.metadata import version

    assert capsys.readouterr().out.strip() == f"corevla {version('corevla')}"  # pyproject.toml's version
