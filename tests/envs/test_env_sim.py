"""Real ManiSkill3 LangSwitch tests (CPU physics + lavapipe rendering)."""

import numpy as np
import pytest

pytestmark = pytest.mark.sim

from corevla.envs.langswitch import layout as L  # noqa: E402
from corevla.envs.langswitch.instructions import SKILLS, Instruction  # noqa: E402
from corevla.envs.langswitch.pairs import PAIRS, draw_instructions  # noqa: E402
from corevla.types import ObjectPose, SceneState  # noqa: E402


def test_success_predicates_false_at_reset(env):
    for seed in range(20):
        view = env.reset(seed)
        instructions = [draw_instructions(seed, s)[0] for s in SKILLS]
        for p in PAIRS:
            instructions += list(draw_instructions(seed, p.name))
        for ins in instructions:
            assert not env.success(ins), (seed, ins.text)
        assert np.allclose(view.cube_pos[:, 2], L.CUBE_HALF, atol=1e-3)


def test_switch_changes_which_predicate_counts(env):
    env.reset(0)
    color = env.layout.colors[0]
    pick = Instruction("pick", color, slot="left")
    push = Instruction("push", color)
    env.set_instruction(pick)
    assert not env.success_now
    state = env.scene_state()
    marker = env.view().markers["left"]
    objs = dict(state.objects)
    objs[color] = ObjectPose(color, np.array([marker[0], marker[1], L.CUBE_HALF]), np.array([1.0, 0, 0, 0]))
    env.set_scene_state(SceneState(state.qpos, objs))
    assert env.success_now  # the cube is on the left target
    assert env.step(np.concatenate([state.qpos[:6], [0.0]]))  # and stays there for a step
    env.set_instruction(push)
    assert not env.success_now  # the same scene does not satisfy the new instruction
    assert not env.step(np.concatenate([state.qpos[:6], [0.0]]))


def test_scene_state_writes_read_back_exactly(env):
    env.reset(1)
    s = env.scene_state()
    q = s.qpos.copy()
    q[:6] += 0.1
    objs = {c: ObjectPose(c, o.position + [0.01, 0, 0], o.quaternion) for c, o in s.objects.items()}
    env.set_scene_state(SceneState(q, objs))
    back = env.scene_state()
    assert np.allclose(back.qpos, q, atol=1e-6)
    for c in objs:
        assert np.allclose(back.objects[c].position, objs[c].position, atol=1e-6)


def test_same_seed_and_actions_give_identical_observations(env):
    rng = np.random.default_rng(0)
    actions = None
    runs = []
    for _ in range(2):
        env.reset(5)
        q0 = env.qpos()[:6]
        if actions is None:
            actions = [np.concatenate([q0 + rng.normal(0, 0.05, 6), [0.4]]) for _ in range(16)]
        for a in actions:
            env.step(a)
        obs = env.observe(with_frames=True)
        runs.append((obs, env.scene_state()))
    (o1, s1), (o2, s2) = runs
    for k in o1.images:
        assert np.array_equal(o1.images[k], o2.images[k])
        assert np.array_equal(o1.frames[k].depth, o2.frames[k].depth)
    assert np.array_equal(o1.state, o2.state)
    assert np.array_equal(s1.qpos, s2.qpos)


def test_camera_calibration_projects_cubes_onto_their_segmentation(env):
    env.reset(2)
    obs = env.observe(with_frames=True)
    f = obs.frames["base"]
    assert f.rgb.shape == (64, 64, 3) and f.depth.shape == (64, 64)
    world2cam = np.linalg.inv(f.cam2world)
    for color in env.layout.colors:
        p = env.scene_state().objects[color].position
        pc = world2cam @ np.array([*p, 1.0])
        assert pc[2] > 0  # in front of the camera (OpenCV: z forward)
        u, v, w = f.intrinsic @ pc[:3]
        u, v = int(round(u / w)), int(round(v / w))
        assert 0 <= u < 64 and 0 <= v < 64
        assert f.segmentation[v, u] == obs.seg_ids[color], color
        assert abs(f.depth[v, u] - pc[2]) < 0.03  # depth is metres along the optical axis
    assert set(obs.images) == {"base", "wrist"} and obs.state.shape == (7,)


def test_bad_action_is_rejected_with_a_clear_error(env):
    env.reset(0)
    with pytest.raises(ValueError, match="7 finite numbers"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="7 finite numbers"):
        env.step(np.full(7, np.nan))


def test_a_seed_plays_the_same_after_another_episode(env):
    """The scripted expert's drive at seed 11 ends in the same state whether the env played
    seed 5 first or is fresh (a pose-only reset kept the solver's state: 0.43 apart)."""
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.expert import ScriptedExpert
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.envs.langswitch.planner import Planner

    m_a = load_min_completion("expert")

    def drive(e, seed, task, timing):
        spec = make_spec(seed, task, timing, m_a)
        e.reset(seed, spec.old)
        ex = ScriptedExpert(e, spec.old, Planner(e))
        for _ in range(spec.switch_tick):
            e.step(next(ex))
        return np.r_[e.qpos(), np.concatenate([o.position for o in e.scene_state().objects.values()])]

    drive(env, 5, "stack-pick", "shallow")
    after = drive(env, 11, "place-place", "mid")
    fresh_env = LangSwitchEnv(camera_size=64)
    try:
        fresh = drive(fresh_env, 11, "place-place", "mid")
    finally:
        fresh_env.close()
    assert np.array_equal(after, fresh)
