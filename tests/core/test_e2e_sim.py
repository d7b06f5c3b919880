"""End to end on the real simulator with the bundled policy and its bank (issue 7).

The demo episode (``corevla.bench.demo``): the bare frozen policy fails after the
instruction switch; wrapped by CoRe, the same policy with the same seeds recovers.
"""

import pytest

from corevla.policy.minivla.weights import BUNDLED_BANK, BUNDLED_WEIGHTS

pytestmark = [
    pytest.mark.sim,
    pytest.mark.skipif(not (BUNDLED_WEIGHTS.is_file() and BUNDLED_BANK.is_file()),
                       reason="not a pass: the bundled minivla weights and bank are not shipped yet (issue 3)"),
]


def test_bare_fails_and_core_recovers_on_the_demo_episode():
    from corevla.bench.controllers import PolicyController
    from corevla.bench.demo import DEMO_PAIR, DEMO_SEED, DEMO_TIMING
    from corevla.bench.episode import run_episode
    from corevla.core import CoReController
    from corevla.detect import load_bank
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.registry import load_policy

    pol = load_policy("minivla")
    spec = make_spec(DEMO_SEED, DEMO_PAIR, DEMO_TIMING, load_min_completion("minivla"))
    env = LangSwitchEnv(camera_size=128)
    try:
        bare = run_episode(env, PolicyController(pol), spec)
        core = run_episode(env, CoReController(pol, load_bank(BUNDLED_BANK)), spec, method="core")
    finally:
        env.close()
    assert bare["valid"] and core["valid"]
    assert not bare["success"], "the bare policy should fail this switch episode"
    assert core["success"], f"CoRe should recover: {core.get('recoveries')}"
    assert core["n_recoveries"] >= 1 and core["false_triggers"] == 0
    first = core["recoveries"][0]
    assert first["trigger_step"] > spec.switch_tick and first["anchor_step"] <= first["trigger_step"]
    assert first["planning_s"] > 0 and first["physical_steps"] > 0
