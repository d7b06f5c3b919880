"""tools/threshold_sweep.py: the candidates are CoRe with one CoReConfig field replaced, and
the sweep table reads each candidate's statistics off the records."""

import pytest


def _rec(method, task, success, restored, post=None):
    return dict(policy="p", method=method, task=task, timing="mid", family="re-skilling", valid=True,
                success=success, n_restored=restored, post_handoff_steps=post, recoveries=[{}] if post else [])


def test_candidates_replace_one_field_of_the_paper_config(load_tool):
    from corevla.config import CoReConfig
    from corevla.core import CoReController
    from corevla.policy.minivla.weights import STAND_IN
    from corevla.policy.registry import load_policy

    sweep = load_tool("threshold_sweep")
    pol = load_policy(str(STAND_IN))
    ctl = sweep.delta_0p15(pol, str(STAND_IN / "bank.npz"))
    assert isinstance(ctl, CoReController) and ctl.config.anchor_delta == 0.15
    assert ctl.config.subset_eps == CoReConfig().subset_eps
    assert sweep.eps_0p016(pol, str(STAND_IN / "bank.npz")).config.subset_eps == 0.016
    assert sweep.delta_0p09(pol, str(STAND_IN / "bank.npz")).config == CoReConfig()  # plain CoRe
    with pytest.raises(ValueError, match="needs a detection bank"):
        sweep.delta_0p15(pol, None)


def test_sweep_table_per_candidate_with_the_default_in_both_sweeps(load_tool):
    sweep = load_tool("threshold_sweep")
    m = "tools/threshold_sweep.py:"
    recs = [_rec(m + "delta_0p09", "pick-push", True, 1, 40), _rec(m + "delta_0p09", "place-pull", True, 0, 60),
            _rec(m + "delta_0p24", "pick-push", False, 2), _rec(m + "delta_0p24", "place-pull", True, 1, 100),
            _rec(m + "eps_0p2", "pick-push", True, 0, 50), _rec(m + "eps_0p2", "place-pull", False, 0),
            _rec("core", "pick-push", True, 1, 40)]  # not a candidate
    rows = sweep.sweep_table(recs)
    assert [(r["kind"], r["value"]) for r in rows] == [("delta", 0.09), ("delta", 0.24), ("eps", 0.05), ("eps", 0.2)]
    d09, d24, e05, e2 = rows
    assert (d09["sr"], d09["restored"], d09["post_handoff"]) == (100.0, 0.5, 50.0)
    assert (d24["sr"], d24["restored"], d24["post_handoff"]) == (50.0, 1.5, 100.0)
    assert {k: e05[k] for k in ("sr", "restored", "post_handoff")} == {k: d09[k] for k in ("sr", "restored", "post_handoff")}
    assert e2["sr"] == 50.0 and e2["restored"] == 0.0
