"""`corevla compare`: two evaluation folders episode by episode."""

from pathlib import Path

import pytest

from corevla.bench.compare import CompareError, compare_runs, write_comparison
from corevla.bench.manifest import build_manifest
from corevla.bench.report import load_runs
from corevla.cli import main
from corevla.envs.langswitch.pairs import load_min_completion
from tests.bench.synthetic import ALL_CELLS, write_synthetic_run

RESULTS = Path(__file__).resolve().parents[2] / "results"


def test_sessions_43_and_44_core_stores_have_the_same_outcomes_and_18_step_differences():
    """The committed CoRe stores of sessions 43 (unseeded planning) and 44 (seeded): every one of
    the 540 switch episodes ends the same, 522 also take the same number of steps (results.md)."""
    c = compare_runs(RESULTS / "core_s33_pairs_s43", RESULTS / "core_s33_pairs_s44")
    total = c.cells["Switch (all pairs)"]
    assert (total.matched, total.both_valid, total.same_outcome, total.same_steps) == (540, 540, 540, 522)
    assert (total.success_a, total.success_b, total.gained, total.lost) == (414, 414, 0, 0)
    assert len(c.differences) == 18 and not c.identical
    assert {d["task"] for d in c.differences} == {"place-place", "stack-stack"}
    assert all(d["success_a"] == d["success_b"] and d["steps_a"] != d["steps_b"] for d in c.differences)
    assert c.cells["Pc→Pc"].same_steps == 49 and c.cells["St→St"].same_steps == 53


def test_session_45s_table_on_an_avx512_cpu_is_session_44s_episode_for_episode():
    """Session 45 reran session 44's CoRe command on an AVX-512 VM: with the kernels held to AVX2
    every episode is session 44's (AVX2 VM); with the libraries' own kernels 67 of 540 are."""
    pinned = compare_runs(RESULTS / "core_s33_pairs_s44", RESULTS / "core_s33_pairs_s45_pinned")
    assert pinned.identical and pinned.cells["Switch (all pairs)"].same_steps == 540
    native = compare_runs(RESULTS / "core_s33_pairs_s44", RESULTS / "core_s33_pairs_s45_avx512")
    sw = native.cells["Switch (all pairs)"]
    assert (sw.same_outcome, sw.same_steps, sw.gained, sw.lost) == (487, 67, 24, 29)


def test_a_run_against_itself_is_identical_and_the_cli_exit_code_says_so(synthetic_runs, tmp_path, capsys):
    a = synthetic_runs[1]
    c = compare_runs(a, a)
    assert c.identical and c.only_a == c.only_b == 0
    for cell in c.cells.values():
        assert cell.same_outcome == cell.same_steps == cell.both_valid
    assert main(["compare", str(a), str(a), "--fail-on-difference", "--out", str(tmp_path / "cmp")]) == 0
    assert "Run against run" in capsys.readouterr().out
    assert (tmp_path / "cmp" / "differences.csv").read_text().count("\n") == 1  # the header alone


def test_gained_and_lost_match_the_records_of_two_different_runs(tmp_path):
    a = write_synthetic_run(tmp_path / "a", "pi0", ["core"], 3, seed=5)
    b = write_synthetic_run(tmp_path / "b", "pi0", ["core"], 3, seed=6)
    ra = {(r["task"], r["timing"], r["seed"]): r for r, _ in load_runs([a])[0]}
    rb = {(r["task"], r["timing"], r["seed"]): r for r, _ in load_runs([b])[0]}
    both = [k for k in ra if k[1] is not None and ra[k]["valid"] and rb[k]["valid"]]
    gained = sum(rb[k]["success"] and not ra[k]["success"] for k in both)
    lost = sum(ra[k]["success"] and not rb[k]["success"] for k in both)
    c = compare_runs(a, b)
    sw = c.cells["Switch (all pairs)"]
    assert (sw.both_valid, sw.gained, sw.lost) == (len(both), gained, lost)
    assert sw.success_b - sw.success_a == gained - lost
    assert c.cells["No-Switch (all skills)"].matched == 5 * 3
    assert len(c.differences) > 0  # the step counts are drawn independently
    write_comparison(c, tmp_path / "out")
    rows = (tmp_path / "out" / "differences.csv").read_text().splitlines()
    assert len(rows) == 1 + len(c.differences)
    assert main(["compare", str(a), str(b), "--fail-on-difference"]) == 1


def test_folders_without_common_episodes_or_records_are_clear_errors(tmp_path, capsys):
    other = write_synthetic_run(tmp_path / "other", "pi0", ["core"], 2, seed=1)
    shifted = write_synthetic_run(tmp_path / "shifted", "pi0", ["core"], 2, seed=1, seed_start=100)
    with pytest.raises(CompareError, match="share no episode"):
        compare_runs(other, shifted)
    empty = tmp_path / "empty"  # a manifest, nothing run yet
    empty.mkdir()
    build_manifest("pi0", ["core"], ALL_CELLS, 2, m_a=load_min_completion("expert"),
                   validity="static").write(empty / "manifest.jsonl")
    (empty / "episodes.jsonl").write_text("")
    with pytest.raises(CompareError, match="holds no episode record"):
        compare_runs(other, empty)
    assert main(["compare", str(other), str(tmp_path / "missing")]) == 2
    assert "has no episodes.jsonl" in capsys.readouterr().err
