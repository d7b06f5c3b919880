"""Physical realignment and handoff (paper Sec. "Physical Rearrangement and Handoff").

Only this stage moves the robot: a held object the probe deems irrelevant is put down in
place (not counted as a restoration), each object of S* is returned to its rejoin pose by
motion-planned pick-and-place in top-first height order (verified within eps_verify,
one retry, at most ``restore_cap_per_object`` per episode; an object waits for any object
that rests on it, sits where it is to go, or supports its rejoin pose, and a displaced
object outside S* sitting where S* is to go is restored as well), unrecoverable cases become a
structured intervention request (an object of S* still held after its restore failed or
was capped is put down in place), and the arm is moved to the rejoin configuration q*
(three segments plus a gripper ramp). The result is a generator of actions, so the
episode loop executes (and counts) every physical step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from corevla.config import CoReConfig
from corevla.embodiment import Realigner
from corevla.geometry import quat_to_matrix
from corevla.types import ObjectPose

# Grown footprint (m) when deciding which object must be moved before another is placed:
# the placing fingers need room beside the cube, and placements land within a few mm.
RESTORE_MARGIN = 0.005


@dataclass
class RealignResult:
    restored: list[str] = field(default_factory=list)  # objects verified at their rejoin pose
    put_down: list[str] = field(default_factory=list)
    cleared: list[str] = field(default_factory=list)  # outside S*, restored because they occupied a rejoin pose of S*
    interventions: list[dict] = field(default_factory=list)  # structured intervention requests
    arm_ok: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


def footprints_overlap(
    a: ObjectPose, ha: np.ndarray, b: ObjectPose, hb: np.ndarray, margin: float = 0.0, heights: bool = True
) -> bool:
    """Whether two upright boxes (centre, yaw, half extents) overlap, each grown by ``margin``
    in xy: no edge normal of either footprint separates them, and (``heights``) their height
    ranges overlap."""
    if heights and abs(float(a.position[2] - b.position[2])) >= float(ha[2] + hb[2]) - 1e-3:
        return False
    axes_a = quat_to_matrix(a.quaternion)[:2, :2].T  # rows: the box's x and y axes in the plane
    axes_b = quat_to_matrix(b.quaternion)[:2, :2].T
    d = np.asarray(b.position[:2] - a.position[:2], dtype=np.float64)
    for axis in (*axes_a, *axes_b):
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        ra = sum(abs(float(axis @ u)) * h for u, h in zip(axes_a, ha[:2] + margin))
        rb = sum(abs(float(axis @ u)) * h for u, h in zip(axes_b, hb[:2] + margin))
        if abs(float(axis @ d)) >= ra + rb:
            return False
    return True


def restoration_order(
    subset: list[str],
    live: dict[str, ObjectPose],
    rejoin: dict[str, ObjectPose] | None = None,
    half_extents: dict[str, np.ndarray] | None = None,
) -> list[str]:
    """Top-first (highest live object first: a cube on another is lifted off before it).

    Given the rejoin poses and half extents, no object goes before the ones it waits for:
    an object resting on it, an object now sitting where its rejoin pose is (else it would
    be placed on top of that one), and the object its rejoin pose rests on. A cycle falls
    back to the highest object left."""
    left = sorted(subset, key=lambda n: -float(live[n].position[2]))
    if rejoin is None or half_extents is None:
        return left

    def waits_for(a: str, b: str) -> bool:
        ha, hb = np.asarray(half_extents[a], float), np.asarray(half_extents[b], float)
        blocked = footprints_overlap(rejoin[a], ha, live[b], hb, RESTORE_MARGIN)
        under = float(live[b].position[2] - live[a].position[2]) > 0.5 * float(ha[2] + hb[2]) and footprints_overlap(
            live[a], ha, live[b], hb, heights=False)
        above = float(rejoin[a].position[2] - rejoin[b].position[2]) > 0.5 * float(ha[2] + hb[2])
        return blocked or under or (above and footprints_overlap(rejoin[a], ha, rejoin[b], hb, heights=False))

    order: list[str] = []
    while left:
        free = [a for a in left if not any(waits_for(a, b) for b in left if b != a)]
        order.append((free or left)[0])
        left.remove(order[-1])
    return order


def blockers(
    subset: list[str], live: dict[str, ObjectPose], rejoin: dict[str, ObjectPose], half_extents: dict[str, np.ndarray]
) -> list[str]:
    """Objects outside ``subset``, away from their own rejoin pose, that sit where an object
    of ``subset`` is to be placed: realignment restores them too, or the placement fails.

    "Away" is more than ``RESTORE_MARGIN``, not the probe's ``displaced_set`` test (3 cm in
    xy): a cube 2 cm off its own spot can already stand on a neighbour's."""
    out = []
    for b in rejoin:
        if b in subset or b not in live or np.linalg.norm(live[b].position - rejoin[b].position) < RESTORE_MARGIN:
            continue
        if any(footprints_overlap(rejoin[a], np.asarray(half_extents[a], float), live[b], np.asarray(half_extents[b], float))
               for a in subset):
            out.append(b)
    return out


