"""Phase-aware recovery anchoring (paper Sec. "Phase-Aware Recovery Anchoring", Eq. 3-5).

Scanning the trace forward from the most recent recovery endpoint, each gated frame t is
scored by the divergence of the chunks predicted under the old and the new instruction
(one forward pass each, identical noise):

    d_{t,j} = || (a^l_{t,j} - a^l'_{t,j}) / sigma ||_2            (Eq. 3)
    d_t     = d_{t,0}                           if l != l'         (Eq. 4)
              || q^clean_t - q^trace_t ||_2     if l == l'

The first gated frame with d_t > delta is the divergence onset; the anchor is refined
inside the chunk executed from the last sub-threshold frame t':

    h* = min { h : 1/(h+1) sum_{j<=h} d_{t',j} > delta }          (Eq. 5)

and the anchor arm is advanced h* control steps from t' by forward-kinematic integration
of that chunk (absolute joint targets: the configuration after h steps is the h-th
target), inheriting t''s static pre-interaction scene.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from corevla.geometry import box_surface_distance
from corevla.policy.protocol import Policy
from corevla.trace import Trace, TraceFrame
from corevla.types import SceneState

SETTLE_TOL = 0.003  # m: an object moved less than this between two queries has settled
ANCHOR_CLEARANCE = 0.04  # m: TCP to every movable object's surface (LS; the paper fixes 0.08 for LB)


@dataclass(frozen=True)
class Anchor:
    index: int  # trace index t' of the frame the anchor derives from
    h_star: int  # control steps advanced inside t''s chunk (Eq. 5)
    q: np.ndarray  # [7] anchor arm configuration: 6 joints + gripper
    scene: SceneState  # the static scene of frame t'
    kind: str  # "onset" | "start" | "fallback"
    divergence: dict[int, float] = field(default_factory=dict)  # trace index -> d_t


def step_divergence(a_old: np.ndarray, a_new: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Eq. 3 for every step j of the chunk: [H]."""
    sigma = np.maximum(np.asarray(sigma, dtype=np.float64), 1e-6)
    return np.linalg.norm((np.asarray(a_old) - np.asarray(a_new)) / sigma, axis=-1)


def refine_h_star(d_steps: np.ndarray, delta: float, executed: int) -> int:
    """Eq. 5: first control step whose running mean of d_{t',j} crosses delta (else N)."""
    d = np.asarray(d_steps[:executed], dtype=np.float64)
    running = np.cumsum(d) / np.arange(1, len(d) + 1)
    above = np.nonzero(running > delta)[0]
    return int(above[0]) if len(above) else int(executed)


def integrate_chunk(q0: np.ndarray, chunk: np.ndarray, h: int) -> np.ndarray:
    """Arm configuration after executing ``h`` steps of an absolute joint-target chunk."""
    if h <= 0:
        return np.asarray(q0, dtype=np.float64).copy()
    return np.asarray(chunk[h - 1], dtype=np.float64).copy()


def _q7(f: TraceFrame) -> np.ndarray:
    """The frame's recorded configuration: six arm joints and the gripper command."""
    return np.concatenate([f.scene.qpos[:6], [f.obs.state[6]]])


