"""Physical perturbations injected into LangSwitch episodes, and their timing.

The paper studies physical perturbations on LIBERO-Long (Appendix "Perturbation Injection
and Timing", LIBERO part) and on the real xArm6 (Appendix "Perturbation Execution"); this
module carries four of those families to the LangSwitch tabletop, so that CoRe's
unchanged-instruction path (Eq. 4, second case) runs on the same xArm6 scene as the
language switches:

- ``displace`` (Object Displace, LIBERO): the target is relocated 0.12 m from its current
  position along a uniformly drawn planar direction, up to 64 angle attempts; a candidate is
  rejected if it overlaps another cube, a bin or a marker, or leaves the spawn-reachable
  table area. A target in the gripper defers the injection to the next tick. Timing: a
  fraction of the pre-contact phase (the earliest step at which the target first moves in
  clean rollouts); guard: a TCP within 6 cm of the target's surface fires it at once.
- ``drop`` (Grasp Failure, LIBERO): the first step at which the target rises 1 cm above its
  spawn height anchors the carry phase; at a fraction of the shortest clean carry both
  fingers are opened in place and held open for ``DROP_HOLD`` control steps, dropping the
  cube. An episode whose open gripper still holds the target is invalid.
- ``collision`` (Arm Collision, the real xArm6's joint-space version): a twist of every arm
  joint, each magnitude uniform in [0.12, 0.32] rad with a random sign, scaled by
  ``COLLISION_WEIGHTS`` (base and the two wrist-roll joints down-weighted). A draw is kept
  only if FK puts the TCP at least 0.10 m above the table, inside ``WORKSPACE`` less a 30 mm
  margin, and every joint clear of its limits; a rejected draw is redrawn with its
  magnitude shrunk by ``COLLISION_SHRINK`` (up to ``COLLISION_ATTEMPTS``). Timing: a
  fraction of the policy's minimum completion time M_A (the real protocol's rule).
- ``rearrange`` (Scene Rearrangement, the real suite, done there by an operator): every cube
  not in the gripper is relocated as ``displace`` relocates the target, so restoring
  everything is never the cheap answer. Timing and guard: those of ``displace`` (the real
  protocol's midway tick would fall, for pick and place, while the target is in the
  gripper, where nobody can move it).

Not carried over, and why: LIBERO's Arm Collision is a 50 N m joint-torque impulse on a
torque-controlled Franka; the xArm6 here runs stiff joint-position drives (1e4 N m/rad),
under which that impulse moves the arm by about 2 mrad (the real xArm6 version above is
used instead). *Object Tip* topples the target; a LangSwitch cube tipped by 90 degrees lies
where it was and looks the same.
Targets: ``displace`` and ``rearrange`` apply to pick, place and stack (push and pull read
their goal relative to the cube's spawn position, which a displacement would move with
it); ``drop`` to the skills that carry a cube: pick, place and stack; ``collision`` to all
five.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from corevla.envs.langswitch import layout as L
from corevla.envs.langswitch.instructions import Instruction
from corevla.envs.langswitch.pairs import CAP, TIMINGS, draw_instructions
from corevla.geometry import box_surface_distance

FAMILIES = {"displace": "object-displace", "drop": "grasp-failure", "collision": "arm-collision",
            "rearrange": "scene-rearrangement"}
SKILLS_OF = {"displace": ("pick", "place", "stack"), "drop": ("pick", "place", "stack"),
             "collision": ("pick", "place", "push", "pull", "stack"), "rearrange": ("pick", "place", "stack")}
# the calibrated phase whose timing fraction gives the injection tick
PHASE_OF = {"displace": "pre_contact", "drop": "carry", "collision": "completion", "rearrange": "pre_contact"}
DISPLACE_DIST = 0.12  # m
DISPLACE_ATTEMPTS = 64
DISPLACE_CLEAR = 2 * L.CUBE_HALF * math.sqrt(2) + 0.01  # m between cube centres (any yaw)
DISPLACE_X = (-0.20, 0.12)  # m: where a displaced cube may land (the arm reaches all of it)
DISPLACE_Y = (-0.20, 0.20)
GUARD_DIST = 0.06  # m: TCP to target surface that fires a pre-contact injection at once
LOW_GRIPPER_Z = 0.10  # m: a rearranged cube may not land under a TCP lower than this
LIFT_HEIGHT = 0.01  # m above spawn height that starts the carry phase
MOVE_TOL = 0.003  # m: the target "first moves" once displaced by more than this
DROP_HOLD = 10  # control steps the fingers are held open
MIN_TICK = 8
# Arm Collision (paper, Appendix "Perturbation Execution", real xArm6)
COLLISION_RANGE = (0.12, 0.32)  # rad per joint, before the weights
# our choice of the paper's unstated "fixed per-joint weights": base (joint 1) and the two
# wrist-roll joints (4 and 6, coaxial near joint 5 = 0, the wrist singularity) at half
COLLISION_WEIGHTS = (0.5, 1.0, 1.0, 0.5, 1.0, 0.5)
COLLISION_MIN_Z = 0.10  # m: the knocked TCP stays this far above the table
WORKSPACE = ((-0.45, 0.25), (-0.35, 0.35), (0.0, 0.55))  # m: TCP bounds (x, y, z), world frame
WORKSPACE_MARGIN = 0.03  # m
JOINT_LIMIT_MARGIN = 0.05  # rad
COLLISION_SHRINK = 0.97  # the "gentle magnitude shrink" of a redraw
COLLISION_ATTEMPTS = 64
COLLISION_STEPS = 5  # control steps over which the arm is driven through the twist
PHASES_FILE = Path(__file__).with_name("perturb_phases.json")


class PerturbationError(ValueError):
    """A perturbation task or timing is unknown, or its phases were never measured."""


@dataclass(frozen=True)
class PerturbSpec:
    """Everything that determines one perturbed episode (besides the policy)."""

    seed: int
    skill: str
    family: str  # displace | drop
    timing: str  # shallow | mid | deep
    old: Instruction
    tick: int  # displace: policy steps from the start; drop: steps after lift-off
    cap: int = CAP

    @property
    def task(self) -> str:
        return task_name(self.skill, self.family)


def task_name(skill: str, family: str) -> str:
    return f"{skill}+{family}"


def parse_task(task: str) -> tuple[str, str]:
    """``"pick+displace"`` -> ("pick", "displace"), checked against what applies."""
    skill, _, family = task.partition("+")
    if family not in FAMILIES:
        raise PerturbationError(f"unknown perturbation in {task!r}; valid families: {', '.join(FAMILIES)} "
                                "(a task is SKILL+FAMILY, e.g. pick+displace)")
    if skill not in SKILLS_OF[family]:
        raise PerturbationError(f"{family} does not apply to {skill!r}; it applies to {', '.join(SKILLS_OF[family])}")
    return skill, family


def perturb_tick(timing: str, phase_len: int, floor: int = 1) -> int:
    """Injection tick: the timing fraction of the calibrated phase, at least ``floor``
    (MIN_TICK for the pre-contact phase, as the switch tick has)."""
    if timing not in TIMINGS:
        raise PerturbationError(f"unknown timing {timing!r}; valid timings: {', '.join(TIMINGS)}")
    return max(floor, math.floor(TIMINGS[timing] * phase_len))


def load_phases(policy: str) -> dict[str, dict[str, int]]:
    """The policy's measured phases per skill, with ``completion`` = its M_A (the switch
    protocol's minimum completion time, `corevla mincomp`) where that was measured."""
    from corevla.envs.langswitch.pairs import MinCompletionMissing, load_min_completion, table_key

    table = json.loads(PHASES_FILE.read_text()) if PHASES_FILE.exists() else {}
    key = table_key(table, policy)
    if key is None:
        raise PerturbationError(
            f"no perturbation phases for policy {policy!r} in {PHASES_FILE}; measure them with "
            f"`corevla perturb phases --policy {policy}` (known: {', '.join(table) or 'none'})")
    phases = {k: dict(v) for k, v in table[key]["phases"].items()}
    try:
        m_a = load_min_completion(policy)
    except MinCompletionMissing:
        m_a = {}
    for skill, steps in m_a.items():
        phases.setdefault(skill, {})["completion"] = int(steps)
    return phases


