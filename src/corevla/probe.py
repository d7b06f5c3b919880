"""Probe-based minimal restoration (paper Sec. "Probe-Based Minimal Restoration", Eq. 7).

An object is *displaced* when its live pose deviates from its pose in the rejoin state c*
beyond (eps_pos_xy, eps_pos_z, eps_rot). The *forced set* F is always restored: objects
the new instruction references, objects within r_veto of a task entity, and objects in a
goal region. Every candidate subset S (F <= S <= displaced) is probed, in order of
increasing size, by a counterfactual rollout from a hybrid seed (objects in S at their
rejoin poses, all others live) and compared with the full-restore reference:

    d_arm(S) = 1/L sum_{t=1..L} || q^S_t - q^ref_t ||_2,  L = min(|tau_S|, |tau_ref|)   (Eq. 7)

The first S with d_arm(S) < epsilon is accepted; if none passes, or every probe's
synthesis fails, all displaced objects are restored.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from corevla.config import CoReConfig
from corevla.geometry import quat_angle
from corevla.synth.errors import SynthesisError
from corevla.types import ObjectPose


def is_displaced(live: ObjectPose, rejoin: ObjectPose, cfg: CoReConfig) -> bool:
    d = live.position - rejoin.position
    return bool(
        np.linalg.norm(d[:2]) > cfg.eps_pos_xy
        or abs(d[2]) > cfg.eps_pos_z
        or quat_angle(live.quaternion, rejoin.quaternion) > cfg.eps_rot
    )


def displaced_set(live: dict[str, ObjectPose], rejoin: dict[str, ObjectPose], cfg: CoReConfig) -> list[str]:
    return [n for n in rejoin if n in live and is_displaced(live[n], rejoin[n], cfg)]


def forced_set(
    displaced: list[str],
    referenced: tuple[str, ...],
    live: dict[str, ObjectPose],
    rejoin: dict[str, ObjectPose],
    task_entities: list[np.ndarray],
    goal_regions: list[np.ndarray],
    cfg: CoReConfig,
) -> set[str]:
    """F: displaced objects that are referenced, within r_veto of a task entity, or in a goal region.

    Task entities are the rejoin positions of the referenced objects plus ``task_entities``
    (CoRe passes none: the goal sites enter as ``goal_regions``, xy centres of radius
    ``goal_radius``). Distances use live poses.
    """
    entities = [rejoin[n].position for n in referenced if n in rejoin] + [np.asarray(e, float) for e in task_entities]
    forced = set()
    for n in displaced:
        p = live[n].position
        if n in referenced:
            forced.add(n)
        elif any(np.linalg.norm(p[:2] - np.asarray(e)[:2]) < cfg.r_veto for e in entities):
            forced.add(n)
        elif any(np.linalg.norm(p[:2] - np.asarray(g)[:2]) < cfg.goal_radius for g in goal_regions):
            forced.add(n)
    return forced


def candidate_subsets(displaced: list[str], forced: set[str]) -> Iterator[frozenset[str]]:
    """Subsets S with F <= S <= displaced, by increasing size (F alone first)."""
    rest = [n for n in displaced if n not in forced]
    for k in range(len(rest) + 1):
        for extra in combinations(rest, k):
            yield frozenset(forced) | frozenset(extra)


def arm_divergence(q_s: np.ndarray, q_ref: np.ndarray) -> float:
    """Eq. 7 over the comparable frames t = 1..L (joint space, arm joints). Frame 0 is the
    shared seed; with no comparable frame the probe certifies nothing (inf), unless
    neither rollout left the seed (0)."""
    L = min(len(q_s), len(q_ref)) - 1
    if L < 1:
        return 0.0 if len(q_s) <= 1 and len(q_ref) <= 1 else float("inf")
    return float(np.mean(np.linalg.norm(np.asarray(q_s)[1 : L + 1, :6] - np.asarray(q_ref)[1 : L + 1, :6], axis=1)))


@dataclass
class SubsetChoice:
    restore: list[str]  # S*
    displaced: list[str]
    forced: list[str]
    probes: list[dict] = field(default_factory=list)  # {subset, d_arm | error}
    reason: str = ""  # "probe" | "all-displaced: <why>" | "nothing displaced"


def select_subset(
    displaced: list[str],
    forced: set[str],
    reference: np.ndarray,
    probe: Callable[[frozenset[str]], np.ndarray],
    cfg: CoReConfig,
) -> SubsetChoice:
    """Accept the smallest probed S with d_arm(S) < epsilon (Eq. 7)."""
    choice = SubsetChoice(list(displaced), list(displaced), sorted(forced))
    if not displaced:
        choice.restore, choice.reason = [], "nothing displaced"
        return choice
    ok_probes = 0
    for S in candidate_subsets(displaced, forced):
        if S == frozenset(displaced):
            break  # the full restore is the reference itself
        try:
            q_s = probe(S)
        except SynthesisError as e:
            choice.probes.append(dict(subset=sorted(S), error=str(e)))
            continue
        ok_probes += 1
        d = arm_divergence(q_s, reference)
        choice.probes.append(dict(subset=sorted(S), d_arm=d))
        if d < cfg.subset_eps:
            choice.restore, choice.reason = sorted(S), "probe"
            return choice
    if not choice.probes:
        choice.reason = "all-displaced: every displaced object is forced"
    elif ok_probes == 0:
        choice.reason = "all-displaced: every probe's synthesis failed"
    else:
        choice.reason = "all-displaced: no subset passed"
    return choice
