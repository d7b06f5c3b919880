"""Scripted experts and restoration primitives on the real simulator with mplib."""

import numpy as np
import pytest

pytestmark = pytest.mark.sim

from corevla.envs.langswitch import layout as L  # noqa: E402
from corevla.envs.langswitch.instructions import SKILLS, Instruction  # noqa: E402


@pytest.fixture(scope="module")
def planner(env):
    from corevla.envs.langswitch.planner import Planner

    return Planner(env)


def _solve(env, planner, ins, cap=600):
    from corevla.envs.langswitch.expert import ScriptedExpert

    ex = ScriptedExpert(env, ins, planner)
    for k in range(cap):
        if env.step(next(ex)):
            return k + 1
    return None


def test_expert_pick_and_switch_episode(env, planner):
    from corevla.bench.controllers import ExpertController
    from corevla.bench.episode import run_episode
    from corevla.envs.langswitch.pairs import make_spec

    env.reset(0)
    ins = Instruction("pick", env.layout.colors[0], slot="right")
    env.set_instruction(ins)
    assert _solve(env, planner, ins) is not None
    m_a = dict(pick=163, push=217, pull=214, place=177, stack=379)
    rec = run_episode(env, ExpertController(), make_spec(3, "pick-push", "mid", m_a))
    assert rec["valid"] and rec["success"] and rec["steps"] > rec["switch_tick"]


def test_pick_and_place_primitive_verifies_and_reports_failure(env, planner):
    from corevla.envs.langswitch.planner import run
    from corevla.envs.langswitch.primitives import Primitives

    env.reset(4)
    prims = Primitives(env, planner)
    color = env.layout.colors[1]
    p0 = env.scene_state().objects[color].position
    target = np.array([p0[0] - 0.05, p0[1] + 0.04 * np.sign(-p0[1] or 1), L.CUBE_HALF])
    res = run(env, prims.pick_and_place(color, target))
    assert res.ok and res.error_m <= 0.03
    assert np.linalg.norm(env.scene_state().objects[color].position - target) <= 0.03
    far = np.array([1.5, 0.0, L.CUBE_HALF])  # out of the xArm6's reach
    res = run(env, prims.pick_and_place(color, far))
    assert not res.ok and "unreachable" in res.reason  # a structured failure, cube not picked up
    assert prims.holding() is None
    res_move = run(env, prims.move_arm(env.task.agent.keyframes["rest"].qpos[:6], gripper=0.0))
    assert res_move.ok


def test_put_down_releases_a_held_cube_where_it_is(env, planner):
    from corevla.envs.langswitch.planner import run
    from corevla.config import CoReConfig
    from corevla.envs.langswitch.primitives import Primitives
    from corevla.probe import is_displaced

    env.reset(6)
    prims = Primitives(env, planner)
    color = env.layout.colors[2]
    assert run(env, prims.grasp(color)) is True and prims.holding() == color
    held_xy = env.scene_state().objects[color].position[:2]
    predicted = prims.put_down_pose()  # where the probes' hybrid seed puts it (Eq. 7)
    res = run(env, prims.put_down())
    assert res.ok and prims.holding() is None and prims.put_down_pose() is None
    landed = env.scene_state().objects[color]
    p = landed.position
    assert abs(p[2] - L.CUBE_HALF) < 0.005 and np.linalg.norm(p[:2] - held_xy) < 0.02
    assert predicted.name == color and not is_displaced(landed, predicted, CoReConfig())


def _approach_top(env, actions, g0):
    """Step a grasp or release until its gripper command leaves ``g0`` (the approach is
    over), and return the highest TCP z on the way; ``run`` finishes the generator."""
    top = float(env.tcp_pose().p[2])
    for a in actions:
        env.step(a)
        if abs(a[6] - g0) > 1e-6:
            return top
        top = max(top, float(env.tcp_pose().p[2]))
    raise AssertionError("the gripper command never changed")


def test_grasp_and_release_from_close_by_correct_in_place_without_retreating(env, planner):
    """A lowered TCP a few cm from a grasp or release point (where a policy hands over or a
    fork snippet starts) is brought over it at about its height, not lifted to transit
    height first (fork labels that retreat teach a policy to hover); from transit height
    the approach is the clean demonstrations' one, through SAFE_Z."""
    from corevla.envs.langswitch.planner import run
    from corevla.envs.langswitch.primitives import GRIPPER_CLOSED, GRIPPER_OPEN, SAFE_Z, Primitives

    env.reset(6)
    prims = Primitives(env, planner)
    color = env.layout.colors[2]
    p = env.scene_state().objects[color].position
    closing = prims.pl.current_closing()
    run(env, prims.transit(p[:2] + [0.03, 0.0], closing, GRIPPER_OPEN))
    run(env, prims.pl.move_to(prims.pl.down_pose(p + [0.03, 0.0, 0.05], closing), GRIPPER_OPEN))
    grasp = prims.grasp(color)
    assert _approach_top(env, grasp, GRIPPER_OPEN) < 0.09
    assert run(env, grasp) is True and prims.holding() == color

    target = np.array([p[0] - 0.06, p[1], L.CUBE_HALF])
    run(env, prims.pl.move_to(prims.pl.down_pose([target[0] + 0.03, target[1], 0.07], prims.pl.current_closing()), GRIPPER_CLOSED))
    release = prims.release_at(color, target)
    assert _approach_top(env, release, GRIPPER_CLOSED) < 0.09
    run(env, release)
    placed = env.scene_state().objects[color].position
    assert np.linalg.norm(placed[:2] - target[:2]) < 0.015 and prims.holding() is None

    # from a lowered TCP farther than NEAR_XY the approach still goes through SAFE_Z
    assert run(env, prims.grasp(color)) is True
    far = target + [0.0, 0.08, 0.0]
    run(env, prims.pl.move_to(prims.pl.down_pose([*target[:2], 0.07], prims.pl.current_closing()), GRIPPER_CLOSED))
    release = prims.release_at(color, far)
    assert _approach_top(env, release, GRIPPER_CLOSED) >= SAFE_Z - 0.01
    run(env, release)
    assert np.linalg.norm(env.scene_state().objects[color].position[:2] - far[:2]) < 0.015


