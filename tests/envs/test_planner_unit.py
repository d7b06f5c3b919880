"""Planner path-length guard on a stand-in mplib planner (the real planner runs in the
expert and primitive simulator tests)."""

import numpy as np
import pytest
import sapien

from corevla.envs.langswitch import planner as P


class _Env:
    episode_seed, resets = 0, 1

    def qpos(self):
        return np.zeros(8)

    def tcp_pose(self):
        return sapien.Pose([0.3, 0.0, 0.2])


class _MP:
    """Screw paths of ``screw`` steps (an int, or one length per call), RRT paths of ``rrt``."""

    def plan_screw(self, target, q, time_step):
        n = self.screw if isinstance(self.screw, int) else self.screw[len(self.calls)]
        self.calls.append("screw")
        return {"status": "Success", "position": np.zeros((n, 6))}

    joint_limits = [[-2 * np.pi, 2 * np.pi], [-2.06, 2.09], [-3.8, 0.19], [-2 * np.pi, 2 * np.pi], [-1.69, 3.14], [-2 * np.pi, 2 * np.pi], [0, 0.8], [0, 0.8]]
    ik_solutions = [np.zeros(8)]
    closed_pads_collide = False  # the finger pads touch when the gripper joints exceed 0.8

    def __init__(self, screw, rrt: int):
        self.screw, self.rrt, self.calls = screw, rrt, []
        mp = self

        class Robot:
            def set_qpos(self, q, full):
                mp.q_checked = np.asarray(q, dtype=np.float64)

        class World:
            def collide_full(self):
                pad = type("C", (), {"link_name1": "left_inner_finger_pad", "link_name2": "right_inner_finger_pad"})
                return [pad] if mp.closed_pads_collide and np.max(np.abs(mp.q_checked[6:])) > 0.8 else []

        self.robot, self.planning_world = Robot(), World()

    def transform_goal_to_wrt_base(self, target):
        return target

    def IK(self, goal, q, n_init_qpos=20):
        self.ik_start = np.asarray(q, dtype=np.float64)
        return "Success", [s.copy() for s in self.ik_solutions]

    def plan_qpos_to_qpos(self, goal, q, time_step, planning_time):
        self.calls.append("rrt" if len(goal[0]) == 8 else "rrt-q")  # from plan_pose (IK goals) / plan_qpos
        self.goals = getattr(self, "goals", []) + [np.asarray(goal[0], dtype=np.float64)]
        return {"status": "Success", "position": np.ones((self.rrt, 6))}


def _planner(mp):
    pl = object.__new__(P.Planner)
    pl.env, pl.mp, pl.dt = _Env(), mp, 0.05
    pl._episode, pl._calls = None, 0
    return pl


def test_a_path_longer_than_the_limit_is_refused_and_the_next_method_tried():
    pose = sapien.Pose([0.4, 0.1, 0.1])
    mp = _MP(screw=20, rrt=30)
    assert len(_planner(mp).plan_pose(pose)) == 20 and mp.calls == ["screw"]
    mp = _MP(screw=P.MAX_PATH_STEPS + 1, rrt=30)  # both screw options too long: RRT
    path = _planner(mp).plan_pose(pose)
    assert mp.calls == ["screw", "screw", "rrt"] and len(path) == 30  # the turn screw is too long too
    half = P.MAX_PATH_STEPS // 2
    mp = _MP(screw=[P.MAX_PATH_STEPS + 1, half, half], rrt=30)  # turn, then translate: fits
    assert len(_planner(mp).plan_pose(pose)) == 2 * half and mp.calls == ["screw"] * 3
    mp = _MP(screw=[P.MAX_PATH_STEPS + 1, half + 1, half], rrt=30)  # each half fits, together they do not
    assert len(_planner(mp).plan_pose(pose)) == 30 and mp.calls == ["screw"] * 3 + ["rrt"]
    with pytest.raises(P.PlanningError, match="more than MAX_PATH_STEPS"):
        _planner(_MP(screw=P.MAX_PATH_STEPS + 1, rrt=P.MAX_PATH_STEPS + 1)).plan_pose(pose)
    with pytest.raises(P.PlanningError, match="joint-space path .* more than MAX_PATH_STEPS"):
        _planner(_MP(screw=1, rrt=P.MAX_PATH_STEPS + 1)).plan_qpos(np.zeros(6))
    assert len(_planner(_MP(screw=1, rrt=P.MAX_PATH_STEPS)).plan_qpos(np.zeros(6))) == P.MAX_PATH_STEPS