def make_perturb_spec(seed: int, task: str, timing: str, phases: dict[str, dict[str, int]]) -> PerturbSpec:
    skill, family = parse_task(task)
    old, _ = draw_instructions(seed, skill)
    key = PHASE_OF[family]
    length = phases.get(skill, {}).get(key)
    if length is None:
        how = "`corevla mincomp`" if key == "completion" else "`corevla perturb phases`"
        raise PerturbationError(f"no {key} phase of {skill} measured (the policy never completed it cleanly; "
                                f"measure it with {how})")
    tick = perturb_tick(timing, length, 1 if family == "drop" else MIN_TICK)
    return PerturbSpec(seed, skill, family, timing, old, tick)


# --------------------------------------------------------------- injections
def target_index(env, ins: Instruction) -> int:
    return env.layout.cube_index(ins.color)


def tcp_near_target(env, ins: Instruction, dist: float = GUARD_DIST) -> bool:
    cube = env.scene_state().objects[ins.color]
    return box_surface_distance(np.asarray(env.tcp_pose().p), cube.position, cube.quaternion,
                                np.full(3, L.CUBE_HALF)) < dist


def _relocate(env, color: str, rng: np.random.Generator, avoid_tcp: bool = False) -> dict | None:
    """Move one cube DISPLACE_DIST along a uniformly drawn admissible planar direction
    (clear of the other cubes, the bins and the markers, inside the reachable area; with
    ``avoid_tcp``, not under a low gripper). None when no direction in DISPLACE_ATTEMPTS
    draws is admissible."""
    view, state = env.view(), env.scene_state()
    p = state.objects[color].position
    others = [o.position[:2] for c, o in state.objects.items() if c != color]
    sites = [*view.bins.values()]
    tcp = np.asarray(env.tcp_pose().p, dtype=np.float64)
    for attempt in range(DISPLACE_ATTEMPTS):
        theta = float(rng.uniform(-np.pi, np.pi))
        xy = p[:2] + DISPLACE_DIST * np.array([np.cos(theta), np.sin(theta)])
        if not (DISPLACE_X[0] <= xy[0] <= DISPLACE_X[1] and DISPLACE_Y[0] <= xy[1] <= DISPLACE_Y[1]):
            continue
        if any(np.linalg.norm(xy - o) < DISPLACE_CLEAR for o in others):
            continue
        if any(np.all(np.abs(xy - s) < L.BIN_INNER_HALF + L.BIN_WALL + L.CUBE_HALF * 1.5) for s in sites):
            continue
        if any(np.linalg.norm(xy - m) < L.MARKER_RADIUS + 2 * L.CUBE_HALF for m in view.markers.values()):
            continue
        if avoid_tcp and tcp[2] < LOW_GRIPPER_Z and np.linalg.norm(xy - tcp[:2]) < DISPLACE_CLEAR:
            continue
        env.set_object_pose(color, np.array([xy[0], xy[1], L.CUBE_HALF]), state.objects[color].quaternion)
        return dict(object=color, from_xy=[round(float(v), 4) for v in p[:2]],
                    to_xy=[round(float(v), 4) for v in xy], angle=round(theta, 4), attempts=attempt + 1)
    return None


