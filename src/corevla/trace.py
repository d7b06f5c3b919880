"""The execution trace T = {(o_t, a_t, q_t, p_t)} (paper, Methodology) and its truncation.

One frame per policy query: the observation the policy saw (with RGB-D frames for
synthesis), the executed action chunk, the arm configuration and the object poses, the
control step at which it was taken and the instruction in force.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from corevla.types import Observation, SceneState


@dataclass(frozen=True)
class TraceFrame:
    step: int  # control step of the query
    obs: Observation
    chunk: np.ndarray  # [H, A] the executed sample's action chunk
    scene: SceneState  # q_t and p_t
    tcp: np.ndarray  # [3] TCP position at the query
    prompt: str
    held: str | None = None  # object in the gripper at the query, if any
    score: float | None = None  # detector score s_t (Eq. 2); NaN: the task has no bank
    threshold: float | None = None  # tau_k at the query
    policy_step: int = -1  # policy control steps before the query (recovery motions excluded)

    @property
    def in_distribution(self) -> bool:
        """s_t <= tau_k, or not scored (no detector score recorded, or a task without a bank)."""
        return self.score is None or self.threshold is None or not self.score > self.threshold


@dataclass
class Trace:
    frames: list[TraceFrame] = field(default_factory=list)
    start: int = 0  # index of the most recent recovery endpoint (scan start for the anchor)

    def append(self, frame: TraceFrame) -> None:
        self.frames.append(frame)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> TraceFrame:
        return self.frames[i]

    def truncate(self, index: int) -> None:
        """Drop frames after the anchor ``index``; later recoveries chain from it."""
        if not 0 <= index < len(self.frames):
            raise IndexError(f"anchor index {index} outside the trace (0..{len(self.frames) - 1})")
        del self.frames[index + 1 :]
        self.start = index
