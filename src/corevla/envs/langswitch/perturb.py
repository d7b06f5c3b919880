"""Physical perturbations injected into LangSwitch episodes, and their timing.

The paper studies physical perturbations on LIBERO-Long (Appendix "Perturbation Injection
and Timing", LIBERO part); this module carries two of its four families to the LangSwitch
tabletop with the paper's parameters, so that CoRe's unchanged-instruction path (Eq. 4,
second case) runs on the same xArm6 scene as the language switches:

- ``displace`` (Object Displace): the target is relocated 0.12 m from its current position
  along a uniformly drawn planar direction, up to 64 angle attempts; a candidate is rejected
  if it overlaps another cube, a bin or a marker, or leaves the spawn-reachable table area.
  A target in the gripper defers the injection to the next tick. Timing: a fraction of the
  pre-contact phase (the earliest step at which the target first moves in clean
  rollouts); guard: a TCP within 6 cm of the target's surface fires it at once.
- ``drop`` (Grasp Failure): the first step at which the target rises 1 cm above its spawn
  height anchors the carry phase; at a fraction of the shortest clean carry both fingers
  are opened in place and held open for ``DROP_HOLD`` control steps, dropping the cube.
  An episode whose open gripper still holds the target is invalid.

Not carried over, and why: *Arm Collision* is a 50 N m joint-torque impulse on a
torque-controlled Franka; the xArm6 here runs stiff joint-position drives (1e4 N m/rad),
under which that impulse moves the arm by about 2 mrad. *Object Tip* topples the target; a
LangSwitch cube tipped by 90 degrees lies where it was and looks the same.
Targets: ``displace`` applies to pick, place and stack (push and pull read their goal
relative to the cube's spawn position, which a displacement would move with it);
``drop`` to the skills that carry a cube: pick, place and stack.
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

FAMILIES = {"displace": "object-displace", "drop": "grasp-failure"}
SKILLS_OF = {"displace": ("pick", "place", "stack"), "drop": ("pick", "place", "stack")}
DISPLACE_DIST = 0.12  # m
DISPLACE_ATTEMPTS = 64
DISPLACE_CLEAR = 2 * L.CUBE_HALF * math.sqrt(2) + 0.01  # m between cube centres (any yaw)
DISPLACE_X = (-0.20, 0.12)  # m: where a displaced cube may land (the arm reaches all of it)
DISPLACE_Y = (-0.20, 0.20)
GUARD_DIST = 0.06  # m: TCP to target surface that fires a pre-contact injection at once
LIFT_HEIGHT = 0.01  # m above spawn height that starts the carry phase
MOVE_TOL = 0.003  # m: the target "first moves" once displaced by more than this
DROP_HOLD = 10  # control steps the fingers are held open
MIN_TICK = 8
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
    table = json.loads(PHASES_FILE.read_text()) if PHASES_FILE.exists() else {}
    if policy not in table:
        raise PerturbationError(
            f"no perturbation phases for policy {policy!r} in {PHASES_FILE}; measure them with "
            f"`corevla perturb phases --policy {policy}` (known: {', '.join(table) or 'none'})")
    return table[policy]["phases"]


def make_perturb_spec(seed: int, task: str, timing: str, phases: dict[str, dict[str, int]]) -> PerturbSpec:
    skill, family = parse_task(task)
    old, _ = draw_instructions(seed, skill)
    key = "pre_contact" if family == "displace" else "carry"
    length = phases.get(skill, {}).get(key)
    if length is None:
        raise PerturbationError(f"no {key} phase of {skill} measured (the policy never completed it cleanly)")
    tick = perturb_tick(timing, length, MIN_TICK if family == "displace" else 1)
    return PerturbSpec(seed, skill, family, timing, old, tick)


# --------------------------------------------------------------- injections
def target_index(env, ins: Instruction) -> int:
    return env.layout.cube_index(ins.color)


def tcp_near_target(env, ins: Instruction, dist: float = GUARD_DIST) -> bool:
    cube = env.scene_state().objects[ins.color]
    return box_surface_distance(np.asarray(env.tcp_pose().p), cube.position, cube.quaternion,
                                np.full(3, L.CUBE_HALF)) < dist


def displace(env, ins: Instruction, rng: np.random.Generator) -> dict | None:
    """Object Displace; returns what was done, ``{"deferred": ...}`` while the target is
    held, or None when no admissible direction was found in DISPLACE_ATTEMPTS draws."""
    view = env.view()
    i = view.idx(ins.color)
    if view.grasped[i]:
        return {"deferred": "target in the gripper"}
    state = env.scene_state()
    p = state.objects[ins.color].position
    others = [o.position[:2] for c, o in state.objects.items() if c != ins.color]
    sites = [*view.bins.values()]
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
        env.set_object_pose(ins.color, np.array([xy[0], xy[1], L.CUBE_HALF]), state.objects[ins.color].quaternion)
        return dict(object=ins.color, from_xy=[round(float(v), 4) for v in p[:2]],
                    to_xy=[round(float(v), 4) for v in xy], angle=round(theta, 4), attempts=attempt + 1)
    return None


def lifted(env, ins: Instruction) -> bool:
    """The target is 1 cm above its spawn height (the carry phase has begun)."""
    z = env.scene_state().objects[ins.color].position[2]
    return z > L.CUBE_HALF + LIFT_HEIGHT


def holding(env, ins: Instruction) -> bool:
    return bool(env.view().grasped[target_index(env, ins)])
