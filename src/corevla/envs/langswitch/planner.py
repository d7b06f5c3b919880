"""Motion planning for the xArm6 with ManiSkill's mplib planner.

Motions are Python generators of 7-D ``pd_joint_pos`` actions (6 joint targets +
gripper command) so that a caller can interleave them with its own bookkeeping (switch
an instruction, count steps, record). Plans always start from the arm's *current*
configuration, so every primitive can start from any reachable state.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from collections.abc import Generator, Iterator
from pathlib import Path

import numpy as np
import sapien

from corevla.envs.langswitch.env import ARM_DOF, LangSwitchEnv

Actions = Generator[np.ndarray, None, object]

DOWN = np.array([0.0, 0.0, -1.0])
# A planned path longer than this many control steps (50 s at 20 Hz) is refused as a
# planner pathology (seen: a 9,878-step transit path after a random policy scattered the
# cubes); the recorded recoveries of trained policies take at most ~800 steps in all.
MAX_PATH_STEPS = 1000


# IK solutions tried one at a time by the RRT fallback (nearest first); each try plans for at
# most 1 s.
MAX_RRT_GOALS = 3


def nearest_turn(q: np.ndarray, reference: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """``q`` with each arm joint whose range spans more than a full turn moved by whole turns
    (2 pi) to the equivalent angle nearest ``reference`` that stays within ``limits`` [n, 2]."""
    q = np.asarray(q, dtype=np.float64).copy()
    for i, (lo, hi) in enumerate(limits):
        if hi - lo <= 2 * np.pi:
            continue
        k = np.round((reference[i] - q[i]) / (2 * np.pi))
        for turn in (k, k - np.sign(k)):  # nearest first; one turn less if that leaves the range
            if lo <= q[i] + 2 * np.pi * turn <= hi:
                q[i] += 2 * np.pi * turn
                break
    return q


def ik_goals_nearest_first(solutions: list[np.ndarray], current: np.ndarray, limits: np.ndarray) -> list[np.ndarray]:
    """IK solutions (full qpos) with their arm joints moved to the turn nearest ``current``
    (:func:`nearest_turn`), duplicates dropped, ordered by the largest arm-joint change."""
    n = len(limits)
    goals: list[np.ndarray] = []
    for s in solutions:
        g = np.asarray(s, dtype=np.float64).copy()
        g[:n] = nearest_turn(g[:n], current[:n], limits)
        if all(np.max(np.abs(g[:n] - o[:n])) > 1e-3 for o in goals):
            goals.append(g)
    return sorted(goals, key=lambda g: float(np.max(np.abs(g[:n] - current[:n]))))


class PlanningError(RuntimeError):
    """No collision-free path or no IK solution to the requested pose."""


# ``ompl::RNG::setSeed(std::uint_fast32_t)``: reseeds the generator OMPL draws every new RNG's
# seed from, so each plan's fresh state sampler starts from a known state.
_OMPL_SET_SEED = "_ZN4ompl3RNG7setSeedEm"


@functools.cache
def _native_seeders() -> tuple:
    """libc's ``srand`` (pinocchio's random IK restarts draw from ``std::rand``) and OMPL's
    ``RNG::setSeed`` (RRTConnect's samples), from the libraries mplib loaded."""
    import mplib

    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libs = sorted((Path(mplib.__file__).parent.parent / "mplib.libs").glob("libompl-*.so*"))
    try:
        set_seed = getattr(ctypes.CDLL(str(libs[0])), _OMPL_SET_SEED)
    except (IndexError, OSError, AttributeError) as e:
        raise RuntimeError(
            f"cannot seed OMPL: no {_OMPL_SET_SEED} in mplib's bundled libompl ({libs or 'not found'}: {e}); "
            "the planner is written for mplib 0.1.1 (pinned in pyproject.toml), reinstall it with `make setup`"
        ) from e
    set_seed.argtypes, set_seed.restype = [ctypes.c_ulong], None
    libc.srand.argtypes, libc.srand.restype = [ctypes.c_uint], None
    return libc.srand, set_seed


def seed_planning_rngs(seed: int) -> None:
    """Seed the native random number generators mplib's planning draws from: the random
    restarts of its IK (``std::rand``) and OMPL's RRTConnect. mplib 0.1.1 exposes neither,
    so without this a plan depends on what the process planned before and on the clock."""
    srand, ompl_set_seed = _native_seeders()
    s = int(seed) % (2**31 - 1) + 1  # OMPL ignores a seed of 0
    srand(s)
    ompl_set_seed(s)


class Planner:
    """Thin wrapper of ManiSkill's xArm6 mplib solver that plans without stepping."""

    def __init__(self, env: LangSwitchEnv, joint_vel_limits: float = 1.5, joint_acc_limits: float = 1.5):
        from mani_skill.examples.motionplanning.xarm6.motionplanner import (
            XArm6RobotiqMotionPlanningSolver,
        )

        self.env = env
        self.solver = XArm6RobotiqMotionPlanningSolver(
            env.gym,
            debug=False,
            vis=False,
            base_pose=env.task.agent.robot.pose,
            visualize_target_grasp_pose=False,
            print_env_info=False,
            joint_vel_limits=joint_vel_limits,
            joint_acc_limits=joint_acc_limits,
        )
        self.mp = self.solver.planner
        self.dt = env.task.control_timestep
        self._episode: tuple | None = None  # (episode seed, reset count) the call index counts in
        self._calls = 0

    def _seed(self) -> None:
        """Seed IK and RRT (:func:`seed_planning_rngs`) from the environment's episode seed and
        the index of this randomised call within the episode, so that a plan is a function of
        the episode and the calls before it in that episode, never of earlier episodes."""
        episode = (self.env.episode_seed, self.env.resets)
        if episode != self._episode:
            self._episode, self._calls = episode, 0
        seed_planning_rngs(int(np.random.SeedSequence([episode[0] or 0, self._calls]).generate_state(1)[0]))
        self._calls += 1

    # ----------------------------------------------------------------- plans
    def _current(self) -> np.ndarray:
        """The configuration plans start from: the measured one, except that a gripper closed
        on nothing, whose finger pads touch (mplib counts that as a self-collision, so every
        IK solution and plan from it would be refused: "Invalid start"), is opened just
        enough to part them. The arm joints are never changed."""
        q = self.env.qpos()
        if not self._fingers_collide(q):
            return q
        for f in (0.95, 0.9, 0.8, 0.6, 0.0):
            opened = q.copy()
            opened[ARM_DOF:] *= f
            if not self._fingers_collide(opened):
                return opened
        return q

    def _fingers_collide(self, q: np.ndarray) -> bool:
        """Whether two links of the gripper collide with each other at ``q`` (full qpos)."""
        self.mp.robot.set_qpos(q, True)
        return any(_gripper_link(c.link_name1) and _gripper_link(c.link_name2) for c in self.mp.planning_world.collide_full())

    def reachable(self, pose: sapien.Pose) -> bool:
        """Whether IK finds a collision-free configuration for a TCP pose."""
        target = self.mp.transform_goal_to_wrt_base(np.concatenate([pose.p, pose.q]))
        self._seed()
        status, _ = self.mp.IK(target, self._current(), n_init_qpos=10)
        return status == "Success"

    def plan_pose(self, pose: sapien.Pose, straight: bool = True) -> np.ndarray:
        """Joint path [n, 6] to a TCP pose.

        Tries a screw (straight line) motion, then the same split in two screws (turn the
        wrist in place, then translate), then RRTConnect, whose paths can be long detours.
        """
        target = np.concatenate([pose.p, pose.q])
        current = self._current()  # one gripper-contact check per plan; copies below, as mplib may clip in place
        if straight:
            res = _safe(self.mp.plan_screw, target, current.copy(), time_step=self.dt)
            if _usable(res):
                return res["position"]
            here = self.tcp()
            turn = np.concatenate([here.p, pose.q])
            first = _safe(self.mp.plan_screw, turn, current.copy(), time_step=self.dt)
            if _usable(first) and len(first["position"]):
                q_mid = current.copy()
                q_mid[: ARM_DOF] = first["position"][-1]
                second = _safe(self.mp.plan_screw, target, q_mid, time_step=self.dt)
                if _usable(second, already=len(first["position"])):
                    return np.concatenate([first["position"], second["position"]])
        res = self._plan_rrt_to_pose(target, current)
        if not _usable(res):
            raise PlanningError(f"no path to TCP pose p={np.round(pose.p, 3)}: {_status(res)}")
        return res["position"]

    def _plan_rrt_to_pose(self, target: np.ndarray, current: np.ndarray) -> dict:
        """RRTConnect from ``current`` (full qpos) to the IK solutions of a world-frame TCP
        pose, nearest first.

        mplib's ``plan_qpos_to_pose`` hands RRTConnect every IK solution, among them ones a
        whole turn away on the xArm6's +-2 pi joints (1, 4, 6), and the planner may connect to
        one of those: a restoration once swung joint 1 from 0.64 to -5.63 rad and back and
        flung the held cube off the table. Here each solution is first moved by whole turns
        to the equivalent nearest the current configuration (``nearest_turn``), and the
        solutions are tried one at a time in order of their joint distance from it.
        """
        self._seed()
        status, solutions = self.mp.IK(self.mp.transform_goal_to_wrt_base(target), current.copy())
        if status != "Success":
            return {"status": status}
        limits = np.asarray(self.mp.joint_limits, dtype=np.float64)[:ARM_DOF]
        goals = ik_goals_nearest_first([np.asarray(s, dtype=np.float64) for s in solutions], current, limits)
        res: dict = {"status": "IK Failed! no solution"}
        for goal in goals[:MAX_RRT_GOALS]:
            self._seed()
            res = _safe(self.mp.plan_qpos_to_qpos, [goal], current.copy(), time_step=self.dt, planning_time=1)
            if _usable(res):
                return res
        return res

    def plan_qpos(self, q_goal: np.ndarray) -> np.ndarray:
        goal = [np.asarray(q_goal[:ARM_DOF], dtype=np.float64)]
        self._seed()
        res = _safe(self.mp.plan_qpos_to_qpos, goal, self._current(), time_step=self.dt, planning_time=1)
        if not _usable(res):
            raise PlanningError(f"no joint-space path to q={np.round(q_goal[:ARM_DOF], 3)}: {_status(res)}")
        return res["position"]

    # --------------------------------------------------------------- motions
    def follow(self, path: np.ndarray, gripper: float, settle: int = 2) -> Actions:
        if len(path) == 0:  # already there
            path = self.env.qpos()[None, :ARM_DOF]
        for q in path:
            yield np.concatenate([q, [gripper]]).astype(np.float32)
        for _ in range(settle):
            yield np.concatenate([path[-1], [gripper]]).astype(np.float32)

    def move_to(self, pose: sapien.Pose, gripper: float, straight: bool = True) -> Actions:
        yield from self.follow(self.plan_pose(pose, straight), gripper)

    def gripper(self, target: float, steps: int = 10, start: float | None = None) -> Actions:
        """Hold the arm and ramp the gripper command linearly to ``target``."""
        q = self.env.qpos()[:ARM_DOF]
        g0 = target if start is None else start
        for k in range(1, steps + 1):
            g = g0 + (target - g0) * k / steps
            yield np.concatenate([q, [g]]).astype(np.float32)

    def hold(self, steps: int, gripper: float) -> Actions:
        q = self.env.qpos()[:ARM_DOF]
        for _ in range(steps):
            yield np.concatenate([q, [gripper]]).astype(np.float32)

    # ------------------------------------------------------------- geometry
    def tcp(self) -> sapien.Pose:
        return self.env.tcp_pose()

    def down_pose(self, p: np.ndarray, closing: np.ndarray) -> sapien.Pose:
        """TCP pose pointing down at ``p`` with the fingers closing along +-``closing``.

        The two-finger gripper is symmetric under a half turn about its approach axis, so
        the sign that needs the smaller wrist rotation from the current pose is used.
        """
        c = np.zeros(3)
        c[: len(closing)] = np.asarray(closing, dtype=np.float64)[:3]  # xy or xyz
        c = c - DOWN * (c @ DOWN)
        c /= np.linalg.norm(c)
        if c @ self.current_closing() < 0:
            c = -c
        return self.env.task.agent.build_grasp_pose(DOWN, c, np.asarray(p, dtype=np.float64))

    def current_closing(self) -> np.ndarray:
        c = self.tcp().to_transformation_matrix()[:3, 1].copy()
        c[2] = 0.0
        if np.linalg.norm(c) < 1e-6:
            return np.array([0.0, 1.0, 0.0])
        return c / np.linalg.norm(c)


def _gripper_link(name: str) -> bool:
    return any(k in name for k in ("finger", "knuckle", "pad"))


def _safe(fn, *args, **kwargs) -> dict:
    """Call an mplib planning function; its internal errors become a failed status."""
    try:
        return fn(*args, **kwargs)
    except (RuntimeError, ValueError) as e:  # e.g. toppra "Fail to parameterize path"
        return {"status": f"{type(e).__name__}: {e}"}


def _usable(res: dict, already: int = 0) -> bool:
    """A successful plan whose path (after ``already`` steps planned before it) fits MAX_PATH_STEPS."""
    return res["status"] == "Success" and already + len(res["position"]) <= MAX_PATH_STEPS


def _status(res: dict) -> str:
    if res["status"] == "Success":
        return f"the path has {len(res['position'])} steps, more than MAX_PATH_STEPS = {MAX_PATH_STEPS}"
    return str(res["status"])


def run(env: LangSwitchEnv, actions: Iterator[np.ndarray], max_steps: int | None = None):
    """Execute a motion generator to completion; returns its return value."""
    n = 0
    while True:
        try:
            a = next(actions)
        except StopIteration as stop:
            return stop.value
        env.step(a)
        n += 1
        if max_steps is not None and n >= max_steps:
            return None

