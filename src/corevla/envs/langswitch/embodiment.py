"""LangSwitch's :class:`corevla.embodiment.Embodiment`: what CoRe needs from it, built only
from what a real robot has.

RGB-D + segmentation frames and calibration (``LangSwitchEnv.observe``), joint angles,
object poses, object geometry, the robot model (URDF + FK), the wrist-camera mount, the
instruction's task entities, and the motion-planned primitives. Nothing here reads the
simulator's renderer for synthesis.
"""

from __future__ import annotations

import numpy as np

from corevla.envs.langswitch import layout as L
from corevla.envs.langswitch.env import LangSwitchEnv
from corevla.envs.langswitch.instructions import Instruction, parse
from corevla.envs.langswitch.primitives import Primitives
from corevla.geometry import pose_matrix
from corevla.types import ObjectPose, Observation, SceneState


def langswitch_arm_model():
    """A new pinocchio model of the xArm6 + Robotiq (URDF, meshes) with its base where
    LangSwitch mounts it. Each user keeps its own: the model's FK buffers are not shared."""
    from corevla.synth.arm import ArmModel

    return ArmModel(base_pose=pose_matrix(np.array([L.ROBOT_BASE_X, 0.0, 0.0]), np.array([1.0, 0, 0, 0])))


class LangSwitchEmbodiment:
    """The xArm6 on the LangSwitch table (satisfies ``corevla.embodiment.Embodiment``)."""

    def __init__(self, env: LangSwitchEnv, prims: Primitives | None = None):
        self.env = env
        self.prims = prims or Primitives(env)
        self._arm = None

    # -------------------------------------------------------------- observation
    def observe(self) -> Observation:
        return self.env.observe(with_frames=True)

    def scene_state(self) -> SceneState:
        return self.env.scene_state()

    def gripper_opening(self) -> float:
        return self.env.gripper_opening()

    # -------------------------------------------------------------- geometry
    @property
    def objects(self) -> list[str]:
        return list(self.env.layout.colors)

    def half_extents(self) -> dict[str, np.ndarray]:
        return {c: np.full(3, L.CUBE_HALF) for c in self.objects}

    def object_poses(self) -> dict[str, ObjectPose]:
        return dict(self.env.scene_state().objects)

    def tcp(self) -> np.ndarray:
        return np.asarray(self.env.tcp_pose().p, dtype=np.float64)

    @property
    def arm_model(self):
        if self._arm is None:
            self._arm = langswitch_arm_model()
        return self._arm

    def tcp_of(self, q: np.ndarray) -> np.ndarray:
        """TCP position at a 7-D configuration (FK)."""
        return self.arm_model.tcp_pose(q)[:3, 3]

    # -------------------------------------------------------------- task
    def task_of(self, prompt: str) -> str:
        """Detection task k of an instruction: its skill."""
        return parse(prompt).skill

    def referenced(self, prompt: str) -> tuple[str, ...]:
        return parse(prompt).referenced_colors

    def goal_sites(self, prompt: str) -> list[np.ndarray]:
        """Goal regions of the instruction (xy centres): its marker or bin."""
        ins: Instruction = parse(prompt)
        view = self.env.view()
        if ins.skill == "pick":
            return [view.markers[ins.slot]]
        if ins.skill == "place":
            return [view.bins[ins.slot]]
        return []

    # -------------------------------------------------------------- synthesis
    def seg_labels(self, seg_ids: dict[str, int]):
        from corevla.synth.voxels import SegLabels

        return SegLabels.from_seg_ids(seg_ids, self.arm_model.link_names, self.objects)

    def make_synthesizer(self, obs):
        """A Synthesizer for this episode's cameras (exocentric base, egocentric wrist)."""
        from corevla.synth.arm import MANISKILL_HAND_CAMERA
        from corevla.synth.synthesizer import EgoCamera, Synthesizer

        wrist = obs.frames["wrist"]
        h, w = wrist.depth.shape
        ego = {"wrist": EgoCamera(MANISKILL_HAND_CAMERA, wrist.intrinsic, h, w)}
        return Synthesizer(self.objects, ["base"], ego, arm=self.arm_model)