def clean_divergence(frame: TraceFrame, clean: np.ndarray, n_exec: int,
                     tcp_of: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """Eq. 4, second case, for every step j of the frame's chunk: [N]. Step 0 is the
    recorded configuration, step j the chunk's j-th target; the clean path is padded with
    its last row where the clean rollout ended earlier."""
    clean = np.asarray(clean, dtype=np.float64)
    q0 = _q7(frame)
    out = np.empty(n_exec)
    for j in range(n_exec):
        q = integrate_chunk(q0, frame.chunk, j)
        c = clean[min(j, len(clean) - 1)]
        out[j] = (np.linalg.norm(tcp_of(c) - tcp_of(q)) if tcp_of is not None
                  else np.linalg.norm(c[:6] - q[:6]))
    return out


def clearance(tcp: np.ndarray, scene: SceneState, half_extents: dict[str, np.ndarray]) -> float:
    """Smallest TCP distance to a movable object's surface."""
    return min(
        (box_surface_distance(tcp, o.position, o.quaternion, half_extents[n]) for n, o in scene.objects.items()),
        default=np.inf,
    )


def settled(frame: TraceFrame, prev: TraceFrame | None, tol: float = SETTLE_TOL) -> bool:
    if prev is None:
        return True
    return all(
        np.linalg.norm(o.position - prev.scene.objects[n].position) < tol for n, o in frame.scene.objects.items()
    )


def passes_gates(frame: TraceFrame, prev: TraceFrame | None, half_extents: dict, min_clearance: float) -> bool:
    """Phase-aware gates: objects settled, nothing held, gripper clear of every object."""
    return frame.held is None and settled(frame, prev) and clearance(frame.tcp, frame.scene, half_extents) > min_clearance


def find_anchor(
    trace: Trace,
    policy: Policy,
    old_prompt: str,
    new_prompt: str,
    sigma: np.ndarray,
    half_extents: dict[str, np.ndarray],
    delta: float,
    noise_seed: int,
    clean_under_new: Callable[[TraceFrame], bool] | None = None,
    clean_path: Callable[[TraceFrame], np.ndarray] | None = None,
    tcp_of: Callable[[np.ndarray], np.ndarray] | None = None,
    clean_displaced: Callable[[TraceFrame], bool] | None = None,
    min_clearance: float = ANCHOR_CLEARANCE,
    tcp_at: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Anchor:
    """Scan ``trace`` from ``trace.start`` for the divergence onset and return the anchor.

    Same-instruction case of Eq. 4: ``clean_path(frame)`` gives the configurations [N, 7]
    a clean rollout has at that frame's query and the N - 1 control steps after it;
    d_{t,j} compares them with the recorded configuration (j = 0) and the executed chunk
    (j > 0), in joint space, or, with ``tcp_of`` (FK to the TCP), in task space as the
    paper does on LIBERO (delta then in metres). ``clean_displaced(frame)``, when given,
    also marks a frame as diverged when its objects are displaced from the clean
    rollout's (an Object Displace or a dropped cube leaves the arm on its clean path
    while the scene is not). ``clean_under_new(frame)`` decides the fallback: the most
    recent gated frame whose short rollout under the new instruction stays in
    distribution; frames the detector scored above tau_k are passed over. ``tcp_at``
    (FK of a 7-D configuration to the TCP), when given, gates the refined anchor as the
    frames are gated: h* is pulled back along the chunk until the TCP clears every object
    by ``min_clearance``.
    """
    if len(trace) == 0:
        raise ValueError("cannot anchor on an empty trace")
    n_exec = policy.metadata.executed_steps
    same = old_prompt == new_prompt
    div: dict[int, float] = {}
    steps: dict[int, np.ndarray] = {}
    last_sub: int | None = None
    gated: list[int] = []
    for i in range(trace.start, len(trace)):
        f = trace[i]
        prev = trace[i - 1] if i > trace.start else None  # after a handoff: the anchor frame (docs/core.md)
        if not passes_gates(f, prev, half_extents, min_clearance):
            continue
        gated.append(i)
        if same:
            if clean_path is None:
                raise ValueError("an unchanged instruction needs a clean rollout, clean_path (Eq. 4, second case)")
            d_steps = clean_divergence(f, clean_path(f), n_exec, tcp_of)
            d_t = float(d_steps[0])
            if clean_displaced is not None and clean_displaced(f):
                d_t = float("inf")
        else:
            seed = int(noise_seed) * 10_007 + i
            a_old = policy.infer(f.obs, old_prompt, 1, noise=seed).actions[0]
            a_new = policy.infer(f.obs, new_prompt, 1, noise=seed).actions[0]
            d_steps = step_divergence(a_old, a_new, sigma)
            d_t = float(d_steps[0])
        div[i], steps[i] = d_t, d_steps
        if d_t > delta:
            if last_sub is None:  # diverged from the first admissible frame on
                return _anchor_at(trace, i, 0, "start", div)
            h = refine_h_star(steps[last_sub], delta, n_exec)
            if tcp_at is not None:
                h = _clear_h(trace[last_sub], h, tcp_at, half_extents, min_clearance)
            return _anchor_at(trace, last_sub, h, "onset", div)
        last_sub = i
    # no onset: the most recent in-distribution frame whose short rollout under l' stays clean
    for i in reversed(gated):
        if trace[i].in_distribution and (clean_under_new is None or clean_under_new(trace[i])):
            return _anchor_at(trace, i, 0, "fallback", div)
    return _anchor_at(trace, gated[-1] if gated else trace.start, 0, "fallback", div)


def _clear_h(f: TraceFrame, h: int, tcp_at, half_extents: dict, min_clearance: float) -> int:
    """The largest h' <= h whose integrated configuration keeps the TCP ``min_clearance`` from
    every object of the frame's scene (h' = 0 is the gated frame itself)."""
    while h > 0 and clearance(tcp_at(integrate_chunk(_q7(f), f.chunk, h)), f.scene, half_extents) <= min_clearance:
        h -= 1
    return h


def _anchor_at(trace: Trace, index: int, h: int, kind: str, div: dict[int, float]) -> Anchor:
    f = trace[index]
    q7 = _q7(f)
    q = integrate_chunk(q7, f.chunk, h) if h > 0 else q7
    return Anchor(index=index, h_star=h, q=q, scene=f.scene, kind=kind, divergence=div)
