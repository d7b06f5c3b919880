"""Egocentric (wrist) view: reproject everything from the stores at the FK camera pose.

Paper, App. "Observation Synthesis Details", Egocentric view: background first (cached),
then objects with z-buffered layering, then despeckling of sparse pixels, plate filling
and inpainting; the arm is composited last from the forward-kinematic render.

Option (off by default, ``Synthesizer(ego_anchor_layer=True)``): the background store gives
the geometry, and each background pixel takes its colour from the real wrist frame at the
anchor wherever that frame saw the same surface point (:class:`AnchorLayer`, a backward warp
at the frame's native resolution); the store's 2 mm voxel colours remain where it did not.
The imagined wrist camera stays near its anchor pose for the 15-tick rollout, so this keeps
the table's texture and shading as the wrist camera saw them (the store's first-seen colours
often come from the base camera). Its measured effect is in docs/synthesis.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from corevla.synth.arm import ArmRender
from corevla.synth.background import BackgroundRenderer
from corevla.synth.exo import OWNER_ARM, OWNER_NONE
from corevla.synth.inpaint import Inpainter
from corevla.synth.objects import render_objects
from corevla.synth.voxels import SceneStores, SegLabels, pixel_rays
from corevla.types import CameraFrame

# a store surface point within max(LAYER_DEPTH_TOL, LAYER_DEPTH_REL * depth) of the anchor
# frame's own depth there is the point the frame shows; farther, something else was in front
# of it at the anchor. The relative part follows the background's level-of-detail voxels,
# which grow with distance (up to 3 px, about 5 % of the depth at 128 px).
LAYER_DEPTH_TOL = 0.01
LAYER_DEPTH_REL = 0.05


def background_pixels(frame: CameraFrame, labels: SegLabels) -> np.ndarray:
    """[H,W] bool: valid depth, and neither an arm link nor a movable object."""
    d = np.asarray(frame.depth, np.float32)
    ids = np.fromiter([*labels.arm_ids, *labels.object_ids.values()], np.int64)
    return np.isfinite(d) & (d > 0) & ~np.isin(np.asarray(frame.segmentation), ids)


@dataclass(frozen=True)
class AnchorLayer:
    """The background pixels (neither arm nor a movable object) of a real wrist frame, for
    a backward warp: each imagined background pixel's store surface point is looked up in
    this frame and takes its colour where the frame saw that same point."""

    rgb: np.ndarray  # [H,W,3] uint8
    depth: np.ndarray  # [H,W] float32, 0 where not background or invalid
    intrinsic: np.ndarray  # [3,3]
    world2cam: np.ndarray  # [4,4]

    @classmethod
    def from_frame(cls, frame: CameraFrame, labels: SegLabels) -> "AnchorLayer":
        keep = background_pixels(frame, labels)
        return cls(np.asarray(frame.rgb, np.uint8), np.where(keep, np.asarray(frame.depth, np.float32), np.float32(0)),
                   np.asarray(frame.intrinsic, np.float64), np.linalg.inv(np.asarray(frame.cam2world, np.float64)))

    def lookup(self, intrinsic: np.ndarray, cam2world: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colours [M,3] and flat pixel indices [M] of the pixels with a finite ``depth`` (along
        the optical axis of the camera at ``cam2world``) whose surface point this frame saw."""
        w = depth.shape[1]
        d = depth.reshape(-1)
        flat = np.flatnonzero(np.isfinite(d))
        pts = pixel_rays(intrinsic, np.eye(4), flat, w) * d[flat][:, None]  # this camera's frame
        rel = self.world2cam @ cam2world  # this camera's frame -> the anchor camera's frame
        cam = pts.astype(np.float32) @ rel[:3, :3].T.astype(np.float32) + rel[:3, 3].astype(np.float32)
        za = cam[:, 2]
        front = np.flatnonzero(za > 1e-3)
        cam, za = cam[front], za[front]
        u = np.rint(self.intrinsic[0, 0] * cam[:, 0] / za + self.intrinsic[0, 2]).astype(np.int64)
        v = np.rint(self.intrinsic[1, 1] * cam[:, 1] / za + self.intrinsic[1, 2]).astype(np.int64)
        ah, aw = self.depth.shape
        inside = np.flatnonzero((u >= 0) & (u < aw) & (v >= 0) & (v < ah))
        u, v, za, front = u[inside], v[inside], za[inside], front[inside]
        seen = self.depth[v, u]
        ok = (seen > 0) & (np.abs(seen - za) < np.maximum(LAYER_DEPTH_TOL, LAYER_DEPTH_REL * za))
        return self.rgb[v[ok], u[ok]], flat[front[ok]]