@pytest.mark.slow
@pytest.mark.parametrize("skill", SKILLS)
def test_expert_solves_every_skill(env, planner, skill):
    from corevla.envs.langswitch.pairs import draw_instructions

    for seed in (10, 11, 12):
        env.reset(seed)
        ins = draw_instructions(seed, skill)[0]
        env.set_instruction(ins)
        assert _solve(env, planner, ins) is not None, (seed, ins.text)


def test_expert_builds_a_pyramid(env, planner):
    """Base b goes beside base a on a's face towards b (the shortest carry), then the top."""
    from corevla.envs.langswitch.pairs import draw_instructions

    env.reset(2)
    ins = draw_instructions(2, "stack")[0]
    env.set_instruction(ins)
    a, b = ins.base
    a0, b0 = (env.scene_state().objects[c].position[:2].copy() for c in (a, b))
    assert _solve(env, planner, ins) is not None
    a1, b1 = (env.scene_state().objects[c].position[:2] for c in (a, b))
    assert np.linalg.norm(a1 - a0) < 0.01
    side, towards = (b1 - a1) / np.linalg.norm(b1 - a1), (b0 - a0) / np.linalg.norm(b0 - a0)
    assert side @ towards > np.cos(np.radians(50))


def test_pyramid_spot_is_on_the_base_face_towards_the_mover(env, planner):
    """_beside: of the anchor's four faces, the one whose normal is closest to the
    anchor-to-mover direction (unless that spot is off the table area or crowded)."""
    from corevla.envs.langswitch.expert import BASE_GAP, ScriptedExpert
    from corevla.envs.langswitch.pairs import draw_instructions

    hits = 0
    for seed in range(10):
        env.reset(seed)
        ins = draw_instructions(seed, "stack")[0]
        env.set_instruction(ins)
        a, b = ins.base
        spot, axis = ScriptedExpert(env, ins, planner)._beside(a, b)
        pa, pb = (env.scene_state().objects[c].position[:2] for c in (a, b))
        assert np.linalg.norm(spot[:2] - pa) == pytest.approx(2 * L.CUBE_HALF + BASE_GAP, abs=1e-6)
        towards = (pb - pa) / np.linalg.norm(pb - pa)
        hits += axis @ towards >= np.cos(np.pi / 4) - 1e-6
    assert hits >= 9


def test_robot_face_rule_puts_the_second_base_on_the_anchors_robot_side(env, planner):
    """pyramid_face="robot": the spot is on the anchor's face whose normal is nearest world -x
    (unique for yaws in +-45 degrees) in (nearly) every scene, whatever the mover's side; a
    recorded episode ends with base b on a's robot side and the pyramid built."""
    from corevla.envs.langswitch.demos import record_episode
    from corevla.envs.langswitch.expert import ScriptedExpert, pyramid_face_hint
    from corevla.envs.langswitch.pairs import draw_instructions

    hint = pyramid_face_hint("robot")
    assert pyramid_face_hint("towards") is None
    with pytest.raises(ValueError, match="valid: towards, robot"):
        pyramid_face_hint("left")
    hits, away = 0, 0
    for seed in range(10):
        ins = draw_instructions(seed, "stack")[0]
        env.reset(seed, ins)
        a, b = ins.base
        _, axis = ScriptedExpert(env, ins, planner, face_hint=hint)._beside(a, b, hint)
        _, towards = ScriptedExpert(env, ins, planner)._beside(a, b)
        hits += axis[0] <= -np.cos(np.pi / 4) + 1e-6
        away += towards[0] > 0  # scenes where the default rule picks another side
    assert hits >= 9 and away >= 2
    frames, text, reason, _ = record_episode(env, planner, "stack", 2, pyramid_face="robot")
    assert frames is not None, reason
    objs = env.scene_state().objects
    a, b = draw_instructions(2, "stack")[0].base
    side = objs[b].position[:2] - objs[a].position[:2]
    assert side[0] < -0.7 * np.linalg.norm(side)


def test_pyramid_expert_continues_with_a_base_cube_in_hand(env, planner):
    """Taking over with base a in hand (bases apart), the expert puts a beside b: b stays
    where it is (from a clean start b moves beside a), and the pyramid is built."""
    from corevla.envs.langswitch.pairs import draw_instructions
    from corevla.envs.langswitch.planner import run
    from corevla.envs.langswitch.primitives import Primitives

    env.reset(2)
    ins = draw_instructions(2, "stack")[0]
    env.set_instruction(ins)
    a, b = ins.base
    prims = Primitives(env, planner)
    assert run(env, prims.grasp(a)) is True and prims.holding() == a
    b0 = env.scene_state().objects[b].position.copy()
    a0 = env.scene_state().objects[a].position.copy()
    assert np.linalg.norm(a0[:2] - b0[:2]) > 0.1  # the bases are apart
    assert _solve(env, planner, ins) is not None
    objs = env.scene_state().objects
    assert np.linalg.norm(objs[b].position[:2] - b0[:2]) < 0.01
    assert np.linalg.norm(objs[a].position[:2] - b0[:2]) < 2 * L.CUBE_HALF + 0.015
