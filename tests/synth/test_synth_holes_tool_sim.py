"""tools/synth_holes.py draws one row per sampled control step and reports its hole fractions."""

import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[2]


def test_synth_holes_draws_gt_synth_holes_and_coverage_per_row(tmp_path):
    out = tmp_path / "holes.png"
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "synth_holes.py"), "--policy", "minivla-untrained",
                          "--seed", "1", "--every", "40", "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    fracs = re.search(r"wrist hole fraction per row: \[(.*)\]", run.stdout).group(1).split(",")
    fracs = [float(f) for f in fracs]
    assert fracs and all(0.0 <= f <= 1.0 for f in fracs)
    assert fracs[0] < 0.2  # the anchor view itself was captured: nearly no holes
    img = cv2.imread(str(out))
    assert img.shape[1] == 4 * 128 and img.shape[0] == 128 * len(fracs)  # four panels per row