@dataclass
class EgoDebug:
    holes: np.ndarray
    speckles: int
    backend: str | None
    owner: np.ndarray | None = None  # [H,W] int16, as ExoDebug.owner


def _neighbours(a: np.ndarray, fill) -> list[np.ndarray]:
    """The 8 shifted copies of a 2-D array (edge pixels see ``fill``)."""
    h, w = a.shape
    p = np.full((h + 2, w + 2), fill, a.dtype)
    p[1:-1, 1:-1] = a
    return [p[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]


def despeckle(depth: np.ndarray, valid: np.ndarray, rel: float = 0.05, abs_m: float = 0.01) -> np.ndarray:
    """Sparse pixels to drop: isolated pixels (fewer than 2 valid neighbours) and pixels
    seen through gaps of a nearer surface (at least 5 of 8 neighbours nearer by more than
    ``max(abs_m, rel * depth)``)."""
    n_valid = np.zeros(valid.shape, np.int32)
    for nb in _neighbours(valid, False):
        n_valid += nb
    isolated = valid & (n_valid < 2)
    far = np.float32(1e9)
    d = np.where(valid, depth, far).astype(np.float32)
    lim = d - np.maximum(np.float32(abs_m), np.float32(rel) * d)
    nearer = np.zeros(d.shape, np.int32)
    for nd in _neighbours(d, far):
        nearer += nd < lim
    see_through = valid & (nearer >= 5)
    return isolated | see_through


def synthesize_ego(
    stores: SceneStores,
    background: BackgroundRenderer,
    poses: dict[str, np.ndarray],
    intrinsic: np.ndarray,
    cam2world: np.ndarray,
    height: int,
    width: int,
    arm: ArmRender,
    inpainter: Inpainter,
    anchor_layer: AnchorLayer | None = None,
) -> tuple[np.ndarray, EgoDebug]:
    """One wrist-camera frame of the imagined state at the FK camera pose ``cam2world``;
    ``anchor_layer``: the anchor's real wrist frame, whose colour replaces the store's on
    every background pixel whose surface point that frame saw."""
    h, w = int(height), int(width)
    bg = background.render(intrinsic, cam2world, h, w)
    rgb = bg.rgb.copy()
    depth = np.where(bg.mask, bg.depth, np.float32(np.inf))
    if anchor_layer is not None:
        col, flat = anchor_layer.lookup(np.asarray(intrinsic, np.float64), np.asarray(cam2world, np.float64), depth)
        rgb.reshape(-1, 3)[flat] = col
    names = [n for n in stores.objects if n in poses and len(stores.object_stores[n])]
    owner = np.full((h, w), OWNER_NONE, np.int16)
    if names:
        lay, who = render_objects(stores.object_stores, poses, names, intrinsic, cam2world, h, w)
        m = lay.mask & (lay.depth < depth)
        rgb[m], depth[m] = lay.rgb[m], lay.depth[m]
        index = np.array([stores.objects.index(n) for n in names], np.int16)
        owner[m] = index[who[m]]
    valid = np.isfinite(depth)
    speck = despeckle(depth, valid)
    valid &= ~speck
    depth[speck] = np.inf
    owner[speck] = OWNER_NONE
    empty = ~valid
    if empty.any():
        flat = np.flatnonzero(empty.reshape(-1))
        col, found = stores.plate.lookup(pixel_rays(intrinsic, cam2world, flat, w))
        rgb.reshape(-1, 3)[flat[found]] = col[found]
        empty.reshape(-1)[flat[found]] = False
    arm_on = arm.mask & (arm.depth < depth)
    todo = empty & ~arm_on
    rgb = inpainter(rgb, todo)
    rgb[arm_on] = arm.rgb[arm_on]
    owner[arm_on] = OWNER_ARM
    return rgb, EgoDebug(todo, int(speck.sum()), inpainter.last_backend, owner)
