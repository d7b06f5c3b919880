"""Deterministic z-buffered point splatting (App. "Observation Synthesis Details", Inpainting).

Duplicate writes to one pixel are resolved by depth, then by point index: each write
carries the key ``float32(depth) bits << 32 | index`` and the pixel keeps the minimum.
Positive float32 bit patterns order like their values, so the result depends only on the
points, never on scheduling: the same state splats the same bytes. The per-point and
per-pixel loops are compiled (numba); ``*_numpy`` are the vectorised references they
replaced, kept for the equality tests.

Pixel convention (OpenCV): pixel (row r, col c) has its centre at (u, v) = (c, r), so a
point at (u, v) lands on (round(v), round(u)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from corevla.synth.errors import SynthesisInputError

EMPTY_KEY = np.uint64(np.iinfo(np.uint64).max)
MAX_FOOTPRINT = 4  # largest square footprint (pixels per side) a point may cover


def check_camera(intrinsic: np.ndarray, cam2world: np.ndarray, height: int, width: int) -> None:
    """Raise a clear error when a camera calibration is malformed."""
    k = np.asarray(intrinsic)
    t = np.asarray(cam2world)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise SynthesisInputError(f"intrinsic must be a finite 3x3 pinhole K with positive focal lengths, got {k!r}")
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        raise SynthesisInputError(f"cam2world must be a finite 4x4 pose, got shape {t.shape}")
    if int(height) <= 0 or int(width) <= 0:
        raise SynthesisInputError(f"image size must be positive, got {height}x{width}")


def world_to_camera(points: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """Points [N,3] in the world frame -> OpenCV camera frame (float32)."""
    w2c = np.linalg.inv(np.asarray(cam2world, dtype=np.float64))
    r = w2c[:3, :3].astype(np.float32)
    t = w2c[:3, 3].astype(np.float32)
    return np.asarray(points, dtype=np.float32) @ r.T + t


def zbuffer(pixel: np.ndarray, depth: np.ndarray, n_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest write per pixel: returns (pixels hit [M], winning write index [M]).

    Ties in depth go to the lower write index. ``pixel`` are flat indices into an image of
    ``n_pixels``; ``depth`` must be positive (float32 bit order = value order).
    """
    n = len(pixel)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if n >= 2**32:
        raise SynthesisInputError(f"too many splat writes ({n}); split the point set")
    key = np.asarray(depth, dtype=np.float32).view(np.uint32).astype(np.uint64) << np.uint64(32)
    key |= np.arange(n, dtype=np.uint64)
    buf = np.full(n_pixels, EMPTY_KEY, dtype=np.uint64)
    np.minimum.at(buf, pixel, key)
    hit = np.flatnonzero(buf != EMPTY_KEY)
    winner = (buf[hit] & np.uint64(0xFFFFFFFF)).astype(np.int64)
    return hit, winner


@dataclass
class SplatResult:
    """One z-buffered layer: per-pixel colour, depth (0 = empty) and source point index."""

    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32, 0 where nothing landed
    index: np.ndarray  # [H, W] int64, winning point index, -1 where nothing landed

    @property
    def mask(self) -> np.ndarray:
        return self.index >= 0


@numba.njit(cache=True, nogil=True)
def _splat_kernel(u, v, zbits, side, h, w):  # pragma: no cover - compiled
    """Per-pixel minimum of ``depth bits << 32 | point << 4 | footprint cell`` over every
    point's footprint (cell = row offset * side + column offset)."""
    buf = np.full(h * w, np.uint64(0xFFFFFFFFFFFFFFFF), np.uint64)
    half = np.float32(0.5)
    for j in range(len(u)):
        s = np.int64(side[j])
        base = (np.uint64(zbits[j]) << np.uint64(32)) | (np.uint64(j) << np.uint64(4))
        centre = np.float32((s - 1) / 2.0)
        for a in range(s):
            r = np.int64(np.floor(v[j] + (np.float32(a) - centre) + half))
            if r < 0 or r >= h:
                continue
            for b in range(s):
                c = np.int64(np.floor(u[j] + (np.float32(b) - centre) + half))
                if c < 0 or c >= w:
                    continue
                key = base | np.uint64(a * s + b)
                p = r * w + c
                if key < buf[p]:
                    buf[p] = key
    return buf


