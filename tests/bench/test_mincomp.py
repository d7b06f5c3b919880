"""M_A (minimum completion time): measured by rollouts, or read from an eval run."""

import json

import pytest

import corevla.bench.mincomp as mc


@pytest.fixture()
def table(tmp_path, monkeypatch):
    path = tmp_path / "min_completion.json"
    path.write_text(json.dumps({"other": {"M_A": {"pick": 1}}}))
    monkeypatch.setattr(mc, "MIN_COMPLETION_FILE", path)
    return path


def _rec(skill, seed, steps, success, **kw):
    return dict(dict(family="no-switch", method="bare", valid=True, policy="p", task=skill, seed=seed, steps=steps,
                     success=success), **kw)


def test_from_run_takes_the_first_seeds_per_skill(tmp_path, table):
    run = tmp_path / "run"
    run.mkdir()
    recs = [_rec("push", 3, 90, True), _rec("push", 1, 120, True), _rec("push", 2, 80, False),
            _rec("push", 4, 50, True),  # past the first 3 seeds: not used
            _rec("push", 0, 10, True, method="core"), _rec("push", 0, 10, True, valid=False)]
    (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    got = mc.from_run(run, "p", 3, ["push"])
    assert got["M_A"] == {"push": 90} and got["success_rate"] == {"push": pytest.approx(2 / 3)}
    assert got["seeds"] == [1, 3]
    saved = json.loads(table.read_text())
    assert saved["p"]["M_A"] == {"push": 90} and saved["other"] == {"M_A": {"pick": 1}}  # others kept
    with pytest.raises(ValueError, match="need 5: pass --episodes 4 to use those"):
        mc.from_run(run, "p", 5, ["push"])
    with pytest.raises(ValueError, match="no valid bare No-Switch pick episode of p: run them with `corevla eval"):
        mc.from_run(run, "p", 1, ["pick"])
    with pytest.raises(FileNotFoundError, match="corevla eval"):
        mc.from_run(tmp_path, "p", 1, ["push"])


def test_the_cli_says_what_is_missing_in_one_line(tmp_path, table):
    from corevla.cli import main

    run = tmp_path / "run"
    run.mkdir()
    (run / "episodes.jsonl").write_text(json.dumps(_rec("push", 0, 50, False)) + "\n")
    with pytest.raises(SystemExit, match=r"corevla mincomp: p never succeeded at push in 1 clean rollouts"):
        main(["mincomp", "--policy", "p", "--from-run", str(run), "--skills", "push", "--episodes", "1"])
    with pytest.raises(SystemExit, match=r"corevla mincomp: .* 1 valid bare No-Switch push episodes of p, need 20"):
        main(["mincomp", "--policy", "p", "--from-run", str(run), "--skills", "push"])


def test_measured_by_expert_rollouts(table):
    got = mc.measure_min_completion("expert", 1, 1000, ["push"])
    assert got["success_rate"] == {"push": 1.0} and 20 < got["M_A"]["push"] < 400
    assert json.loads(table.read_text())["expert"]["M_A"]["push"] == got["M_A"]["push"]


def test_a_skill_never_completed_is_an_error_or_takes_the_named_fallback(tmp_path, table):
    run = tmp_path / "run"
    run.mkdir()
    recs = [_rec("stack", 1, 600, False), _rec("stack", 2, 600, False), _rec("push", 1, 70, True)]
    (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    with pytest.raises(RuntimeError, match="never succeeded at stack.*--fallback expert"):
        mc.from_run(run, "p", 1, ["push", "stack"])
    with pytest.raises(RuntimeError, match="fallback 'other' has no M_A for stack"):
        mc.from_run(run, "p", 1, ["push", "stack"], fallback="other")
    assert "p" not in json.loads(table.read_text())  # a failed fallback writes nothing
    saved = json.loads(table.read_text())
    saved["other"]["M_A"]["stack"] = 297
    table.write_text(json.dumps(saved))
    got = mc.from_run(run, "p", 1, ["push", "stack"], fallback="other")
    assert got["M_A"] == {"push": 70, "stack": 297} and got["success_rate"] == {"push": 1.0, "stack": 0.0}
    assert got["M_A_source"] == {"stack": "other (no success of p in 1 rollouts)"}
    # measured later with a success, the skill's own M_A replaces the fallback and its source
    (run / "episodes.jsonl").write_text(json.dumps(_rec("stack", 1, 400, True)) + "\n")
    got = mc.from_run(run, "p", 1, ["stack"], fallback="other")
    assert got["M_A"]["stack"] == 400 and "M_A_source" not in got


def test_a_checkpoint_named_another_way_updates_its_own_entry(tmp_path, table, monkeypatch):
    """Records and the table name the checkpoint ``ckpt/x``; measured with its absolute
    path, its records are found and its entry updated, not a second one added."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ckpt" / "x").mkdir(parents=True)
    saved = json.loads(table.read_text())
    saved["ckpt/x"] = {"M_A": {"pick": 55}}
    table.write_text(json.dumps(saved))
    run = tmp_path / "run"
    run.mkdir()
    (run / "episodes.jsonl").write_text(json.dumps(_rec("push", 0, 70, True, policy="ckpt/x")) + "\n")
    got = mc.from_run(run, str(tmp_path / "ckpt" / "x"), 1, ["push"])
    assert got["M_A"] == {"pick": 55, "push": 70}
    assert sorted(json.loads(table.read_text())) == ["ckpt/x", "other"]
