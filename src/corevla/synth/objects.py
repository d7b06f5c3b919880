"""Object stores re-projected at (imagined) poses, z-buffered together (one layer).

Each object's voxels live in its local frame; a pose places them in the world. Voxels
whose first-seen view direction points away from the new camera (cosine below
``backface_cos``) are culled, so surfaces observed only from the far side do not show
through (the paper's per-voxel view directions, App. "Real-World"). Each voxel splats
with the larger of its edge and its capture footprint, then 1-pixel gaps are closed.
"""

from __future__ import annotations

import numpy as np

from corevla.synth.splat import SplatResult, fill_gaps, splat_points, world_to_camera
from corevla.synth.voxels import VoxelStore

BACKFACE_COS = -0.2


def render_objects(
    stores: dict[str, VoxelStore],
    poses: dict[str, np.ndarray],
    names: list[str],
    intrinsic: np.ndarray,
    cam2world: np.ndarray,
    height: int,
    width: int,
    backface_cos: float = BACKFACE_COS,
) -> tuple[SplatResult, np.ndarray]:
    """Splat objects ``names`` at world-from-object ``poses``; returns the layer and, per
    pixel, the index into ``names`` of the winning object (-1 = none)."""
    c2w = np.asarray(cam2world, np.float64)
    cam_c = c2w[:3, 3]
    pts, cols, sizes, owner = [], [], [], []
    for i, name in enumerate(names):
        st = stores[name]
        if len(st) == 0:
            continue
        t = np.asarray(poses[name], np.float64)
        pw = st.points @ t[:3, :3].T.astype(np.float32) + t[:3, 3].astype(np.float32)
        if backface_cos is not None and backface_cos > -1.0:
            dw = st.view_dirs @ t[:3, :3].T.astype(np.float32)
            to_cam = cam_c.astype(np.float32) - pw
            cosang = np.einsum("ij,ij->i", dw, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-6)
            keep = cosang >= backface_cos
            pw, c, sz = pw[keep], st.colors[keep], st.sizes[keep]
        else:
            c, sz = st.colors, st.sizes
        pts.append(pw)
        cols.append(c)
        sizes.append(np.maximum(sz, np.float32(st.voxel_size)))
        owner.append(np.full(len(pw), i, np.int64))
    if not pts:
        empty = splat_points(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), intrinsic, height, width)
        return empty, np.full((height, width), -1, np.int64)
    own = np.concatenate(owner)
    layer = fill_gaps(
        splat_points(
            world_to_camera(np.concatenate(pts), c2w),
            np.concatenate(cols),
            intrinsic,
            height,
            width,
            point_size=np.concatenate(sizes),
        )
    )
    who = np.full(layer.index.shape, -1, np.int64)
    hit = layer.index >= 0
    who[hit] = own[layer.index[hit]]  # (no hit at all when every voxel was culled)
    return layer, who
