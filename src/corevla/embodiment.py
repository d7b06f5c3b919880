"""What CoRe needs from a robot and its scene: the ``Embodiment`` protocol.

Algorithm A1 (``core.py``) is written against this protocol, not against a simulator, so
that the same loop wraps any frozen Policy on any robot that offers what a real one has:
segmented RGB-D frames with calibration, joint angles, object poses and extents, a robot
model with forward kinematics, the instruction's task entities, and motion-planned
primitives for physical realignment. LangSwitch's implementation is
``corevla.envs.langswitch.embodiment.LangSwitchEmbodiment``; ``CoReController`` takes a
factory ``env -> Embodiment`` (``embodiment=``) for another one.

Nothing here may read a simulator's renderer for synthesis: the synthesizer that
``make_synthesizer`` returns is fed only the frames ``observe`` gives (paper, App.
"Observation Synthesis Details").
"""

from __future__ import annotations

from collections.abc import Generator
from typing import Any, Protocol, runtime_checkable

import numpy as np

from corevla.types import ObjectPose, Observation, SceneState


class PrimitiveOutcome(Protocol):
    """The ``return`` value of a primitive: ``ok``, and if not, a ``reason`` for the
    structured intervention request (``attempts`` where a primitive retries)."""

    ok: bool
    reason: str
    attempts: int


Actions = Generator[np.ndarray, None, PrimitiveOutcome]  # a primitive: yields actions, returns its outcome


@runtime_checkable
class Realigner(Protocol):
    """Motion-planned primitives of physical realignment (paper Sec. "Physical
    Rearrangement and Handoff"); each is a generator of actions whose ``return`` value is a
    :class:`PrimitiveOutcome`, so the episode loop executes and counts every physical step."""

    def holding(self) -> str | None:
        """The object in the gripper, or None."""

    def object_poses(self) -> dict[str, ObjectPose]:
        """The live pose of every movable object."""

    def put_down(self) -> Actions:
        """Put the held object down in place (not counted as a restoration)."""

    def put_down_pose(self) -> ObjectPose | None:
        """Where ``put_down`` would leave the held object (None: nothing held). The probes'
        hybrid seed (Eq. 7) places a held object outside S there, as realignment will."""

    def pick_and_place(self, name: str, position: np.ndarray, closing: np.ndarray | None = None,
                       eps_verify: float = 0.03, retries: int = 1) -> Actions:
        """Move object ``name`` to ``position`` (finger axis ``closing`` at release),
        verified within ``eps_verify`` m, with ``retries`` more tries."""

    def move_arm(self, q_target: np.ndarray, gripper: float, ramp_steps: int = 20) -> Actions:
        """Move the arm to joint configuration ``q_target``, then ramp the gripper."""


@runtime_checkable
class Embodiment(Protocol):
    """The robot and scene one CoRe episode runs on."""

    prims: Realigner
    objects: list[str]  # the movable objects' names, as in ``object_poses``

    # observation and state (the trace's o_t, q_t, p_t)
    def observe(self) -> Observation:
        """The policy's observation with every camera's RGB-D, segmentation and calibration."""

    def scene_state(self) -> SceneState:
        """Joint positions and object poses now."""

    def gripper_opening(self) -> float:
        """The gripper command that holds its present opening (the 7th joint of q)."""

    def object_poses(self) -> dict[str, ObjectPose]:
        """The live pose of every movable object."""

    def half_extents(self) -> dict[str, np.ndarray]:
        """Each object's box half extents (m): contact tests (Eq. 6) and footprints."""

    def tcp(self) -> np.ndarray:
        """The tool-centre point's position now (world frame, m)."""

    def tcp_of(self, q: np.ndarray) -> np.ndarray:
        """The TCP position at a 7-D configuration, by forward kinematics."""

    # the instruction's task
    def task_of(self, prompt: str) -> str:
        """Detection task k of an instruction (the bank's key)."""

    def referenced(self, prompt: str) -> tuple[str, ...]:
        """The objects the instruction names (the forced set, Eq. 7)."""

    def goal_sites(self, prompt: str) -> list[np.ndarray]:
        """The instruction's goal regions (xy centres; the forced set, Eq. 7)."""

    # synthesis
    def seg_labels(self, seg_ids: dict[str, int]) -> Any:
        """Segmentation ids to arm links / objects / background (``synth.voxels.SegLabels``)."""

    def make_synthesizer(self, obs: Observation) -> Any:
        """A ``synth.synthesizer.Synthesizer`` for this robot's cameras."""


def missing_members(obj: object, protocol: type = Embodiment) -> list[str]:
    """The members of ``protocol`` (its annotated attributes and public methods) that ``obj`` lacks."""
    names = [*protocol.__annotations__, *(k for k, v in vars(protocol).items() if callable(v) and not k.startswith("_"))]
    return sorted(n for n in dict.fromkeys(names) if not hasattr(obj, n))
