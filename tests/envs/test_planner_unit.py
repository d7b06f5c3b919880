"""Planner path-length guard on a stand-in mplib planner (the real planner runs in the
expert and primitive simulator tests)."""

import numpy as np
import pytest
import sapien

from corevla.envs.langswitch import planner as P


class _Env:
    def qpos(self):
        return np.zeros(8)

    def tcp_pose(self):
        return sapien.Pose([0.3, 0.0, 0.2])


class _MP:
    """Screw paths of ``screw`` steps (an int, or one length per call), RRT paths of ``rrt``."""

    def __init__(self, screw, rrt: int):
        self.screw, self.rrt, self.calls = screw, rrt, []

    def plan_screw(self, target, q, time_step):
        n = self.screw if isinstance(self.screw, int) else self.screw[len(self.calls)]
        self.calls.append("screw")
        return {"status": "Success", "position": np.zeros((n, 6))}

    def plan_qpos_to_pose(self, target, q, time_step, planning_time, wrt_world):
        self.calls.append("rrt")
        return {"status": "Success", "position": np.ones((self.rrt, 6))}

    def plan_qpos_to_qpos(self, goal, q, time_step, planning_time):
        self.calls.append("rrt-q")
        return {"status": "Success", "position": np.ones((self.rrt, 6))}


def _planner(mp):
    pl = object.__new__(P.Planner)
    pl.env, pl.mp, pl.dt = _Env(), mp, 0.05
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