def _splat_keys_numpy(u, v, z, side, h, w) -> np.ndarray:
    """The numpy reference of :func:`_splat_kernel` (``np.minimum.at``)."""
    zbits = z.view(np.uint32).astype(np.uint64) << np.uint64(32)
    pix_parts, key_parts = [], []
    for s_ in np.unique(side):
        s_ = int(s_)
        sel = np.flatnonzero(side == s_)
        if s_ == 1:
            c = np.floor(u[sel] + 0.5).astype(np.int64)
            r = np.floor(v[sel] + 0.5).astype(np.int64)
            ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
            pix_parts.append((r * w + c)[ok])
            key_parts.append(zbits[sel[ok]] | (sel[ok].astype(np.uint64) << np.uint64(4)))
            continue
        off = np.arange(s_, dtype=np.float32) - (s_ - 1) / 2.0
        c = np.floor(u[sel, None] + off[None, :] + 0.5).astype(np.int64)  # [n, s]
        r = np.floor(v[sel, None] + off[None, :] + 0.5).astype(np.int64)
        cc = np.broadcast_to(c[:, None, :], (len(sel), s_, s_)).reshape(len(sel), -1)
        rr = np.broadcast_to(r[:, :, None], (len(sel), s_, s_)).reshape(len(sel), -1)
        ok = (cc >= 0) & (cc < w) & (rr >= 0) & (rr < h)
        cell = np.arange(s_ * s_, dtype=np.uint64)
        key = zbits[sel, None] | (sel.astype(np.uint64)[:, None] << np.uint64(4)) | cell[None, :]
        pix_parts.append((rr * w + cc)[ok])
        key_parts.append(key[ok])
    buf = np.full(h * w, EMPTY_KEY, dtype=np.uint64)
    np.minimum.at(buf, np.concatenate(pix_parts), np.concatenate(key_parts))
    return buf


def splat_points(
    points_cam: np.ndarray,
    colors: np.ndarray,
    intrinsic: np.ndarray,
    height: int,
    width: int,
    point_size: float | np.ndarray = 0.0,
    near: float = 1e-3,
    max_footprint: int = MAX_FOOTPRINT,
    slack: float = 0.5,
    compiled: bool = True,
) -> SplatResult:
    """Z-buffer splat of points already in the OpenCV camera frame.

    ``point_size`` is each point's metric extent (a voxel edge or sample footprint); a point
    whose projected extent exceeds ``1 + slack`` pixels covers a square footprint of
    ``ceil(extent - slack)`` pixels per side (at most ``max_footprint``) so close-up
    surfaces stay hole-free; smaller gaps are left to :func:`fill_gaps`. ``compiled=False``
    runs the numpy reference (same bytes).
    """
    pts = np.asarray(points_cam, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise SynthesisInputError(f"points must be [N,3], got {pts.shape}")
    cols = np.asarray(colors)
    if cols.shape != pts.shape:
        raise SynthesisInputError(f"colors must match points [N,3], got {cols.shape} vs {pts.shape}")
    h, w = int(height), int(width)
    empty = SplatResult(np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.float32), np.full((h, w), -1, np.int64))
    if len(pts) == 0:
        return empty
    k = np.asarray(intrinsic, dtype=np.float32)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    z = pts[:, 2]
    src = np.flatnonzero(z > near)
    if len(src) == 0:
        return empty
    z = z[src]
    inv_z = np.float32(1.0) / z
    u = fx * pts[src, 0] * inv_z + cx
    v = fy * pts[src, 1] * inv_z + cy
    size = np.asarray(point_size, dtype=np.float32)
    if np.any(size > 0):
        ext = (size if size.ndim == 0 else size[src]) * max(fx, fy) * inv_z
        side = np.clip(np.ceil(ext - slack), 1, max_footprint).astype(np.int8)
    else:
        side = np.ones(len(src), np.int8)
    if len(src) >= 2**28:
        raise SynthesisInputError(f"too many points to splat at once ({len(src)}); split the point set")
    buf = _splat_kernel(u, v, z.view(np.uint32), side, h, w) if compiled else _splat_keys_numpy(u, v, z, side, h, w)
    hit = np.flatnonzero(buf != EMPTY_KEY)
    local = ((buf[hit] & np.uint64(0xFFFFFFFF)) >> np.uint64(4)).astype(np.int64)
    point_index = src[local]
    out = empty
    out.rgb.reshape(-1, 3)[hit] = cols[point_index]
    out.depth.reshape(-1)[hit] = z[local]
    out.index.reshape(-1)[hit] = point_index
    return out


