"""tools/real_suite_table.py: the paper's real-xArm6 table from the committed stores."""

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _tool():
    spec = importlib.util.spec_from_file_location("real_suite_table", ROOT / "tools" / "real_suite_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_condition_pairs_at_least_20_episodes_and_the_deltas_add_up():
    t = _tool()
    md = t.table()
    rows = [line for line in md.splitlines() if line.startswith("| ") and "/20 |" in line]
    assert len(rows) == len(t.CONDITIONS) == 5
    for row in rows:
        b, n, c, n2, delta = re.search(r"\| (\d+)/(\d+) \| (\d+)/(\d+) \| ([+-]\d+) \|$", row).groups()
        assert n == n2 and int(n) >= 20
        assert int(delta) == round(100 * (int(c) - int(b)) / int(n))
    assert md.count("/50") == 3  # the nominal row: pick, place, push over 50 episodes each


def test_a_task_missing_from_a_store_is_a_clear_error():
    t = _tool()
    with pytest.raises(SystemExit, match="no paired valid episodes of stack-stack"):
        t.paired([], [], "stack-stack")
