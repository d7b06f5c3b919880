"""The observation-synthesis facade: ``Synth(q, p)`` of the paper's Eq. (6).

:class:`Synthesizer` owns the voxel stores and their asynchronous capture, the FK arm
renderer and the inpainter. ``capture`` feeds real segmented RGB-D frames (never
blocking), ``set_anchor`` fixes the real frames the exocentric views edit, and
``synthesize(q, object_poses, held)`` returns one RGB image per camera for the imagined
state (``held``: a :class:`HeldObject`, or an object name whose grasp offset was recorded
by :meth:`set_grasp` or, failing that, is its anchor offset from the TCP), with :meth:`proprioception` giving the matching imagined joint state (joint
positions from FK, zero velocities). Any failure raises :class:`SynthesisError`; a
ground-truth frame is never substituted.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from corevla.synth.arm import ArmModel, ArmRenderer, WristMount
from corevla.synth.background import BackgroundRenderer
from corevla.synth.ego import AnchorLayer, synthesize_ego
from corevla.synth.errors import SynthesisError, SynthesisInputError
from corevla.synth.exo import ExoAnchor, synthesize_exo
from corevla.synth.inpaint import Inpainter
from corevla.synth.voxels import SceneStores, SegLabels, VoxelCapture, check_frame
from corevla.types import CameraFrame, Observation, ObjectPose


@dataclass(frozen=True)
class EgoCamera:
    """A wrist camera: FK mount plus intrinsics and image size."""

    mount: WristMount
    intrinsic: np.ndarray
    height: int
    width: int


@dataclass(frozen=True)
class HeldObject:
    """An object held by the imagined gripper: its pose relative to the TCP."""

    name: str
    tcp_from_object: np.ndarray  # 4x4


@dataclass(frozen=True)
class Proprioception:
    """Imagined proprioception consistent with the imagined pose (App. "Arm rendering")."""

    qpos: np.ndarray  # full articulation qpos from the imagined joint command
    qvel: np.ndarray  # zeros
    tcp_pose: np.ndarray  # 4x4 world-from-TCP by FK
    state: np.ndarray  # [7] arm joints + gripper opening (outer-knuckle angle)


@dataclass
class SynthesisStats:
    hole_fraction: dict[str, float] = field(default_factory=dict)
    backend: dict[str, str | None] = field(default_factory=dict)
    # camera -> [H,W] int16 synthesized silhouettes: index into ``Synthesizer.objects``,
    # -2 arm, -1 anything else (corevla.synth.exo.OWNER_*)
    owner: dict[str, np.ndarray] = field(default_factory=dict)
    # camera -> [H,W] bool: the pixels no store covered, filled by the inpainter
    holes: dict[str, np.ndarray] = field(default_factory=dict)


def _as_matrix(p) -> np.ndarray:
    if isinstance(p, ObjectPose):
        return p.matrix()
    m = np.asarray(p, np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise SynthesisInputError(f"object pose must be an ObjectPose or a finite 4x4 matrix, got {m.shape}")
    return m


def _rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    r = a[:3, :3].T @ b[:3, :3]
    return float(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


class Synthesizer:
    """Synthesize the exocentric and egocentric views of an imagined state (q, p)."""

    def __init__(
        self,
        objects: list[str],
        exo_cameras: list[str],
        ego_cameras: dict[str, EgoCamera],
        arm: ArmModel | None = None,
        inpainter: Inpainter | None = None,
        max_hole_fraction: float = 0.5,
        displaced_pos_tol: float = 1e-3,
        displaced_rot_tol: float = 1e-2,
        ego_anchor_layer: bool | None = None,
    ):
        overlap = set(exo_cameras) & set(ego_cameras)
        if overlap:
            raise SynthesisInputError(f"cameras {sorted(overlap)} are listed as both exocentric and egocentric")
        self.objects = list(objects)
        self.exo_cameras = list(exo_cameras)
        self.ego_cameras = dict(ego_cameras)
        self.arm_model = arm or ArmModel()
        self.arm = ArmRenderer(self.arm_model)
        self.inpainter = inpainter or Inpainter()
        self.stores = SceneStores(self.objects)
        self.capture_worker = VoxelCapture(self.stores)
        self.background = BackgroundRenderer(self.stores.background)
        self.max_hole_fraction = float(max_hole_fraction)
        self.pos_tol, self.rot_tol = float(displaced_pos_tol), float(displaced_rot_tol)
        if ego_anchor_layer is None:  # off unless COREVLA_EGO_ANCHOR_LAYER=1 (for benchmarks)
            ego_anchor_layer = os.environ.get("COREVLA_EGO_ANCHOR_LAYER", "0") == "1"
        self.ego_anchor_layer = bool(ego_anchor_layer)
        self._ego_layers: dict[str, AnchorLayer] = {}
        self._anchor: dict[str, ExoAnchor] = {}
        self._anchor_poses: dict[str, np.ndarray] = {}
        self._anchor_q: np.ndarray | None = None
        self._grasps: dict[str, np.ndarray] = {}
        self.last_stats = SynthesisStats()

    # ------------------------------------------------------------------ capture
    def capture(self, frames: dict[str, CameraFrame], labels: dict[str, SegLabels], object_poses: dict) -> None:
        """Queue one tick of real frames for asynchronous fusion (returns immediately)."""
        self.capture_worker.submit(frames, labels, object_poses)

    def flush(self, timeout: float | None = 60.0) -> None:
        """Wait for pending fusion; raises :class:`CaptureError` if any capture failed."""
        self.capture_worker.flush(timeout)

    def close(self) -> None:
        self.capture_worker.close()

    # ------------------------------------------------------------------ anchor
    def set_anchor(
        self, frames: dict[str, CameraFrame], labels: dict[str, SegLabels], qpos: np.ndarray, object_poses: dict
    ) -> None:
        """Fix the anchor: real frames of the exocentric cameras, the arm q and object poses.
        With ``ego_anchor_layer``, wrist frames among ``frames`` (with labels) recolour the
        egocentric views' background (:class:`~corevla.synth.ego.AnchorLayer`)."""
        missing = [c for c in self.exo_cameras if c not in frames or c not in labels]
        if missing:
            raise SynthesisInputError(f"anchor lacks frames or labels for exocentric cameras {missing}")
        poses = {n: _as_matrix(p) for n, p in object_poses.items()}
        absent = [n for n in self.objects if n not in poses]
        if absent:
            raise SynthesisInputError(f"anchor lacks poses for objects {absent}")
        anchors = {}
        for cam in self.exo_cameras:
            f = frames[cam]
            check_frame(f, cam)
            h, w = f.depth.shape
            fk = self.arm.render(qpos, f.intrinsic, f.cam2world, h, w).mask
            seg_arm = np.isin(
                np.asarray(f.segmentation), np.fromiter(labels[cam].arm_ids, np.int64, len(labels[cam].arm_ids))
            )
            anchors[cam] = ExoAnchor(f, labels[cam], fk | seg_arm, poses)
        layers = {}
        if self.ego_anchor_layer:
            for cam in self.ego_cameras:
                if cam in frames and cam in labels:
                    check_frame(frames[cam], cam)
                    layers[cam] = AnchorLayer.from_frame(frames[cam], labels[cam])
        self._anchor, self._anchor_poses, self._ego_layers = anchors, poses, layers
        self._anchor_q = self.arm_model.full_qpos(qpos)
        self._grasps = {}

    def set_grasp(self, name: str, qpos: np.ndarray, object_pose) -> HeldObject:
        """Record that the imagined gripper grasped ``name`` at ``qpos`` with the object at
        ``object_pose``; later ``held=name`` keeps this object-in-TCP offset."""
        if name not in self.stores.object_stores:
            raise SynthesisInputError(f"unknown object {name!r}; known objects: {self.objects}")
        h = HeldObject(name, np.linalg.inv(self.arm_model.tcp_pose(qpos)) @ _as_matrix(object_pose))
        self._grasps[name] = h.tcp_from_object
        return h

    def _held(self, held: HeldObject | str | None) -> HeldObject | None:
        """A held object by name uses its recorded grasp, else its anchor offset from the TCP."""
        if held is None or isinstance(held, HeldObject):
            return held
        if held not in self.stores.object_stores:
            raise SynthesisInputError(f"held object {held!r} is not a known object ({self.objects})")
        if held in self._grasps:
            return HeldObject(held, self._grasps[held])
        if self._anchor_q is None:
            raise SynthesisError("no anchor set: call set_anchor() before imagining a held object")
        return HeldObject(held, np.linalg.inv(self.arm_model.tcp_pose(self._anchor_q)) @ self._anchor_poses[held])

    # ------------------------------------------------------------------ imagined state
    def imagined_poses(
        self, qpos: np.ndarray, object_poses: dict, held: HeldObject | str | None = None
    ) -> dict[str, np.ndarray]:
        """World-from-object poses of the imagined state; a held object follows the TCP."""
        held = self._held(held)
        poses = dict(self._anchor_poses)
        for n, p in object_poses.items():
            if n not in self.stores.object_stores:
                raise SynthesisInputError(f"unknown object {n!r}; known objects: {self.objects}")
            poses[n] = _as_matrix(p)
        if held is not None:
            if held.name not in self.stores.object_stores:
                raise SynthesisInputError(f"held object {held.name!r} is not a known object ({self.objects})")
            poses[held.name] = self.arm_model.tcp_pose(qpos) @ _as_matrix(held.tcp_from_object)
        return poses

    def displaced(self, poses: dict[str, np.ndarray]) -> list[str]:
        """Objects whose imagined pose differs from the anchor pose."""
        out = []
        for n in self.objects:
            a, b = self._anchor_poses[n], poses[n]
            if np.linalg.norm(a[:3, 3] - b[:3, 3]) > self.pos_tol or _rotation_angle(a, b) > self.rot_tol:
                out.append(n)
        return out

    def proprioception(self, qpos: np.ndarray) -> Proprioception:
        """Joint positions from the imagined command, zero velocities, FK TCP pose."""
        full = self.arm_model.full_qpos(qpos)
        q = np.asarray(qpos, np.float64).reshape(-1)
        grip = float(q[6]) if len(q) >= 7 else 0.0
        if len(q) == len(full):
            grip = float(full[self.arm_model.joint_names.index("right_outer_knuckle_joint")])
        return Proprioception(full, np.zeros_like(full), self.arm_model.tcp_pose(full), np.r_[full[:6], grip])

    def synthesize(
        self, qpos: np.ndarray, object_poses: dict, held: HeldObject | str | None = None
    ) -> dict[str, np.ndarray]:
        """Eq. (6) ``Synth(q, p)``: one uint8 RGB image per camera for the imagined state."""
        if not self._anchor:
            raise SynthesisError("no anchor set: call set_anchor() with the real anchor frames first")
        q = self.arm_model.full_qpos(qpos)
        poses = self.imagined_poses(q, object_poses, held)
        self.flush()
        with self.stores.lock:
            displaced = self.displaced(poses)
            out: dict[str, np.ndarray] = {}
            stats = SynthesisStats()
            for cam, anchor in self._anchor.items():
                f = anchor.frame
                h, w = f.depth.shape
                arm = self.arm.render(q, f.intrinsic, f.cam2world, h, w)
                img, dbg = synthesize_exo(anchor, self.stores, self.background, poses, displaced, arm, self.inpainter)
                out[cam] = img
                stats.hole_fraction[cam], stats.backend[cam] = float(dbg.holes.mean()), dbg.backend
                stats.owner[cam], stats.holes[cam] = dbg.owner, dbg.holes
            for cam, ec in self.ego_cameras.items():
                c2w = self.arm_model.camera_pose(q, ec.mount)
                arm = self.arm.render(q, ec.intrinsic, c2w, ec.height, ec.width)
                img, dbg = synthesize_ego(
                    self.stores, self.background, poses, ec.intrinsic, c2w, ec.height, ec.width, arm, self.inpainter,
                    anchor_layer=self._ego_layers.get(cam),
                )
                out[cam] = img
                stats.hole_fraction[cam], stats.backend[cam] = float(dbg.holes.mean()), dbg.backend
                stats.owner[cam], stats.holes[cam] = dbg.owner, dbg.holes
        self.last_stats = stats
        bad = {c: round(v, 3) for c, v in stats.hole_fraction.items() if v > self.max_hole_fraction}
        if bad:
            raise SynthesisError(
                f"synthesis left too much unobserved area (hole fraction {bad} > {self.max_hole_fraction}); "
                "capture more frames of the scene before imagining this state"
            )
        return out

    def observation(self, qpos: np.ndarray, object_poses: dict, held: HeldObject | str | None = None) -> Observation:
        """Synthesized images plus imagined proprioception, as the policy would receive them."""
        images = self.synthesize(qpos, object_poses, held)
        return Observation(images=images, state=self.proprioception(qpos).state.astype(np.float32))
