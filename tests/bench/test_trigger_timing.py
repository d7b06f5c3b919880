"""tools/trigger_timing.py: first-trigger steps against outcomes, on hand-made records and on
the committed CoRe store."""

from pathlib import Path

import pytest

from corevla.bench.store import ResultStore

ROOT = Path(__file__).resolve().parents[2]


def _rec(task, success, trigger=None, valid=True):
    return dict(task=task, success=success, valid=valid, method="core",
                recoveries=[] if trigger is None else [dict(trigger_step=trigger)])


def test_rows_split_outcomes_by_trigger(load_tool):
    t = load_tool("trigger_timing")
    recs = [_rec("pick-pick", True, 100), _rec("pick-pick", True, 300), _rec("pick-pick", False, 550),
            _rec("pick-pick", False), _rec("pick-pick", False, valid=False), _rec("push-push", True)]
    (row,) = t.timing_rows(recs, ["pick-pick"])
    assert row["episodes"] == 4  # the invalid one is left out
    assert row["success_recovered"] == 2 and row["success_trigger_steps"] == (100, 200, 300)
    assert row["failure_recovered"] == 1 and row["failure_trigger_steps"] == (550, 550, 550)
    assert row["failure_untriggered"] == 1 and row["success_untriggered"] == 0
    assert "| pick-pick | 4 | 0 | 2 | 100 / 200 / 300 | 1 | 1 | 550 / 550 / 550 |" in t.markdown([row])
    with pytest.raises(SystemExit, match="no valid episodes of 'stack-stack'"):
        t.timing_rows(recs, ["stack-stack"])


def test_figure_is_written_and_repeats_byte_for_byte(load_tool, tmp_path):
    t = load_tool("trigger_timing")
    recs = [_rec("pick-pick", True, 100), _rec("pick-pick", False, 550), _rec("pick-pick", False)]
    a, b = t.figure(recs, ["pick-pick"], tmp_path / "a.png"), t.figure(recs, ["pick-pick"], tmp_path / "b.png")
    assert a.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and a.read_bytes() == b.read_bytes()


def test_the_committed_store_separates_early_and_late_triggers(load_tool):
    """Session 50's reading of the At a glance CoRe store: on pick→pick every recovery that
    fired by step 473 succeeded and every later one failed."""
    t = load_tool("trigger_timing")
    recs = ResultStore(ROOT / "results" / "core_s33_pairs_s44" / "episodes.jsonl").records()
    (row,) = t.timing_rows(recs, ["pick-pick"])
    assert row["success_trigger_steps"][2] < row["failure_trigger_steps"][0]
    assert row["episodes"] == 60