def displace(env, ins: Instruction, rng: np.random.Generator) -> dict | None:
    """Object Displace; returns what was done, ``{"deferred": ...}`` while the target is
    held, or None when no admissible direction was found in DISPLACE_ATTEMPTS draws."""
    view = env.view()
    if view.grasped[view.idx(ins.color)]:
        return {"deferred": "target in the gripper"}
    return _relocate(env, ins.color, rng)


def rearrange(env, ins: Instruction, rng: np.random.Generator) -> dict | None:
    """Scene Rearrangement: every cube not in the gripper is relocated (the target first,
    then the others in the scene's order), each as ``displace`` relocates the target and
    clear of the cubes already moved. ``{"deferred": ...}`` while the target is held; None
    when some cube has no admissible direction (nothing is then left half-done: the cubes
    already moved are put back)."""
    view = env.view()
    if view.grasped[view.idx(ins.color)]:
        return {"deferred": "target in the gripper"}
    before = env.scene_state()
    order = [ins.color] + [c for c in env.layout.colors if c != ins.color and not view.grasped[view.idx(c)]]
    moved = []
    for c in order:
        info = _relocate(env, c, rng, avoid_tcp=True)
        if info is None:
            for m in moved:
                o = before.objects[m["object"]]
                env.set_object_pose(m["object"], o.position, o.quaternion)
            return None
        moved.append(info)
    return dict(object=ins.color, moved=moved, n_moved=len(moved))


