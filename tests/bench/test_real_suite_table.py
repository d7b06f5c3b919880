"""tools/real_suite_table.py: the paper's real-xArm6 table from the committed stores."""

import re

import pytest


def test_every_condition_pairs_at_least_20_episodes_and_the_deltas_add_up(load_tool):
    t = load_tool("real_suite_table")
    md = t.table()
    rows = [line for line in md.splitlines() if line.startswith("| ") and "/20 |" in line]
    assert len(rows) == len(t.CONDITIONS) == 5
    for row in rows:
        b, n, c, n2, delta = re.search(r"\| (\d+)/(\d+) \| (\d+)/(\d+) \| ([+-]\d+) \|$", row).groups()
        assert n == n2 and int(n) >= 20
        assert int(delta) == round(100 * (int(c) - int(b)) / int(n))
    assert md.count("/50") == 3  # the nominal row: pick, place, push over 50 episodes each


def test_a_task_missing_from_a_store_is_a_clear_error(load_tool):
    t = load_tool("real_suite_table")
    with pytest.raises(SystemExit, match="no paired valid episodes of stack-stack"):
        t.paired([], [], "stack-stack")
