"""End to end on the real simulator with the bundled policy and its bank (issue 7), or,
until they ship, the committed stand-in checkpoint and its bank (``demo_policy``).

The demo episode (``corevla.bench.demo``): the bare frozen policy fails after the
instruction switch; wrapped by CoRe, the same policy with the same seeds recovers.
"""

import pytest

from corevla.bench.demo import demo_policy

pytestmark = [pytest.mark.sim]


def test_bare_fails_and_core_recovers_on_the_demo_episode():
    from corevla.bench.controllers import PolicyController
    from corevla.bench.demo import DEMO_PAIR, DEMO_SEED, DEMO_TIMING
    from corevla.bench.episode import run_episode
    from corevla.core import CoReController
    from corevla.detect import load_bank
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.registry import load_policy

    policy, key, bank, _ = demo_policy()
    assert bank is not None, "neither the bundled weights and bank nor the stand-in checkpoint with its bank.npz"
    pol = load_policy(policy)
    spec = make_spec(DEMO_SEED, DEMO_PAIR, DEMO_TIMING, load_min_completion(key))
    env = LangSwitchEnv(camera_size=128)
    try:
        bare = run_episode(env, PolicyController(pol), spec)
        core = run_episode(env, CoReController(pol, load_bank(bank)), spec, method="core")
    finally:
        env.close()
    assert bare["valid"] and core["valid"]
    assert not bare["success"], "the bare policy should fail this switch episode"
    assert core["success"], f"CoRe should recover: {core.get('recoveries')}"
    assert core["n_recoveries"] >= 1 and core["false_triggers"] == 0
    first = core["recoveries"][0]
    assert first["trigger_step"] > spec.switch_tick and first["anchor_step"] <= first["trigger_step"]
    assert first["planning_s"] > 0 and first["physical_steps"] > 0
    # the score trace runs from the switch to the trigger, which ends a run of >= n_consec (3) queries
    assert first["trigger_reason"] in ("consec", "plateau") and len(first["score_trace"]) >= 3
    assert first["score_trace"][-1] == round(first["trigger_score"], 3) > first["trigger_threshold"] * 0.9