def project_points(
    points_world: np.ndarray,
    colors: np.ndarray,
    intrinsic: np.ndarray,
    cam2world: np.ndarray,
    height: int,
    width: int,
    point_size: float | np.ndarray = 0.0,
) -> SplatResult:
    """World-frame points -> z-buffered image of one calibrated camera."""
    check_camera(intrinsic, cam2world, height, width)
    return splat_points(world_to_camera(points_world, cam2world), colors, intrinsic, height, width, point_size)


@numba.njit(cache=True, nogil=True)
def _fill_gaps_pass(rgb, depth, index, min_neighbours):  # pragma: no cover - compiled
    """One pass of :func:`fill_gaps` in place (decisions from the pass's starting state);
    returns the number of pixels filled."""
    h, w = depth.shape
    filled = index >= 0
    src_r = np.full(h * w, -1, np.int64)
    src_c = np.zeros(h * w, np.int64)
    n = 0
    for r in range(h):
        for c in range(w):
            if filled[r, c]:
                continue
            count = 0
            best = np.float32(np.inf)
            br, bc = -1, -1
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    if dy == 0 and dx == 0:
                        continue
                    rr, cc = r + dy, c + dx
                    if rr < 0 or rr >= h or cc < 0 or cc >= w or not filled[rr, cc] or not depth[rr, cc] < np.inf:
                        continue
                    count += 1
                    if depth[rr, cc] < best:
                        best, br, bc = depth[rr, cc], rr, cc
            if count >= min_neighbours and br >= 0:
                src_r[n], src_c[n] = r * w + c, br * w + bc
                n += 1
    for i in range(n):
        p, q = src_r[i], src_c[i]
        r, c, rr, cc = p // w, p % w, q // w, q % w
        rgb[r, c] = rgb[rr, cc]
        depth[r, c] = depth[rr, cc]
        index[r, c] = index[rr, cc]
    return n


def fill_gaps(layer: SplatResult, min_neighbours: int = 5, passes: int = 1, compiled: bool = True) -> SplatResult:
    """Close sub-pixel gaps of a 1-pixel splat: an empty pixel with at least
    ``min_neighbours`` filled 8-neighbours takes the colour and depth of its nearest one
    (first in raster order on ties), deterministically. With the default of 5, pixels
    outside a straight silhouette edge (3 filled neighbours) stay empty. ``compiled=False``
    runs the numpy reference (same bytes)."""
    if not compiled:
        return _fill_gaps_numpy(layer, min_neighbours, passes)
    rgb = np.ascontiguousarray(layer.rgb).copy()
    depth = np.ascontiguousarray(layer.depth, np.float32).copy()
    index = np.ascontiguousarray(layer.index, np.int64).copy()
    for _ in range(passes):
        if _fill_gaps_pass(rgb, depth, index, int(min_neighbours)) == 0:
            break
    return SplatResult(rgb, depth, index)


def _fill_gaps_numpy(layer: SplatResult, min_neighbours: int = 5, passes: int = 1) -> SplatResult:
    """The numpy reference of :func:`fill_gaps`."""
    h, w = layer.depth.shape
    rgb, depth, index = layer.rgb.copy(), layer.depth.copy(), layer.index.copy()
    shifts = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    for _ in range(passes):
        filled = index >= 0
        far = np.float32(np.inf)
        dp = np.full((h + 2, w + 2), far, np.float32)
        dp[1:-1, 1:-1] = np.where(filled, depth, far)
        best = np.full((h, w), far, np.float32)
        arg = np.full((h, w), -1, np.int8)
        count = np.zeros((h, w), np.int8)
        for i, (dy, dx) in enumerate(shifts):
            nd = dp[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            fin = nd < far
            count += fin
            better = nd < best
            best = np.where(better, nd, best)
            arg = np.where(better, np.int8(i), arg)
        todo = ~filled & (count >= min_neighbours)
        if not todo.any():
            break
        r, c = np.nonzero(todo)
        a = arg[r, c]
        sy = np.array([s[0] for s in shifts])[a]
        sx = np.array([s[1] for s in shifts])[a]
        rr, cc = r + sy, c + sx
        rgb[r, c] = rgb[rr, cc]
        depth[r, c] = depth[rr, cc]
        index[r, c] = index[rr, cc]
    return SplatResult(rgb, depth, index)