def test_nearest_turn_moves_only_the_full_turn_joints_and_stays_in_range():
    lim = np.array(_MP.joint_limits[:6])
    ref = np.array([0.64, 0.1, -1.0, 0.0, 0.5, 0.7])
    q = np.array([0.64 - 2 * np.pi, 0.1, -1.0, -2 * np.pi + 0.1, 0.5, 0.7 + 2 * np.pi])
    out = P.nearest_turn(q, ref, lim)
    assert np.allclose(out, [0.64, 0.1, -1.0, 0.1, 0.5, 0.7])
    # joint 2 spans less than a turn: never moved, even far from the reference
    assert P.nearest_turn(np.array([0, -3.0, 0, 0, 0, 0]), np.zeros(6), lim)[1] == -3.0
    # the nearest equivalent would leave the range: one turn less
    near_edge = P.nearest_turn(np.array([-6.0, 0, 0, 0, 0, 0]), np.array([6.2, 0, 0, 0, 0, 0]), lim)
    assert -2 * np.pi <= near_edge[0] <= 2 * np.pi and np.isclose(near_edge[0], -6.0 + 2 * np.pi)


def test_rrt_fallback_plans_to_the_nearest_equivalent_ik_solution_first():
    """The restoration that flung a cube: RRT connected to an IK solution a whole turn away
    on joint 1 (0.64 -> -5.63 rad). Solutions are unwrapped to the current turn and the
    nearest is planned to first."""
    mp = _MP(screw=P.MAX_PATH_STEPS + 1, rrt=30)  # no straight path: RRT fallback
    far = np.zeros(8)
    far[0], far[3] = 0.64 - 2 * np.pi, 1.5  # joint 1 a turn away (same pose), joint 4 really differs
    near = np.zeros(8)
    near[0] = 0.64 - 2 * np.pi  # the same configuration as the current one, one turn down
    mp.ik_solutions = [far, near]
    pl = _planner(mp)
    pl.env = type("E", (_Env,), {"qpos": lambda self: np.r_[0.64, np.zeros(7)]})()
    pl.plan_pose(sapien.Pose([0.4, 0.1, 0.1]))
    assert mp.calls[-1] == "rrt" and len(mp.goals) == 1
    assert np.isclose(mp.goals[0][0], 0.64) and np.isclose(mp.goals[0][3], 0.0)  # near, unwrapped
    goals = P.ik_goals_nearest_first([far, near, near + 1e-5], np.r_[0.64, np.zeros(7)], np.array(_MP.joint_limits[:6]))
    assert len(goals) == 2 and np.isclose(goals[1][0], 0.64) and np.isclose(goals[1][3], 1.5)


def test_plans_start_from_a_gripper_opened_just_enough_to_part_touching_finger_pads():
    """place-pull deep, seed 2005 (session 43): the gripper closed on nothing, its pads
    touching, and mplib refused every IK solution ("no IK solution") and plan ("Invalid
    start") from there."""
    mp = _MP(screw=P.MAX_PATH_STEPS + 1, rrt=30)
    mp.closed_pads_collide = True
    pl = _planner(mp)
    closed = np.r_[0.3, 0.2, -1.0, 0.0, 0.5, 0.0, 0.805, 0.805]
    pl.env = type("E", (_Env,), {"qpos": lambda self: closed.copy()})()
    start = pl._current()
    assert np.array_equal(start[:6], closed[:6])  # the arm as measured
    assert 0.7 < np.max(start[6:]) <= 0.8  # opened by 5 % steps, no more than needed
    pl.plan_pose(sapien.Pose([0.4, 0.1, 0.1]))
    assert np.array_equal(mp.ik_start, start)
    mp.closed_pads_collide = False
    assert np.array_equal(pl._current(), closed)  # no contact: unchanged


def test_planning_rngs_are_seeded_per_call_from_the_episode_not_from_earlier_episodes(monkeypatch):
    seeds = []
    monkeypatch.setattr(P, "seed_planning_rngs", seeds.append)
    pl = _planner(_MP(screw=P.MAX_PATH_STEPS + 1, rrt=30))  # every plan_pose falls back to IK + RRT

    def episode(seed):
        pl.env.episode_seed, pl.env.resets = seed, pl.env.resets + 1
        del seeds[:]
        pl.plan_pose(sapien.Pose([0.4, 0.1, 0.1]))  # one IK, one RRT
        pl.plan_qpos(np.zeros(6))  # one RRT
        pl.reachable(sapien.Pose([0.4, 0.1, 0.1]))  # one IK
        return list(seeds)

    first = episode(5)
    assert len(first) == 4 and len(set(first)) == 4  # one seed per randomised call, all distinct
    other = episode(6)
    assert set(other).isdisjoint(first)
    assert episode(5) == first  # the same episode again, after another one: the same seeds
