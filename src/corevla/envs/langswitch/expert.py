"""Scripted experts for the five LangSwitch skills (motion-planned with mplib).

An expert starts from whatever state the scene is in (so it can also act as an oracle
after an instruction switch): it first puts down a cube it holds that the instruction
does not want held, then runs its skill, re-checks the success predicate, and retries
the skill from the new state (at most ``attempts`` times). Afterwards it holds still.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from corevla.envs.langswitch import layout as L
from corevla.envs.langswitch.env import GRIPPER_OPEN, LangSwitchEnv
from corevla.envs.langswitch.instructions import Instruction
from corevla.envs.langswitch.planner import Actions, Planner, PlanningError
from corevla.envs.langswitch.primitives import Primitives, _yaw_of
from corevla.envs.langswitch.skills import push_pull_goal_x

BASE_GAP = 0.008  # gap between the two base cubes of a pyramid
# Where a pyramid's second base goes (``pyramid_face_hint``): "towards", the anchor's face the
# mover looks at from where it is now (the default); "robot", always the anchor's face towards
# the robot (world -x). With cube yaws in +-45 degrees that face is unique, so the spot is a
# continuous function of the anchor's pose alone, whatever path the mover takes.
PYRAMID_FACES = ("towards", "robot")


def pyramid_face_hint(rule: str) -> np.ndarray | None:
    """The ``face_hint`` of a :data:`PYRAMID_FACES` rule (None: the face towards the mover)."""
    if rule not in PYRAMID_FACES:
        raise ValueError(f"unknown pyramid face rule {rule!r}; valid: {', '.join(PYRAMID_FACES)}")
    return None if rule == "towards" else np.array([-1.0, 0.0])


class ScriptedExpert:
    """Iterator of 7-D actions that accomplishes ``instruction`` from the current state."""

    def __init__(self, env: LangSwitchEnv, instruction: Instruction, planner: Planner | None = None, attempts: int = 3,
                 face_hint: np.ndarray | None = None):
        """``face_hint``: a world xy direction; a pyramid's second base then goes on the
        anchor's face closest to it rather than the face towards the mover (fork snippets,
        demos.py, give every fork of one rollout the :meth:`base_face` of its reset scene,
        so that their labels agree where the second base goes)."""
        self.env = env
        self.ins = instruction
        self.face_hint = None if face_hint is None else np.asarray(face_hint, dtype=np.float64)
        self.prims = Primitives(env, planner)
        self.attempts = attempts
        self.failures: list[str] = []
        self._gen = self._run()

    def __iter__(self) -> Iterator[np.ndarray]:
        return self

    def __next__(self) -> np.ndarray:
        return next(self._gen)

    # ---------------------------------------------------------------- driver
    def _run(self) -> Actions:
        for _ in range(self.attempts):
            if self.env.success(self.ins):
                break
            try:
                yield from getattr(self, f"_{self.ins.skill}")()
            except PlanningError as e:
                self.failures.append(str(e))
                yield from self.prims.pl.hold(2, self.prims.gripper_cmd())
        while True:
            yield from self.prims.pl.hold(1, self.prims.gripper_cmd())

    def _drop_unwanted(self, keep: str | None) -> Actions:
        held = self.prims.holding()
        if held is not None and held != keep:
            yield from self._set_aside(held)

    def _set_aside(self, color: str, spot: np.ndarray | None = None) -> Actions:
        """Put a cube (held or not) on a free spot of the table (default: the freest one)."""
        spot = self._free_spot(exclude=color) if spot is None else spot
        res = yield from self.prims.pick_and_place(color, np.array([*spot, L.CUBE_HALF]), retries=1)
        if not res.ok:
            self.failures.append(res.reason)

    # ---------------------------------------------------------------- skills
    def _pick(self) -> Actions:
        ins = self.ins
        yield from self._drop_unwanted(ins.color)
        marker = self.env.view().markers[ins.slot]
        res = yield from self.prims.pick_and_place(ins.color, np.array([*marker, L.CUBE_HALF]), retries=0)
        if not res.ok:
            self.failures.append(res.reason)

    def _place(self) -> Actions:
        ins = self.ins
        yield from self._drop_unwanted(ins.color)
        center = self.env.view().bins[ins.slot]
        target = np.array([*center, L.BIN_WALL + L.CUBE_HALF + 0.03])  # released above the floor
        if self.prims.holding() != ins.color:
            ok = yield from self.prims.grasp(ins.color)
            if not ok:
                self.failures.append("grasp failed")
                yield from self.prims.pl.gripper(GRIPPER_OPEN, 8)
                return
        yield from self.prims.release_at(ins.color, target, drop=0.0)

    def _push(self) -> Actions:
        yield from self._push_pull("push")

    def _pull(self) -> Actions:
        yield from self._push_pull("pull")

    def _push_pull(self, skill: str) -> Actions:
        ins = self.ins
        view = self.env.view()
        i = view.idx(ins.color)
        yield from self._drop_unwanted(ins.color)
        if self.prims.holding() == ins.color or not view.on_table(i):
            # back on the table where it started (if free), so the push/pull goal is reachable
            home = view.initial_xy[i]
            others = [view.cube_pos[j, :2] for j in range(len(view.colors)) if j != i]
            free = all(np.linalg.norm(home - o) > 0.06 for o in others)
            yield from self._set_aside(ins.color, home if free else None)
        view = self.env.view()
        sign = 1.0 if skill == "push" else -1.0
        goal_x = push_pull_goal_x(view, i, skill) + sign * 0.015
        yield from self.prims.push_along_x(ins.color, goal_x, lateral_y=float(view.initial_xy[i, 1]))

    def _stack(self) -> Actions:
        ins = self.ins
        top, (a, b) = ins.color, ins.base
        # From a clean start base b moves beside base a. A base cube already in hand while the
        # bases are apart moves beside the other one instead (no set-aside and re-grasp): the
        # expert continues what a policy it takes over from has started.
        mover, anchor = b, a
        held = self.prims.holding()
        if held in (a, b) and not self._bases_adjacent(a, b):
            mover, anchor = held, (b if held == a else a)
        yield from self._drop_unwanted(mover)
        # 1) take apart anything stacked: every cube off the table is set aside, top first
        view = self.env.view()
        for i in np.argsort(-view.cube_pos[:, 2]):
            c = view.colors[i]
            if c != self.prims.holding() and not self.env.view().on_table(i):
                yield from self._set_aside(c)
        # 2) put the mover beside the anchor base (same yaw, gap BASE_GAP)
        if not self._bases_adjacent(a, b):
            hint = None if self.face_hint is None else (self.face_hint if mover == b else -self.face_hint)
            target, axis = self._beside(anchor, mover, hint)
            # fingers across the base line, so opening them does not touch the anchor
            perp = np.array([-axis[1], axis[0]])
            res = yield from self.prims.pick_and_place(mover, target, closing=perp, retries=1, eps_verify=0.01)
            if not res.ok:
                self.failures.append(res.reason)
        # 3) top cube over the midpoint, aligned with the base line
        view = self.env.view()
        mid = (view.cube_pos[view.idx(a)] + view.cube_pos[view.idx(b)]) / 2
        line = view.cube_pos[view.idx(b), :2] - view.cube_pos[view.idx(a), :2]
        target = np.array([mid[0], mid[1], 3 * L.CUBE_HALF + 0.006])
        # fingers along the base line: they open above the two base cubes, not beside them
        res = yield from self.prims.pick_and_place(top, target, closing=line, retries=0, eps_verify=0.02)
        if not res.ok:
            self.failures.append(res.reason)

    # --------------------------------------------------------------- helpers
    def _bases_adjacent(self, a: str, b: str) -> bool:
        view = self.env.view()
        sep = np.linalg.norm(view.cube_pos[view.idx(a), :2] - view.cube_pos[view.idx(b), :2])
        return bool(2 * L.CUBE_HALF <= sep <= 2 * L.CUBE_HALF + 0.012)

    def base_face(self) -> np.ndarray:
        """The world xy direction from base a to where base b would go now (a pyramid)."""
        a, b = self.ins.base
        return self._beside(a, b, self.face_hint)[1]

    def _beside(self, anchor: str, mover: str, hint: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The spot next to ``anchor`` on its face towards ``mover`` (where the mover is now,
        on the table or in the hand), and that face's normal. Preferred in this order: a
        spot no farther from the robot than the spawn region (a top cube placed farther out
        makes the planner swing the arm round), clear of the other cubes, on the face the
        mover looks at (its normal closest to the anchor-to-mover direction). The choice
        depends only on what both cameras show, and the carry is the shortest one. With
        ``hint``, the face whose normal is closest to ``hint`` comes third instead."""
        view = self.env.view()
        p = view.cube_pos[view.idx(anchor)]
        yaw = _yaw_of(view.cube_quat[view.idx(anchor)])
        d = 2 * L.CUBE_HALF + BASE_GAP
        towards = view.cube_pos[view.idx(mover), :2] - p[:2] if hint is None else hint
        towards = towards / max(float(np.linalg.norm(towards)), 1e-9)
        axes = [np.array([np.cos(yaw + k * np.pi / 2), np.sin(yaw + k * np.pi / 2)]) for k in range(4)]
        others = [view.cube_pos[view.idx(c), :2] for c in view.colors if c not in (anchor, mover)]

        def score(ax):
            spot = p[:2] + d * ax
            clear = min([np.linalg.norm(spot - o) for o in others] + [1.0])
            inside = abs(spot[1]) < 0.2 and -0.16 < spot[0] < L.SPAWN_X[1]
            return (inside, clear > 0.065, float(ax @ towards))

        ax = max(axes, key=score)
        return np.array([*(p[:2] + d * ax), L.CUBE_HALF]), ax

    def _free_spot(self, exclude: str, min_clear: float = 0.08) -> np.ndarray:
        """A table spot in the spawn region clear of the other cubes: the nearest one to the
        cube with >= ``min_clear`` clearance (short, straight motions), else the freest."""
        view = self.env.view()
        here = view.cube_pos[view.idx(exclude), :2]
        others = [view.cube_pos[i, :2] for i, c in enumerate(view.colors) if c != exclude]
        spots = [np.array([x, y]) for x in np.linspace(L.SPAWN_X[0], L.SPAWN_X[1], 8)
                 for y in np.linspace(L.SPAWN_Y[0], L.SPAWN_Y[1], 11)]
        clear = [min(np.linalg.norm(sp - o) for o in others) for sp in spots]
        ok = [sp for sp, c in zip(spots, clear) if c >= min_clear]
        if ok:
            return min(ok, key=lambda sp: float(np.linalg.norm(sp - here)))
        return spots[int(np.argmax(clear))]
