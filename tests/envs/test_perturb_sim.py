"""Physical perturbations on LangSwitch (corevla.envs.langswitch.perturb): names, timing
and the Object Displace injection on the real simulator."""

import numpy as np
import pytest

from corevla.envs.langswitch import layout as L
from corevla.envs.langswitch import perturb as P
from corevla.envs.langswitch.pairs import draw_instructions

PHASES = {"pick": {"pre_contact": 48, "carry": 54, "completion": 126}, "place": {"pre_contact": 44}}


def test_task_names_are_checked_against_the_families_and_their_skills():
    assert P.parse_task("pick+displace") == ("pick", "displace")
    assert P.parse_task("push+collision") == ("push", "collision")  # a knock applies to every skill
    with pytest.raises(P.PerturbationError, match="valid families: displace, drop, collision, rearrange"):
        P.parse_task("pick+tip")
    for family in ("displace", "rearrange"):
        with pytest.raises(P.PerturbationError, match="does not apply to 'push'"):
            P.parse_task(f"push+{family}")  # push reads its goal from the spawn position


def test_ticks_are_fractions_of_the_calibrated_phase():
    spec = P.make_perturb_spec(3, "pick+displace", "mid", PHASES)
    assert spec.tick == max(P.MIN_TICK, int(0.55 * 48)) == 26 and spec.skill == "pick"
    assert P.make_perturb_spec(3, "pick+drop", "shallow", PHASES).tick == int(0.30 * 54)
    assert P.make_perturb_spec(3, "pick+collision", "deep", PHASES).tick == int(0.75 * 126)  # of M_A
    assert P.make_perturb_spec(3, "pick+rearrange", "mid", PHASES).tick == spec.tick  # displace's phase
    with pytest.raises(P.PerturbationError, match="no completion phase of place.*corevla mincomp"):
        P.make_perturb_spec(3, "place+collision", "mid", PHASES)
    assert spec.old == draw_instructions(3, "pick")[0]  # the No-Switch episode's instruction
    with pytest.raises(P.PerturbationError, match="no carry phase of place"):
        P.make_perturb_spec(3, "place+drop", "mid", PHASES)
    with pytest.raises(P.PerturbationError, match="unknown timing"):
        P.make_perturb_spec(3, "pick+drop", "late", PHASES)
    with pytest.raises(P.PerturbationError, match="corevla perturb phases --policy nobody"):
        P.load_phases("nobody")


def _inject(env, inject, gen_seed: int):
    """Apply ``inject(env, ins, rng)`` at the start of pick episode 5: the instruction,
    the scene before and after, and what was done. A second draw from a fresh reset with
    the same generator seed must do exactly the same."""
    ins = draw_instructions(5, "pick")[0]
    env.reset(5, ins)
    before = env.scene_state()
    info = inject(env, ins, np.random.default_rng(gen_seed))
    after = env.scene_state()
    env.reset(5, ins)
    assert inject(env, ins, np.random.default_rng(gen_seed)) == info  # the same generator, the same draw
    return ins, before, info, after


@pytest.mark.sim
def test_displace_moves_only_the_target_by_twelve_centimetres(env):
    ins, before, info, after = _inject(env, P.displace, 0)
    moved = after.objects[ins.color].position - before.objects[ins.color].position
    assert info["object"] == ins.color and np.isclose(np.linalg.norm(moved[:2]), P.DISPLACE_DIST, atol=1e-4)
    assert abs(after.objects[ins.color].position[2] - L.CUBE_HALF) < 1e-4
    for c, o in before.objects.items():
        if c != ins.color:
            assert np.allclose(after.objects[c].position, o.position, atol=1e-6)
        assert all(np.linalg.norm(after.objects[c].position[:2] - after.objects[ins.color].position[:2])
                   >= P.DISPLACE_CLEAR for c in before.objects if c != ins.color)
    assert np.allclose(after.qpos, before.qpos)  # the arm is not touched


