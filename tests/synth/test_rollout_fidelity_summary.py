"""bench_rollout_fidelity.summarize: the goal compares synth with the floor on the same anchors."""

import numpy as np
import pytest


def _rec(seed, synth=None, floor=0.01):
    div = {"gt_vs_gt": floor}
    if synth is not None:
        div["synth_vs_gt"] = synth
    ro = {"gt_a": {"stop": "cap", "steps": 120}, "gt_b": {"stop": "cap", "steps": 120}}
    if synth is not None:
        ro["synth"] = {"stop": "cap", "steps": 120}
    return dict(seed=seed, valid=True, divergence_m=div, rollouts=ro, errors={} if synth is not None else {"synth": "x"})


def test_floor_over_the_synthesized_anchors_drives_the_goal(load_benchmark):
    rf = load_benchmark("bench_rollout_fidelity")
    # synth exists on the three calm anchors; the two anchors where synthesis failed have wide floors
    recs = [_rec(0, 0.012, 0.008), _rec(1, 0.015, 0.010), _rec(2, 0.018, 0.012), _rec(3, None, 0.20), _rec(4, None, 0.30)]
    s = rf.summarize(recs)
    assert s["divergence"]["gt_vs_gt"]["median_cm"] == 1.2  # all five anchors
    assert s["divergence"]["gt_vs_gt_synth_anchors"]["n"] == 3
    assert abs(s["divergence"]["gt_vs_gt_synth_anchors"]["median_cm"] - 1.0) < 1e-9
    assert abs(s["median_ratio_synth_to_floor"] - 1.25) < 1e-9
    assert abs(s["median_ratio_synth_to_floor_same_anchors"] - 1.5) < 1e-9
    assert s["goal_met"] is True  # 1.5 cm median, 1.5 x on the same anchors
    recs[0]["divergence_m"]["synth_vs_gt"] = 0.019  # synth median now 1.8 cm: 1.8 x on the same anchors
    s = rf.summarize(recs)
    assert s["median_ratio_synth_to_floor"] <= 1.5 and s["goal_met"] is False
    # every rollout of _rec stops at the cap; the anchors without synthesis are not in the breakdown
    recs[0]["rollouts"]["synth"] = {"stop": "contact", "steps": 40}
    recs[1]["rollouts"]["synth"] = {"stop": "cap", "steps": 120}
    recs[1]["held"] = "red"
    by = rf.summarize(recs)["by_stop"]
    assert set(by) == {"synth contact, GT cap", "synth cap, GT cap"}
    c = by["synth contact, GT cap"]
    assert (c["anchors"], c["held"]) == (1, 0)
    assert abs(c["synth_median_cm"] - 1.9) < 1e-9 and abs(c["floor_median_cm"] - 0.8) < 1e-9
    assert (by["synth cap, GT cap"]["anchors"], by["synth cap, GT cap"]["held"]) == (2, 1)  # anchors 1 and 2
    assert "synth contact, GT cap" in rf.format_summary(rf.summarize(recs), "p")
    # the same anchors split by a cube held at the anchor (anchor 1: synth 1.5 cm, floor 1.0 cm)
    held = rf.summarize(recs)["by_held"]
    assert held["cube held"]["anchors"] == 1 and held["none held"]["anchors"] == 2
    assert held["cube held"]["ratio"] == pytest.approx(1.5)
    none = held["none held"]
    assert none["synth_median_cm"] == pytest.approx(1.85) and none["floor_median_cm"] == pytest.approx(1.0)
    assert "cube held at the anchor: 1 anchors, synth-vs-GT median 1.50 cm, floor 1.00 cm, ratio 1.50" in rf.format_summary(
        rf.summarize(recs), "p")


def test_the_same_anchor_ratio_carries_a_paired_bootstrap_interval(load_benchmark):
    rf = load_benchmark("bench_rollout_fidelity")
    rng = np.random.default_rng(3)
    floor = rng.uniform(0.005, 0.03, 200)
    recs = [_rec(i, 1.5 * f, f) for i, f in enumerate(floor)]  # synth exactly 1.5 x the floor everywhere
    s = rf.summarize(recs)
    lo, hi = s["median_ratio_same_anchors_ci95"]
    assert lo == pytest.approx(1.5) and hi == pytest.approx(1.5)  # paired resampling keeps the ratio
    recs = [_rec(i, rng.uniform(0.005, 0.05), f) for i, f in enumerate(floor)]  # unrelated: a wide interval
    lo, hi = rf.summarize(recs)["median_ratio_same_anchors_ci95"]
    assert lo < rf.summarize(recs)["median_ratio_synth_to_floor_same_anchors"] < hi and hi - lo > 0.2
    assert rf.bootstrap_ratio_ci(np.ones(1), np.ones(1)) is None
    with pytest.raises(ValueError, match="paired"):
        rf.bootstrap_ratio_ci(np.ones(3), np.ones(4))
