"""Physical perturbations on LangSwitch (corevla.envs.langswitch.perturb): names, timing
and the Object Displace injection on the real simulator."""

import numpy as np
import pytest

from corevla.envs.langswitch import layout as L
from corevla.envs.langswitch import perturb as P
from corevla.envs.langswitch.pairs import draw_instructions

PHASES = {"pick": {"pre_contact": 48, "carry": 54}, "place": {"pre_contact": 44}}


def test_task_names_are_checked_against_the_families_and_their_skills():
    assert P.parse_task("pick+displace") == ("pick", "displace")
    with pytest.raises(P.PerturbationError, match="valid families: displace, drop"):
        P.parse_task("pick+collision")
    with pytest.raises(P.PerturbationError, match="does not apply to 'push'"):
        P.parse_task("push+displace")  # push reads its goal from the spawn position


def test_ticks_are_fractions_of_the_calibrated_phase():
    spec = P.make_perturb_spec(3, "pick+displace", "mid", PHASES)
    assert spec.tick == max(P.MIN_TICK, int(0.55 * 48)) == 26 and spec.skill == "pick"
    assert P.make_perturb_spec(3, "pick+drop", "shallow", PHASES).tick == int(0.30 * 54)
    assert spec.old == draw_instructions(3, "pick")[0]  # the No-Switch episode's instruction
    with pytest.raises(P.PerturbationError, match="no carry phase of place"):
        P.make_perturb_spec(3, "place+drop", "mid", PHASES)
    with pytest.raises(P.PerturbationError, match="unknown timing"):
        P.make_perturb_spec(3, "pick+drop", "late", PHASES)
    with pytest.raises(P.PerturbationError, match="corevla perturb phases --policy nobody"):
        P.load_phases("nobody")


@pytest.mark.sim
def test_displace_moves_only_the_target_by_twelve_centimetres(env):
    ins = draw_instructions(5, "pick")[0]
    env.reset(5, ins)
    before = env.scene_state()
    info = P.displace(env, ins, np.random.default_rng(0))
    after = env.scene_state()
    moved = after.objects[ins.color].position - before.objects[ins.color].position
    assert info["object"] == ins.color and np.isclose(np.linalg.norm(moved[:2]), P.DISPLACE_DIST, atol=1e-4)
    assert abs(after.objects[ins.color].position[2] - L.CUBE_HALF) < 1e-4
    for c, o in before.objects.items():
        if c != ins.color:
            assert np.allclose(after.objects[c].position, o.position, atol=1e-6)
        assert all(np.linalg.norm(after.objects[c].position[:2] - after.objects[ins.color].position[:2])
                   >= P.DISPLACE_CLEAR for c in before.objects if c != ins.color)
    assert np.allclose(after.qpos, before.qpos)  # the arm is not touched
    # the same generator draws the same displacement
    env.reset(5, ins)
    assert P.displace(env, ins, np.random.default_rng(0)) == info