def _put_down(prims: Realigner, held: str, res: RealignResult):
    """Put the held object down in place, recorded in ``res`` (an intervention if it fails)."""
    r = yield from prims.put_down()
    if r.ok:
        res.put_down.append(held)
    else:
        res.interventions.append(dict(kind="put_down", object=held, reason=r.reason))


def realign(
    prims: Realigner,
    subset: list[str],
    rejoin: dict[str, ObjectPose],
    q_star: np.ndarray,
    cfg: CoReConfig,
    restore_counts: dict[str, int],
    half_extents: dict[str, np.ndarray] | None = None,
):
    """Generator of actions; its return value is a :class:`RealignResult`.

    ``prims`` is the embodiment's primitives (:class:`corevla.embodiment.Realigner`:
    ``holding``, ``object_poses``, ``put_down``, ``pick_and_place``, ``move_arm``; LangSwitch's
    are ``envs/langswitch/primitives.py``). With
    ``half_extents`` the order follows :func:`restoration_order`'s footprint rules and an
    object outside ``subset`` that occupies one of its rejoin poses (:func:`blockers`) is
    restored too, recorded in ``cleared``.
    """
    res = RealignResult()
    held = prims.holding()
    if held is not None and held not in subset:
        yield from _put_down(prims, held, res)
    live = prims.object_poses()
    todo = list(subset)
    if half_extents is not None:
        res.cleared = blockers(todo, live, rejoin, half_extents)
        todo += res.cleared
    for name in restoration_order(todo, live, rejoin, half_extents):
        if restore_counts.get(name, 0) >= cfg.restore_cap_per_object:
            res.interventions.append(dict(kind="restore_cap", object=name, reason="restore cap reached for this episode"))
            continue
        target = rejoin[name]
        closing = quat_to_matrix(target.quaternion)[:, 0]
        r = yield from prims.pick_and_place(name, target.position, closing=closing, eps_verify=cfg.eps_verify, retries=1)
        if getattr(r, "attempts", 1) > 0:  # a target refused before any motion does not use up the cap
            restore_counts[name] = restore_counts.get(name, 0) + 1
        if r.ok:
            res.restored.append(name)
        else:
            res.interventions.append(dict(kind="restore", object=name, reason=r.reason, attempts=r.attempts))
    held = prims.holding()
    if held is not None:  # an object of S* whose restore was capped or failed in the gripper
        yield from _put_down(prims, held, res)
    r = yield from prims.move_arm(np.asarray(q_star)[:6], gripper=float(q_star[6]), ramp_steps=cfg.gripper_ramp_steps)
    res.arm_ok = bool(r.ok)
    if not r.ok:
        res.interventions.append(dict(kind="move_arm", reason=r.reason))
    return res