def collision_twist(q6: np.ndarray, limits: np.ndarray, tcp_of, rng: np.random.Generator) -> dict | None:
    """Arm Collision: a joint-space twist admissible at ``q6`` (6 arm joints; ``limits``
    [6, 2]; ``tcp_of(q6)`` -> world TCP position), or None after COLLISION_ATTEMPTS draws.
    Each draw: |dq_j| ~ U(COLLISION_RANGE), random sign, times COLLISION_WEIGHTS_j, times
    COLLISION_SHRINK ** (redraws so far)."""
    q6 = np.asarray(q6, dtype=np.float64)[:6]
    lo = np.array([b[0] for b in WORKSPACE]) + WORKSPACE_MARGIN
    hi = np.array([b[1] for b in WORKSPACE]) - WORKSPACE_MARGIN
    lo[2] = max(lo[2], COLLISION_MIN_Z)
    w = np.asarray(COLLISION_WEIGHTS)
    for attempt in range(COLLISION_ATTEMPTS):
        mag = rng.uniform(*COLLISION_RANGE, size=6) * rng.choice([-1.0, 1.0], size=6)
        dq = mag * w * COLLISION_SHRINK**attempt
        q = q6 + dq
        if np.any(q < limits[:, 0] + JOINT_LIMIT_MARGIN) or np.any(q > limits[:, 1] - JOINT_LIMIT_MARGIN):
            continue
        p = np.asarray(tcp_of(q), dtype=np.float64)
        if np.any(p < lo) or np.any(p > hi):
            continue
        return dict(twist=[round(float(v), 5) for v in dq], attempts=attempt + 1,
                    tcp_from=[round(float(v), 4) for v in tcp_of(q6)], tcp_to=[round(float(v), 4) for v in p])
    return None


def collide(env, rng: np.random.Generator) -> dict | None:
    """Draw an admissible twist at the arm's current configuration (see
    ``collision_twist``); records whether a cube was held. The caller drives the arm."""
    q = env.qpos()
    limits = np.array([np.asarray(j.get_limits()).reshape(-1)[:2] for j in env.robot.get_active_joints()[:6]])
    info = collision_twist(q[:6], limits, lambda q6: arm_fk().tcp_pose(np.concatenate([q6, [0.0]]))[:3, 3], rng)
    if info is not None:
        view = env.view()
        info.update(q_from=[round(float(v), 5) for v in q[:6]],
                    held=[c for c in env.layout.colors if view.grasped[view.idx(c)]])
    return info


_ARM = None


def arm_fk():
    """The xArm6's FK model at LangSwitch's base, for the collision's acceptance test
    (built once per process)."""
    global _ARM
    if _ARM is None:
        from corevla.envs.langswitch.embodiment import langswitch_arm_model

        _ARM = langswitch_arm_model()
    return _ARM


def lifted(env, ins: Instruction) -> bool:
    """The target is 1 cm above its spawn height (the carry phase has begun)."""
    z = env.scene_state().objects[ins.color].position[2]
    return z > L.CUBE_HALF + LIFT_HEIGHT


def holding(env, ins: Instruction) -> bool:
    return bool(env.view().grasped[target_index(env, ins)])
