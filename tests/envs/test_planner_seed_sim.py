"""Seeded planning with the real mplib: IK restarts and RRTConnect samples repeat exactly
after the same seed, whatever was planned in between (mplib 0.1.1 exposes no seed itself)."""

import numpy as np
import pytest

from corevla.envs.langswitch.planner import Planner, seed_planning_rngs

pytestmark = pytest.mark.sim


def _ik(mp, env, q, dy):
    tcp = env.tcp_pose()
    goal = np.concatenate([tcp.p + np.array([0.05, dy, -0.08]), tcp.q])
    status, sols = mp.IK(mp.transform_goal_to_wrt_base(goal), q.copy())
    assert status == "Success", status
    return [s.copy() for s in sols]


def test_seeded_ik_and_rrt_repeat_exactly_with_other_plans_in_between(env):
    env.reset(seed=3)
    pl = Planner(env)
    mp, q = pl.mp, pl._current()
    idx = mp.move_group_joint_indices

    def raw_rrt(goal):  # unsimplified, so every random sample shows in the path
        status, path = mp.planner.plan(q[idx], [goal[idx]], time=1.0, no_simplification=True)
        assert status == "Exact solution", status
        return path

    seed_planning_rngs(11)
    ik_a = _ik(mp, env, q, 0.15)
    rrt_a = raw_rrt(ik_a[0])
    raw_rrt(ik_a[-1]), _ik(mp, env, q, -0.1)  # unseeded planning advances both generators
    seed_planning_rngs(11)
    ik_b = _ik(mp, env, q, 0.15)
    rrt_b = raw_rrt(ik_a[0])
    assert len(ik_a) == len(ik_b) and all(np.array_equal(a, b) for a, b in zip(ik_a, ik_b))
    assert rrt_a.shape == rrt_b.shape and np.array_equal(rrt_a, rrt_b)


def test_planner_calls_are_seeded_by_the_episode_not_by_earlier_episodes(env):
    pl = Planner(env)
    idx = pl.mp.move_group_joint_indices

    def episode(seed):  # what one episode's first two randomised planner calls draw
        env.reset(seed=seed)
        q = pl._current()
        pl._seed()
        sols = _ik(pl.mp, env, q, 0.15)
        pl._seed()
        status, path = pl.mp.planner.plan(q[idx], [sols[0][idx]], time=1.0, no_simplification=True)
        assert status == "Exact solution", status
        return sols, path

    (ik_a, rrt_a), _, (ik_b, rrt_b) = episode(3), episode(4), episode(3)
    assert len(ik_a) == len(ik_b) and all(np.array_equal(a, b) for a, b in zip(ik_a, ik_b))
    assert rrt_a.shape == rrt_b.shape and np.array_equal(rrt_a, rrt_b)
