"""Image fidelity of synthesis against SAPIEN renders (benchmarks/bench_synth_fidelity.py), small.

One LangSwitch switch episode (seed 9: pick-pick at the mid timing, a cube in the gripper
at the switch tick) driven by the scripted expert with a capture every 8 control steps,
then 3 imagined states (held, moved, held) compared with the simulator's render of the
same state. The full benchmark (>= 50 states) is the script itself.
"""

import json
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture
def b(load_benchmark):
    return load_benchmark("bench_synth_fidelity")


@pytest.fixture
def rb(b, load_benchmark):
    # b is registered first: the rollout benchmark imports it
    return load_benchmark("bench_rollout_fidelity")


def test_masked_metrics_and_changed_mask(b):
    a = np.full((8, 8, 3), 100, np.uint8)
    m = np.zeros((8, 8), bool)
    m[:4] = True
    c = a.copy()
    c[:4] += 10  # error only inside the mask
    assert b.l1_psnr(a, a, m) == (0.0, b.PSNR_CAP)
    l1, psnr = b.l1_psnr(a, c, m)
    assert l1 == pytest.approx(10.0) and psnr == pytest.approx(10 * np.log10(255**2 / 100.0))
    assert b.l1_psnr(a, c, ~m) == (0.0, b.PSNR_CAP)
    with pytest.raises(ValueError, match="at least one anchor"):
        b.run(Path("/nonexistent/never"), anchors=0, n_states=1)

    class F:  # a frame-like pair for changed_mask
        def __init__(self, rgb, seg):
            self.rgb, self.segmentation = rgb, seg

    seg = np.zeros((8, 8), np.int32)
    seg2 = seg.copy()
    seg2[0, 0] = 5
    rgb2 = a.copy()
    rgb2[7, 7] = [100, 100, 100 + b.RGB_CHANGE + 1]
    rgb2[6, 6] = [100, 100, 100 + b.RGB_CHANGE]  # at the threshold: unchanged
    chg = b.changed_mask(F(rgb2, seg2), F(a, seg))
    assert chg.sum() == 2 and chg[0, 0] and chg[7, 7]


@pytest.mark.sim
def test_fidelity_three_states(tmp_path, b):
    pytest.importorskip("corevla.envs.langswitch.env")
    s = b.run(tmp_path, anchors=1, n_states=3, seed_start=9, figure_states=1, quiet=True)
    assert s["anchors"] == 1 and s["states"] == 3 and s["complete"]
    recs = [json.loads(x) for x in (tmp_path / "states.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in recs] == ["held", "moved", "held"]
    assert all(r["tcp_shift_m"] >= 0.02 for r in recs)  # the arm moved in every state
    assert all(r["moved"] for r in recs)  # something is displaced (held or moved) in each
    base, wrist = s["views"]["base"], s["views"]["wrist"]
    # the exocentric view edits the real anchor frame: close to the simulator's render
    assert base["psnr_all"]["median"] > 28.0 and base["l1_all"]["median"] < 3.0, base
    assert base["psnr_changed"]["median"] > 18.0, base
    assert base["iou_static"]["median"] > 0.95, base
    # displaced objects are splatted from their voxel stores at the imagined pose
    assert base["iou_moved"]["n"] >= 2 and base["iou_moved"]["median"] > 0.5, base
    # the wrist view is reprojected entirely from the stores at the FK camera pose
    assert wrist["psnr_all"]["median"] > 15.0 and wrist["l1_all"]["median"] < 30.0, wrist
    assert wrist["changed_frac"]["median"] > base["changed_frac"]["median"]
    png = tmp_path / "synth_vs_gt.png"
    assert png.exists() and png.stat().st_size > 10_000
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["views"]["base"]["psnr_all"]["median"] == pytest.approx(base["psnr_all"]["median"])


def test_endpoint_divergence_aligns_at_the_shorter_rollout(rb):
    from corevla.imagine import Rollout

    def ro(points):
        return Rollout([np.r_[p, np.zeros(4)] for p in points], len(points) - 1, np.zeros((0, 7)), "cap", None, 1)

    a = ro([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.9, 0, 0]])
    b = ro([[0, 0, 0], [0.1, 0.3, 0], [0.2, 0.4, 0]])
    tcp = lambda q: np.asarray(q[:3])  # noqa: E731
    assert rb.endpoint_divergence(a, b, tcp) == pytest.approx(0.4)  # step 2, not a's endpoint
    assert rb.endpoint_divergence(b, a, tcp) == pytest.approx(0.4)
    assert rb.endpoint_divergence(a, a, tcp) == 0.0


@pytest.mark.sim
def test_rollout_fidelity_one_anchor(tmp_path, rb):
    pytest.importorskip("corevla.envs.langswitch.env")
    s = rb.run(tmp_path, f"{rb.__file__}:untrained_minivla", anchors=1, seed_start=1, quiet=True)
    assert s["anchors"] == 1 and s["complete"] and "untrained" in s["policy"]
    rec = [json.loads(x) for x in (tmp_path / "anchors.jsonl").read_text().splitlines()][-1]
    assert rec["valid"] and rec["pair"] == "push-push"
    ran = set(rec["rollouts"]) | set(rec["errors"])
    assert ran == {"synth", "gt_a", "gt_b", "synth_paired"}
    assert {"gt_a", "gt_b"} <= set(rec["rollouts"])  # simulator renders never fail
    assert len(set(rec["noise"][k] for k in ("synth", "gt_a", "gt_b"))) == 3
    assert rec["divergence_m"]["gt_vs_gt"] >= 0.0
    for r in rec["rollouts"].values():
        assert r["stop"] in ("contact", "cap") and 0 <= r["steps"] <= 15 * 8
    assert s["divergence"]["gt_vs_gt"]["n"] == 1
