"""bench_rollout_fidelity.summarize: the goal compares synth with the floor on the same anchors."""


def _rec(seed, synth=None, floor=0.01):
    div = {"gt_vs_gt": floor}
    if synth is not None:
        div["synth_vs_gt"] = synth
    ro = {"gt_a": {"stop": "cap", "steps": 120}, "gt_b": {"stop": "cap", "steps": 120}}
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