def test_the_phases_carry_the_policys_minimum_completion_time():
    from corevla.envs.langswitch.pairs import load_min_completion

    policy = "checkpoints/minivla_s33_robotface250"
    phases = P.load_phases(policy)
    assert {s: v["completion"] for s, v in phases.items()} == load_min_completion(policy)
    assert phases["pick"]["pre_contact"] == 48  # the measured phases are kept


@pytest.mark.sim
def test_collision_twists_obey_the_real_protocols_acceptance_rules(env):
    """Every drawn twist: magnitudes in [0.12, 0.32] rad times the joint weights and the
    redraw shrink, the knocked TCP (pinocchio FK) 10 cm above the table and inside the
    workspace less its margin, joints clear of their limits; one generator, one twist."""
    env.reset(7, draw_instructions(7, "pick")[0])
    q = env.qpos()[:6]
    fk = P.arm_fk()
    assert np.allclose(fk.tcp_pose(np.concatenate([q, [0.0]]))[:3, 3], env.tcp_pose().p, atol=2e-3)
    limits = np.array([np.asarray(j.get_limits()).reshape(-1)[:2] for j in env.robot.get_active_joints()[:6]])
    w = np.asarray(P.COLLISION_WEIGHTS)
    for seed in range(12):
        info = P.collide(env, np.random.default_rng(seed))
        dq = np.asarray(info["twist"])
        shrink = P.COLLISION_SHRINK ** (info["attempts"] - 1)
        mag = np.abs(dq) / (w * shrink)
        assert np.all(mag >= P.COLLISION_RANGE[0] - 1e-4) and np.all(mag <= P.COLLISION_RANGE[1] + 1e-4)
        p = fk.tcp_pose(np.concatenate([q + dq, [0.0]]))[:3, 3]
        assert np.allclose(p, info["tcp_to"], atol=1e-4) and p[2] >= P.COLLISION_MIN_Z
        for (lo, hi), v in zip(P.WORKSPACE, p):
            assert lo + P.WORKSPACE_MARGIN <= v <= hi - P.WORKSPACE_MARGIN
        assert np.all(q + dq > limits[:, 0] + P.JOINT_LIMIT_MARGIN) and np.all(q + dq < limits[:, 1] - P.JOINT_LIMIT_MARGIN)
        assert info["held"] == [] and np.allclose(info["q_from"], q, atol=1e-5)
    assert P.collide(env, np.random.default_rng(3)) == P.collide(env, np.random.default_rng(3))
    assert np.allclose(env.qpos()[:6], q)  # drawing does not move the arm; the runner drives it


def test_no_admissible_twist_is_reported_not_forced():
    """Beside the real-FK test above: a TCP that FK always puts on the table admits no twist."""
    limits = np.tile([-6.0, 6.0], (6, 1))
    assert P.collision_twist(np.zeros(6), limits, lambda q: np.zeros(3), np.random.default_rng(0)) is None
    ok = P.collision_twist(np.zeros(6), limits, lambda q: np.array([0.0, 0.0, 0.3]), np.random.default_rng(0))
    assert ok["attempts"] == 1 and len(ok["twist"]) == 6


@pytest.mark.sim
def test_rearrange_moves_every_cube_by_twelve_centimetres(env):
    ins, before, info, after = _inject(env, P.rearrange, 1)
    assert info["object"] == ins.color and info["n_moved"] == len(before.objects) == 4
    assert [m["object"] for m in info["moved"]][0] == ins.color  # the target first
    for c, o in before.objects.items():
        moved = after.objects[c].position - o.position
        assert np.isclose(np.linalg.norm(moved[:2]), P.DISPLACE_DIST, atol=1e-4), c
    xy = [o.position[:2] for o in after.objects.values()]
    assert all(np.linalg.norm(a - b) >= P.DISPLACE_CLEAR - 1e-6 for i, a in enumerate(xy) for b in xy[i + 1:])
    assert np.allclose(after.qpos, before.qpos)
