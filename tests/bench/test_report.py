"""`corevla report` from synthetic records: files, numbers, and the paper's definitions."""

import csv
import io
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from corevla.bench.report import load_runs
from corevla.bench.tables import (
    ablation_table,
    detection_table,
    langswitch_rows,
    langswitch_table,
    mcnemar_exact_p,
    no_switch_table,
    paired_table,
    per_cell_paper_table,
    timing_series,
)
from corevla.envs.langswitch.pairs import PAIRS, TIMINGS


def _records(dirs):
    pairs, _ = load_runs(dirs)
    return [r for r, _ in pairs]


def test_report_writes_every_table_and_figure(synthetic_report):
    out = synthetic_report
    for stem in ("langswitch", "per_cell", "no_switch", "ablation", "paired", "restored_by_family", "detection"):
        assert (out / f"{stem}.md").read_text().startswith("## ")
        rows = list(csv.reader(io.StringIO((out / f"{stem}.csv").read_text())))
        assert len(rows) >= 2 and all(len(r) == len(rows[0]) for r in rows)
    for fig in ("timing", "restoration_by_family", "planning_vs_physical", "trigger_timing"):
        data = (out / f"{fig}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    page = (out / "index.html").read_text()
    for link in ("langswitch.md", "per_cell.csv", "timing.png", "episodes.csv", "report.md"):
        assert f'href="{link}"' in page or f'src="{link}"' in page
    srcs = re.findall(r'<video[^>]* src="([^"]+)"', page)
    assert len(srcs) == 3  # relative paths that resolve from the report folder
    assert all(not s.startswith("/") and (out / s).is_file() for s in srcs)
    assert (out / "episodes.csv").read_text().count("\n") == 1 + 4 * 32 * 4 + 2 * 32 * 4


def test_main_table_matches_the_first_version_and_hand_computation(synthetic_runs):
    recs = _records(synthetic_runs)
    t = langswitch_rows(recs)
    # the first version's Markdown table renders the same rows
    assert langswitch_table(recs).splitlines()[2:] == t.markdown().split("\n\n")[1].splitlines()[2:]
    row = next(r for r in t.rows if r[:2] == ["pi0", "core"])
    col = t.header.index("Pk→Ps")
    rates = []
    for tm in TIMINGS:
        v = [r["success"] for r in recs if (r["policy"], r["method"], r["task"], r["timing"]) == ("pi0", "core", "pick-push", tm)]
        rates.append(100 * np.mean(v))
    assert row[col] == f"{np.mean(rates):.1f}±{np.std(rates, ddof=1):.1f}"


def test_invalid_records_are_kept_out_of_the_tables(synthetic_runs):
    recs = _records(synthetic_runs)
    t = per_cell_paper_table(recs)
    row = next(r for r in t.rows if r[0] == "pi0" and r[2] == "pick→pick")
    assert row[t.header.index("Bare M")].endswith("(3)")  # seed 1 was invalid at run time
    assert row[t.header.index("Bare S")].endswith("(4)")


def test_no_switch_table_has_skills_and_mean(synthetic_runs):
    t = no_switch_table(_records(synthetic_runs))
    assert [r[0] for r in t.rows] == ["pick", "push", "place", "pull", "stack", "Mean"]
    assert t.header[1:] == ["pi0", "pi0 + CoRe", "pi0 + CoRe w/o Sub", "pi0 + Episode Reset", "pi05", "pi05 + CoRe"]
    vals = [float(r[1].split()[0]) for r in t.rows[:5]]
    assert t.rows[5][1] == f"{np.mean(vals):.1f}"
    switch_only = [r for r in _records(synthetic_runs) if r.get("timing")]
    assert no_switch_table(switch_only).rows == []  # no empty skill rows: the page prints "(no episodes)"


def _ep(method, task, timing, success, **kw):
    fam = next(p.family for p in PAIRS if p.name == task)
    return dict(policy="p", method=method, task=task, family=fam, timing=timing, seed=0, valid=True, success=success, **kw)


def test_ablation_follows_the_paper_definitions():
    recs = [
        _ep("core", "pick-push", "shallow", True, n_restored=1, post_handoff_steps=10, recoveries=[{}]),
        _ep("core", "pick-push", "shallow", True, n_restored=0, post_handoff_steps=30, recoveries=[{}]),
        _ep("core", "pick-push", "mid", True, n_restored=2, post_handoff_steps=50, recoveries=[{}]),
        _ep("core", "pick-push", "mid", False, n_restored=1, post_handoff_steps=1000, recoveries=[{}]),  # failed: not counted
        _ep("core", "push-pull", "mid", True, n_restored=0, post_handoff_steps=7, recoveries=[]),  # no recovery: not counted
        _ep("bare", "pick-push", "shallow", False),
    ]
    t = ablation_table(recs)
    core = next(r for r in t.rows if r[1] == "CoRe")
    assert core[2:] == ["83.3", "0.80", "35.0", "5"]  # SR: mean(100, 50, 100); steps: mean(mean(10, 30), 50)
    bare = next(r for r in t.rows if r[1] == "Bare")
    assert bare[2:] == ["0.0", "–", "–", "1"]


def test_paired_table_counts_gains_and_losses_on_shared_episodes_only():
    def ep(method, task, seed, success):
        return dict(_ep(method, task, "mid", success), seed=seed)

    recs = [ep("bare", "pick-pick", s, s == 0) for s in range(4)]  # bare solves seed 0 only
    recs += [ep("core", "pick-pick", s, s != 0) for s in range(4)]  # core: all but seed 0 -> gained 3, lost 1
    recs += [ep("core", "pick-pick", 9, True)]  # no bare twin: not paired
    recs += [ep("bare", "push-pull", 0, True), ep("core", "push-pull", 0, True)]  # concordant
    recs += [ep("core+oracle", "pick-pick", s, True) for s in range(4)]  # vs core: gained 1; vs bare: 3/0
    t = paired_table(recs)
    assert [r[1] for r in t.rows] == ["CoRe vs Bare", "CoRe (oracle trigger) vs Bare", "CoRe (oracle trigger) vs CoRe"]
    assert t.rows[1][2] == "3/0" and t.rows[2][2] == "1/0" and t.rows[2][-1] == "4"
    row = dict(zip(t.header, t.rows[0]))
    assert row["Methods"] == "CoRe vs Bare" and row["Pk→Pk"] == "3/1" and row["Ps→Pl"] == "0/0"
    assert row["Switch"] == "3/1" and row["Paired episodes"] == "5" and row["Pc→Pc"] == "–"
    assert float(row["McNemar p"]) == mcnemar_exact_p(3, 1) == 0.625  # 2 * (1 + 4) / 16
    assert mcnemar_exact_p(0, 0) == 1.0 and mcnemar_exact_p(10, 0) == 2 / 1024
    with pytest.raises(ValueError, match=">= 0"):
        mcnemar_exact_p(-1, 2)


def test_detection_table_counts_triggers_delays_and_false_triggers():
    def core(task, timing, first, false=0, unscored=0):
        return _ep("core", task, timing, first is not None, switch_tick=100, n_triggers=int(first is not None) + false,
                   first_trigger_step=first, false_triggers=false, unscored_queries=unscored)

    recs = [
        core("pick-push", "mid", 108), core("pick-push", "deep", 140), core("pick-push", "mid", None, false=1),
        core("stack-pick", "mid", None, unscored=12), core("pick-pick", "mid", 116),
        dict(policy="p", method="core", task="push", family="no-switch", timing=None, seed=0, valid=True,
             success=True, n_triggers=1, first_trigger_step=None, false_triggers=1, unscored_queries=0),
        _ep("bare", "pick-push", "mid", False),  # bare episodes have no detection
    ]
    rows = {r[2]: r[3:] for r in detection_table(recs).rows}
    assert list(rows) == ["re-grounding", "re-skilling", "no switch"]
    # re-skilling: 2 of 4 triggered, delays 8 and 40 steps, one false trigger, 12 unscored queries
    assert rows["re-skilling"] == ["4", "50.0", "24", "37", "1", "12"]
    assert rows["re-grounding"] == ["1", "100.0", "16", "16", "0", "0"]
    assert rows["no switch"] == ["1", "–", "–", "–", "1", "0"]


def test_timing_series_is_the_mean_over_pairs():
    recs = [_ep("bare", "pick-push", "shallow", True), _ep("bare", "push-pull", "shallow", False),
            _ep("bare", "push-pull", "shallow", False), _ep("bare", "push-pull", "deep", True)]  # fmt: skip
    assert timing_series(recs) == {("p", "bare"): {"shallow": 50.0, "deep": 100.0}}


def test_report_lists_bad_records_and_leaves_them_out(synthetic_runs, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(synthetic_runs[1], run)
    lines = (run / "episodes.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    rec["success"] = not rec["success"]  # tampered: the checksum no longer matches
    lines[0] = json.dumps(rec)
    (run / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    r = subprocess.run([sys.executable, "-m", "corevla.cli", "report", str(run)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    page = (run / "report" / "index.html").read_text()
    assert "checksum" in page and f"{len(lines) - 1}/{len(lines)}" in page


def test_bare_only_run_renders_dashes_and_skips_figures_without_data(tmp_path):
    from tests.bench.synthetic import write_synthetic_run

    from corevla.bench.report import write_report

    run = write_synthetic_run(tmp_path / "bare", "pi0", ["bare"], 2, seed=3)
    out = write_report([run])
    assert (out / "timing.png").exists()
    for fig in ("restoration_by_family", "planning_vs_physical", "trigger_timing"):
        assert not (out / f"{fig}.png").exists(), fig
    page = (out / "index.html").read_text()
    assert page.count("no data in the records yet") == 3
    abl = (out / "ablation.csv").read_text().splitlines()
    assert abl[1].split(",")[3:5] == ["–", "–"]


def test_recovery_times_read_the_core_loop_records():
    from corevla.bench.tables import recovery_times

    recs = [
        _ep("core", "pick-push", "mid", True, recoveries=[{"planning_s": 9.5, "physical_steps": 200},
                                                           {"planning_s": 4.0, "physical_s": 3.0}]),
        _ep("core", "pick-push", "mid", True, planning_s=2.0, physical_s=1.0),  # no recoveries list: own fields
        _ep("core", "pick-push", "mid", True, recoveries=[]),
    ]  # fmt: skip
    assert recovery_times(recs) == {("p", "core"): {"planning_s": [9.5, 4.0, 2.0], "physical_s": [10.0, 3.0, 1.0]}}
