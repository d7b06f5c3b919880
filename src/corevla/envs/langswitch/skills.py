"""Success predicates of the five LangSwitch skills, on a plain numpy scene view.

Goals (the paper reads success as ManiSkill's predicate of each task; only stack has a
ManiSkill counterpart here, StackPyramid-v1, whose test is looser than ours: see
docs/langswitch.md; the others are chosen so that the conflict pairs are real conflicts):
- pick:  the cube rests on the named target marker (centre within 3 cm), released.
- place: the cube lies inside the named bin, released. Bins are on the robot side.
- push:  the cube moved >= 8 cm *away from the robot* (+x) from its initial position,
         within 5 cm laterally, resting on the table, released.
- pull:  the same toward the robot (-x). push->pull inverts the spatial goal; so does
         place->push, since placing carries the cube toward the robot-side bins.
- stack: the two base cubes rest on the table side by side (centres 4.0-5.5 cm apart)
         and the top cube rests on both (centred over their midpoint within 1.5 cm,
         at height 3 half-sizes), released.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from corevla.envs.langswitch import layout as L
from corevla.envs.langswitch.instructions import Instruction

ON_TABLE_TOL = 0.008
PICK_TOL = 0.03
STACK_XY_TOL = 0.015
STACK_Z_TOL = 0.008
STACK_BASE_SEP = (2 * L.CUBE_HALF - 0.002, 2 * L.CUBE_HALF + 0.015)


@dataclass(frozen=True)
class SceneView:
    colors: tuple[str, ...]
    cube_pos: np.ndarray  # [4, 3]
    cube_quat: np.ndarray  # [4, 4] wxyz
    grasped: np.ndarray  # [4] bool
    initial_xy: np.ndarray  # [4, 2] cube positions at reset
    bins: dict[str, np.ndarray]  # slot -> centre xy
    markers: dict[str, np.ndarray]  # slot -> centre xy

    def idx(self, color: str) -> int:
        return self.colors.index(color)

    def on_table(self, i: int) -> bool:
        return abs(self.cube_pos[i, 2] - L.CUBE_HALF) <= ON_TABLE_TOL


def in_bin(view: SceneView, i: int, slot: str) -> bool:
    d = np.abs(view.cube_pos[i, :2] - view.bins[slot])
    return bool(np.all(d <= L.BIN_INNER_HALF) and view.cube_pos[i, 2] < L.BIN_HEIGHT + L.CUBE_HALF)


def push_pull_goal_x(view: SceneView, i: int, skill: str) -> float:
    sign = 1.0 if skill == "push" else -1.0
    return float(view.initial_xy[i, 0] + sign * L.PUSH_PULL_DIST)


def success(ins: Instruction, view: SceneView) -> bool:
    """The success predicate of ``ins`` on ``view`` (read at every control step)."""
    i = view.idx(ins.color)
    if view.grasped[i]:
        return False
    p = view.cube_pos[i]
    if ins.skill == "pick":
        return view.on_table(i) and np.linalg.norm(p[:2] - view.markers[ins.slot]) <= PICK_TOL
    if ins.skill == "place":
        return in_bin(view, i, ins.slot)
    if ins.skill in ("push", "pull"):
        dx = p[0] - view.initial_xy[i, 0]
        moved = dx >= L.PUSH_PULL_DIST if ins.skill == "push" else -dx >= L.PUSH_PULL_DIST
        lateral = abs(p[1] - view.initial_xy[i, 1]) <= L.PUSH_PULL_LATERAL_TOL
        return bool(moved and lateral and view.on_table(i))
    if ins.skill == "stack":
        a, b = (view.idx(c) for c in ins.base)
        if view.grasped[a] or view.grasped[b] or not (view.on_table(a) and view.on_table(b)):
            return False
        sep = np.linalg.norm(view.cube_pos[a, :2] - view.cube_pos[b, :2])
        mid = (view.cube_pos[a, :2] + view.cube_pos[b, :2]) / 2
        return bool(
            STACK_BASE_SEP[0] <= sep <= STACK_BASE_SEP[1]
            and np.linalg.norm(p[:2] - mid) <= STACK_XY_TOL
            and abs(p[2] - 3 * L.CUBE_HALF) <= STACK_Z_TOL
        )
    raise ValueError(f"unknown skill {ins.skill!r}")
