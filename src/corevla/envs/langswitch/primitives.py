"""Motion-planned manipulation primitives for the xArm6 on the LangSwitch table.

These are what the scripted experts are made of and what CoRe's physical realignment
calls (paper, "Physical Rearrangement and Handoff" and Appendix "Backbone-Specific
Handoff"): pick an object and place it at a pose (verified within eps_verify after
release, one retry, a structured failure record otherwise), put a held object down in
place, and a three-segment arm move with a gripper ramp. Each primitive is a generator
of actions whose ``return`` value is its result.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import sapien

from corevla.envs.langswitch import layout as L
from corevla.envs.langswitch.env import GRIPPER_CLOSED, GRIPPER_OPEN, LangSwitchEnv
from corevla.envs.langswitch.planner import Actions, Planner, PlanningError
from corevla.geometry import quat_to_matrix
from corevla.types import ObjectPose

SAFE_Z = 0.14  # transit height of the TCP (bins and cubes are below 0.06 m)
HOVER = 0.07  # approach height above a grasp or release point
GRASP_STEPS = 10
RELEASE_STEPS = 8
FINGER_CLEARANCE = 0.035  # finger-to-other-cube-centre distance (xy) a grasp axis must keep
NEAR_XY = 0.05  # a grasp or release point this close (xy) to a lowered TCP is approached in place
ALIGNED_XY = 0.01  # ... and from this close, the TCP goes straight down to it


@dataclass
class PrimitiveResult:
    """Outcome of one primitive; ``ok`` False carries a reason for an intervention request."""

    name: str
    ok: bool
    object: str | None = None
    reason: str = ""
    attempts: int = 0
    error_m: float | None = None
    steps: int = 0
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


class Primitives:
    def __init__(self, env: LangSwitchEnv, planner: Planner | None = None):
        self.env = env
        self.pl = planner or Planner(env)
        self.handling: str | None = None  # the cube of the primitive in progress (or the last one)

    # ------------------------------------------------------------ queries
    def cube(self, color: str):
        return self.env.task.cubes[self.env.layout.cube_index(color)]

    def cube_pose(self, color: str) -> tuple[np.ndarray, np.ndarray]:
        c = self.cube(color)
        return c.pose.p[0].cpu().numpy().astype(np.float64), c.pose.q[0].cpu().numpy().astype(np.float64)

    def object_poses(self) -> dict:
        return dict(self.env.scene_state().objects)

    def holding(self) -> str | None:
        for color, cube in zip(self.env.layout.colors, self.env.task.cubes):
            if bool(self.env.task.agent.is_grasping(cube)[0]):
                return color
        return None

    def gripper_cmd(self) -> float:
        return GRIPPER_CLOSED if self.env.gripper_opening() > 0.3 else GRIPPER_OPEN

    # ------------------------------------------------------------ motions
    def lift(self, z: float = SAFE_Z, gripper: float | None = None) -> Actions:
        """Straight up to ``z`` keeping the current orientation (no-op when above)."""
        g = self.gripper_cmd() if gripper is None else gripper
        tcp = self.pl.tcp()
        if tcp.p[2] >= z - 0.01:
            return
        yield from self.pl.move_to(sapien.Pose([tcp.p[0], tcp.p[1], z], tcp.q), g)

    def transit(self, xy: np.ndarray, closing: np.ndarray, gripper: float, z: float = SAFE_Z) -> Actions:
        """Lift, then move at transit height to above ``xy`` with the given finger axis."""
        yield from self.lift(z, gripper)
        yield from self.pl.move_to(self.pl.down_pose([xy[0], xy[1], z], closing), gripper)

    def approach(self, goal: np.ndarray, closing: np.ndarray, gripper: float, hover: float, floor: float) -> Actions:
        """Bring the TCP above ``goal`` (xyz), ready for the final straight descent to it.

        From transit height, or from a lowered TCP farther than ``NEAR_XY`` (xy): lift,
        transit, and go down to ``hover`` above the goal (the clean demonstrations). From a
        lowered TCP near the goal (a policy handed over or forked close to a grasp or a
        release) it corrects in place instead: over to above the goal at its current
        height, kept between ``floor`` and ``hover`` above the goal, or nothing when already
        within ``ALIGNED_XY``. Labels of such states then say "come closer", not "retreat
        to transit height and come back", whose loop a policy trained on them follows.
        """
        tcp = self.pl.tcp().p
        off = float(np.linalg.norm(tcp[:2] - goal[:2]))
        if tcp[2] >= SAFE_Z - 0.01 or off > NEAR_XY:
            yield from self.transit(goal[:2], closing, gripper)
            yield from self.pl.move_to(self.pl.down_pose([*goal[:2], goal[2] + hover], closing), gripper)
        elif off > ALIGNED_XY:
            z = float(np.clip(tcp[2], goal[2] + floor, goal[2] + hover))
            yield from self.pl.move_to(self.pl.down_pose([*goal[:2], z], closing), gripper)

    def grasp_axis(self, color: str) -> np.ndarray:
        """Finger axis for a top-down grasp: the current one (no wrist turn; closing
        squares a turned cube to the fingers), unless its fingers would come within
        ``FINGER_CLEARANCE`` of another cube; then whichever of it and the perpendicular
        axis keeps more clearance.

        A demonstrator a behaviour-cloned policy can follow: with grasps squared to the
        cube's faces (the first rule, up to 90 degrees of wrist turn picked by clearance)
        the policy had to read a small cube's yaw modulo 90 degrees from the wrist camera;
        trained on them it turned its wrist on and on above the cube instead of
        descending (wrist-joint range 2.6-6.9 rad in 8 of 13 failed grasping episodes).
        """
        p, _ = self.cube_pose(color)
        others = [self.cube_pose(c)[0] for c in self.env.layout.colors if c != color]
        cur = self.pl.current_closing()

        def clearance(ax):
            fingers = [p + s * (L.CUBE_HALF + 0.015) * ax for s in (1, -1)]
            return min([np.linalg.norm((f - o)[:2]) for f in fingers for o in others] + [1.0])

        if clearance(cur) >= FINGER_CLEARANCE:
            return cur
        perp = np.array([-cur[1], cur[0], 0.0])
        return perp if clearance(perp) > clearance(cur) else cur

    def grasp(self, color: str) -> Actions:
        """Top-down grasp of a cube; returns True when the gripper holds it."""
        p, q = self.cube_pose(color)
        closing = self.grasp_axis(color)
        goal = p + [0, 0, 0.002]
        yield from self.approach(goal, closing, GRIPPER_OPEN, hover=HOVER - 0.002, floor=0.03)  # hover at p + HOVER
        yield from self.pl.move_to(self.pl.down_pose(goal, closing), GRIPPER_OPEN)
        yield from self.pl.gripper(GRIPPER_CLOSED, GRASP_STEPS, start=GRIPPER_OPEN)
        yield from self.lift(SAFE_Z, GRIPPER_CLOSED)
        return self.holding() == color

    def release_at(self, color: str, target: np.ndarray, closing: np.ndarray | None = None, drop: float = 0.004) -> Actions:
        """Carry the held cube so its centre lands at ``target`` (xyz), then open and lift.

        ``closing`` is the finger axis at release (the cube's face normal follows it, so it
        sets the placed yaw modulo 90 degrees); either sign of it is fine (``down_pose``
        takes the one needing less wrist rotation). Default: keep the current axis.
        """
        p, _ = self.cube_pose(color)
        tcp = self.pl.tcp()
        offset = p - tcp.p  # cube centre relative to the TCP while held
        if closing is None:
            closing = self.pl.current_closing()
        goal_tcp = np.asarray(target, dtype=np.float64) - offset
        goal_tcp[2] = target[2] - offset[2] + drop
        yield from self.approach(goal_tcp, closing, GRIPPER_CLOSED, hover=HOVER * 0.6, floor=0.025)
        yield from self.pl.move_to(self.pl.down_pose(goal_tcp, closing), GRIPPER_CLOSED)
        yield from self.pl.gripper(GRIPPER_OPEN, RELEASE_STEPS, start=GRIPPER_CLOSED)
        yield from self.lift(SAFE_Z, GRIPPER_OPEN)

    def put_down_pose(self) -> ObjectPose | None:
        """Where :meth:`put_down` leaves the held cube: on the table below it, its yaw kept
        (the fingers keep their axis); None when nothing is held."""
        held = self.holding()
        if held is None:
            return None
        p, q = self.cube_pose(held)
        return ObjectPose(held, np.array([p[0], p[1], L.CUBE_HALF]), q)

    def put_down(self) -> Actions:
        """Put a held cube down on the table below where it is now (not counted as a restore)."""
        held = self.holding()
        if held is None:
            yield from self.pl.gripper(GRIPPER_OPEN, RELEASE_STEPS)
            yield from self.lift(SAFE_Z, GRIPPER_OPEN)
            return PrimitiveResult("put_down", True)
        self.handling = held
        try:
            yield from self.release_at(held, self.put_down_pose().position, drop=0.006)
        except PlanningError as e:
            yield from self.pl.gripper(GRIPPER_OPEN, RELEASE_STEPS)
            return PrimitiveResult("put_down", False, held, reason=f"planning failed: {e}")
        return PrimitiveResult("put_down", True, held)

    def pick_and_place(
        self,
        color: str,
        position: np.ndarray,
        closing: np.ndarray | None = None,
        eps_verify: float = 0.03,
        retries: int = 1,
    ) -> Actions:
        """Move a cube to ``position`` (its centre), verified within ``eps_verify`` after release.

        ``closing``: finger axis at release (see :meth:`release_at`)."""
        self.handling = color
        res = PrimitiveResult("pick_and_place", False, color)
        probe = self.pl.down_pose(np.asarray(position, dtype=np.float64), closing if closing is not None else self.pl.current_closing())
        if not (self.pl.reachable(probe) or self.pl.reachable(self.pl.down_pose(position, [1.0, 0.0, 0.0]))):
            res.reason = f"target pose {np.round(position, 3).tolist()} is unreachable (no IK solution)"
            return res  # do not pick up what cannot be placed
        for attempt in range(1 + retries):
            res.attempts = attempt + 1
            try:
                if self.holding() not in (None, color):
                    yield from self.put_down()
                if self.holding() != color:
                    ok = yield from self.grasp(color)
                    if not ok:
                        res.reason = "grasp failed"
                        yield from self.pl.gripper(GRIPPER_OPEN, RELEASE_STEPS)
                        continue
                yield from self.release_at(color, position, closing)
            except PlanningError as e:
                res.reason = f"unreachable: {e}"
                continue
            yield from self.pl.hold(4, GRIPPER_OPEN)
            p, _ = self.cube_pose(color)
            res.error_m = float(np.linalg.norm(p - np.asarray(position)))
            if res.error_m <= eps_verify:
                res.ok, res.reason = True, ""
                return res
            res.reason = f"placement off by {res.error_m:.3f} m > {eps_verify} m"
        return res

    def move_arm(self, q_target: np.ndarray, gripper: float, ramp_steps: int = 20) -> Actions:
        """Three-segment arm move to a joint configuration, then a gripper ramp.

        Segments: lift straight up to transit height; plan a joint-space path (mplib
        RRTConnect) to the target configuration; hold it while the gripper command
        ramps linearly to ``gripper`` over ``ramp_steps`` steps.
        """
        g0 = self.gripper_cmd()
        try:
            try:
                yield from self.lift(SAFE_Z, g0)
            except PlanningError:
                pass  # no straight lift from here: the joint-space segment starts where we are
            yield from self.pl.follow(self.pl.plan_qpos(np.asarray(q_target)), g0, settle=4)
        except PlanningError as e:
            return PrimitiveResult("move_arm", False, reason=str(e))
        yield from self.pl.gripper(gripper, ramp_steps, start=g0)
        err = float(np.max(np.abs(self.env.qpos()[:6] - np.asarray(q_target)[:6])))
        return PrimitiveResult("move_arm", err < 0.05, error_m=err, reason="" if err < 0.05 else f"joint error {err:.3f} rad")

    def push_along_x(self, color: str, goal_x: float, lateral_y: float) -> Actions:
        """Push (sign +1) or pull (-1) a cube along x with the closed gripper so its centre reaches ``goal_x``."""
        self.handling = color
        p, _ = self.cube_pose(color)
        sign = 1.0 if goal_x > p[0] else -1.0
        closing = np.array([0.0, 1.0, 0.0])  # finger pair spans y: a broad pushing face
        back = L.CUBE_HALF + 0.035
        start = np.array([p[0] - sign * back, p[1], 0.022])
        yield from self.transit(start[:2], closing, GRIPPER_CLOSED)
        yield from self.pl.gripper(GRIPPER_CLOSED, 6, start=self.gripper_cmd())
        yield from self.pl.move_to(self.pl.down_pose(start, closing), GRIPPER_CLOSED)
        end_x = goal_x - sign * (L.CUBE_HALF + 0.012)
        end = np.array([end_x, lateral_y, 0.022])
        yield from self.pl.move_to(self.pl.down_pose(end, closing), GRIPPER_CLOSED)
        # back off before lifting so the fingers do not drag the cube
        yield from self.pl.move_to(self.pl.down_pose(end - [sign * 0.02, 0, 0], closing), GRIPPER_CLOSED)
        yield from self.lift(SAFE_Z, GRIPPER_CLOSED)


def _yaw_of(q_wxyz: np.ndarray) -> float:
    R = quat_to_matrix(q_wxyz)
    return float(np.arctan2(R[1, 0], R[0, 0]))
