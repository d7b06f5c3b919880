"""A deterministic triangle rasteriser with a z-buffer (used to render the arm).

:func:`rasterize` is a compiled (numba) loop over the triangles in index order: each one
tests the pixel centres of its bounding box with float32 edge functions and writes a
pixel when its perspective-correct depth is strictly nearer, so ties in depth go to the
lower triangle index and the same input always gives the same bytes.

:func:`rasterize_numpy` is the vectorised numpy reference it replaced (several times
slower on the arm's 18k faces; kept for the agreement test). There, small triangles are
binned by the power-of-two size of their pixel bounding box and each bin tests all its
candidate pixel centres at once with edge functions; large ones are walked row by row
over their exact spans; the nearest fragment per pixel wins through the same
``depth bits << 32 | index`` key as :mod:`corevla.synth.splat` (ties: lower fragment
index). Both interpolate depth perspective-correctly. Pixel centres follow OpenCV
(pixel (r, c) at (u, v) = (c, r)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from corevla.synth.splat import zbuffer


@dataclass
class Raster:
    """Per-pixel triangle id (-1 = empty), depth (0 = empty) and barycentrics."""

    tri: np.ndarray  # [H, W] int64
    depth: np.ndarray  # [H, W] float32
    bary: np.ndarray  # [H, W, 3] float32 (perspective-correct)

    @property
    def mask(self) -> np.ndarray:
        return self.tri >= 0


BIG_TRIANGLE_PIXELS = 256  # bounding boxes larger than this are rasterised row by row


def _scanline(t, coef, cmin, rmin, dw, dh, w, frag_pix, frag_tri, frag_b0, frag_b1) -> None:
    """Exact per-row spans of large triangles (no bounding-box waste)."""
    rows_per = dh[t] + 1
    tri = np.repeat(t, rows_per)
    dr = (np.arange(rows_per.sum()) - np.repeat(np.cumsum(rows_per) - rows_per, rows_per)).astype(np.float64)
    c = coef[tri].astype(np.float64)
    a = [c[:, 0], c[:, 3], -c[:, 0] - c[:, 3]]
    e = [c[:, 2] + c[:, 1] * dr, c[:, 5] + c[:, 4] * dr, 1.0 - (c[:, 2] + c[:, 5]) - (c[:, 1] + c[:, 4]) * dr]
    lo = np.zeros(len(tri))
    hi = dw[tri].astype(np.float64)
    for ai, ei in zip(a, e):
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = -ei / ai
        lo = np.where(ai > 0, np.maximum(lo, bound), lo)
        hi = np.where(ai < 0, np.minimum(hi, bound), hi)
        hi = np.where((ai == 0) & (ei < 0), -1.0, hi)
    lo = np.ceil(lo - 1e-6).astype(np.int64)
    hi = np.floor(hi + 1e-6).astype(np.int64)
    n = np.maximum(hi - lo + 1, 0)
    if n.sum() == 0:
        return
    rt = np.repeat(np.arange(len(tri)), n)
    dc = lo[rt] + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    tt = tri[rt]
    drr = dr[rt].astype(np.int64)
    cf = coef[tt]
    dcf, drf = dc.astype(np.float32), drr.astype(np.float32)
    b0 = cf[:, 2] + cf[:, 0] * dcf + cf[:, 1] * drf
    b1 = cf[:, 5] + cf[:, 3] * dcf + cf[:, 4] * drf
    # clamp tiny negatives from the span rounding so barycentrics stay in the triangle
    b0 = np.clip(b0, 0.0, 1.0)
    b1 = np.clip(b1, 0.0, 1.0 - b0)
    frag_pix.append((rmin[tt] + drr) * w + cmin[tt] + dc)
    frag_tri.append(tt)
    frag_b0.append(b0)
    frag_b1.append(b1)


@numba.njit(cache=True, nogil=True)
def _raster_kernel(v, f, fx, fy, cx, cy, near, h, w, cull, tri_img, depth_img, bary_img):  # pragma: no cover - compiled
    """Fill tri_img [h*w] (-1), depth_img [h*w] (0) and bary_img [h*w,3] in place; float32
    arithmetic in the same order as :func:`rasterize_numpy`'s small-triangle path."""
    n_pix = h * w
    zbuf = np.full(n_pix, np.inf, np.float32)
    wb0 = np.zeros(n_pix, np.float32)
    wb1 = np.zeros(n_pix, np.float32)
    one = np.float32(1.0)
    for t in range(f.shape[0]):
        i0, i1, i2 = f[t, 0], f[t, 1], f[t, 2]
        z0, z1, z2 = v[i0, 2], v[i1, 2], v[i2, 2]
        if not (z0 > near and z1 > near and z2 > near):
            continue
        u0, u1, u2 = fx * v[i0, 0] / z0 + cx, fx * v[i1, 0] / z1 + cx, fx * v[i2, 0] / z2 + cx
        y0, y1, y2 = fy * v[i0, 1] / z0 + cy, fy * v[i1, 1] / z1 + cy, fy * v[i2, 1] / z2 + cy
        cmin = min(max(np.ceil(min(min(u0, u1), u2)), 0.0), w)
        cmax = min(max(np.floor(max(max(u0, u1), u2)), -1.0), w - 1.0)
        rmin = min(max(np.ceil(min(min(y0, y1), y2)), 0.0), h)
        rmax = min(max(np.floor(max(max(y0, y1), y2)), -1.0), h - 1.0)
        if cmax < cmin or rmax < rmin:
            continue
        area = (u1 - u0) * (y2 - y0) - (y1 - y0) * (u2 - u0)
        if cull:
            if not area > 0:
                continue
        elif not abs(area) > 1e-12:
            continue
        ox, oy = np.float64(cmin), np.float64(rmin)
        U0, U1, U2 = np.float64(u0) - ox, np.float64(u1) - ox, np.float64(u2) - ox
        V0, V1, V2 = np.float64(y0) - oy, np.float64(y1) - oy, np.float64(y2) - oy
        inv = 1.0 / np.float64(area)
        a0, b0c, e0 = np.float32((V1 - V2) * inv), np.float32((U2 - U1) * inv), np.float32((U1 * V2 - V1 * U2) * inv)
        a1, b1c, e1 = np.float32((V2 - V0) * inv), np.float32((U0 - U2) * inv), np.float32((U2 * V0 - V2 * U0) * inv)
        iz0, iz1, iz2 = one / z0, one / z1, one / z2
        d0, d1 = iz0 - iz2, iz1 - iz2
        c0, r0 = int(cmin), int(rmin)
        for dr in range(int(rmax) - r0 + 1):
            drf = np.float32(dr)
            row = (r0 + dr) * w + c0
            for dc in range(int(cmax) - c0 + 1):
                dcf = np.float32(dc)
                b0 = e0 + a0 * dcf + b0c * drf
                b1 = e1 + a1 * dcf + b1c * drf
                if b0 >= 0 and b1 >= 0 and b0 + b1 <= 1:
                    depth = one / (iz2 + b0 * d0 + b1 * d1)
                    p = row + dc
                    if depth < zbuf[p]:
                        zbuf[p] = depth
                        tri_img[p] = t
                        wb0[p] = b0
                        wb1[p] = b1
    for p in range(n_pix):
        t = tri_img[p]
        if t < 0:
            continue
        d = zbuf[p]
        depth_img[p] = d
        b0, b1 = wb0[p], wb1[p]
        bary_img[p, 0] = b0 * (one / v[f[t, 0], 2]) * d
        bary_img[p, 1] = b1 * (one / v[f[t, 1], 2]) * d
        bary_img[p, 2] = (one - b0 - b1) * (one / v[f[t, 2], 2]) * d


def rasterize(
    verts_cam: np.ndarray,
    faces: np.ndarray,
    intrinsic: np.ndarray,
    height: int,
    width: int,
    near: float = 1e-3,
    cull_backfaces: bool = False,
) -> Raster:
    """Rasterise triangles given camera-frame vertices [V,3] (OpenCV) and faces [F,3]
    (compiled; the first call in a process loads or compiles the kernel)."""
    h, w = int(height), int(width)
    v = np.ascontiguousarray(verts_cam, np.float32)
    f = np.ascontiguousarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"rasterize needs vertices [V,3] and faces [F,3], got {v.shape} and {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    k = np.asarray(intrinsic, np.float32)
    tri_img = np.full(h * w, -1, np.int64)
    depth_img = np.zeros(h * w, np.float32)
    bary_img = np.zeros((h * w, 3), np.float32)
    _raster_kernel(v, f, k[0, 0], k[1, 1], k[0, 2], k[1, 2], np.float32(near), h, w, bool(cull_backfaces),
                   tri_img, depth_img, bary_img)
    return Raster(tri_img.reshape(h, w), depth_img.reshape(h, w), bary_img.reshape(h, w, 3))


def _next_pow2(x: np.ndarray) -> np.ndarray:
    return (1 << np.ceil(np.log2(np.maximum(x, 1))).astype(np.int64)).astype(np.int64)


def rasterize_numpy(
    verts_cam: np.ndarray,
    faces: np.ndarray,
    intrinsic: np.ndarray,
    height: int,
    width: int,
    near: float = 1e-3,
    cull_backfaces: bool = False,
) -> Raster:
    """The vectorised numpy reference of :func:`rasterize` (same inputs and outputs; large
    triangles walk exact float64 row spans, so edge pixels of those may differ)."""
    h, w = int(height), int(width)
    tri_img = np.full(h * w, -1, np.int64)
    depth_img = np.zeros(h * w, np.float32)
    bary_img = np.zeros((h * w, 3), np.float32)
    v = np.asarray(verts_cam, np.float32)
    f = np.asarray(faces, np.int64)
    k = np.asarray(intrinsic, np.float32)
    z = v[:, 2]
    zs = np.where(z > near, z, np.float32(1.0))
    u = k[0, 0] * v[:, 0] / zs + k[0, 2]
    vv = k[1, 1] * v[:, 1] / zs + k[1, 2]
    i0, i1, i2 = f[:, 0], f[:, 1], f[:, 2]
    u0, u1, u2 = u[i0], u[i1], u[i2]
    v0, v1, v2 = vv[i0], vv[i1], vv[i2]
    cmin = np.ceil(np.minimum(np.minimum(u0, u1), u2))
    cmax = np.floor(np.maximum(np.maximum(u0, u1), u2))
    rmin = np.ceil(np.minimum(np.minimum(v0, v1), v2))
    rmax = np.floor(np.maximum(np.maximum(v0, v1), v2))
    np.clip(cmin, 0, w, out=cmin)
    np.clip(rmin, 0, h, out=rmin)
    np.clip(cmax, -1, w - 1, out=cmax)
    np.clip(rmax, -1, h - 1, out=rmax)
    keep = (cmax >= cmin) & (rmax >= rmin) & (z[i0] > near) & (z[i1] > near) & (z[i2] > near)
    ids = np.flatnonzero(keep)
    area = (u1[ids] - u0[ids]) * (v2[ids] - v0[ids]) - (v1[ids] - v0[ids]) * (u2[ids] - u0[ids])
    good = (area > 0) if cull_backfaces else (np.abs(area) > 1e-12)
    ids, area = ids[good], area[good]
    if len(ids) == 0:
        return Raster(tri_img.reshape(h, w), depth_img.reshape(h, w), bary_img.reshape(h, w, 3))
    # compact per-triangle arrays of the survivors
    fu = np.stack([u0[ids], u1[ids], u2[ids]], axis=1)
    fv = np.stack([v0[ids], v1[ids], v2[ids]], axis=1)
    fz = np.stack([z[i0[ids]], z[i1[ids]], z[i2[ids]]], axis=1)
    cmin, cmax = cmin[ids].astype(np.int64), cmax[ids].astype(np.int64)
    rmin, rmax = rmin[ids].astype(np.int64), rmax[ids].astype(np.int64)
    tri_id = ids
    ids = np.arange(len(tri_id))
    # edge functions relative to each bounding-box origin: b_i = E_i + A_i * dc + B_i * dr
    ox, oy = cmin.astype(np.float64), rmin.astype(np.float64)
    U = fu.astype(np.float64) - ox[:, None]
    V = fv.astype(np.float64) - oy[:, None]
    inv = 1.0 / area.astype(np.float64)
    A0, B0, E0 = (V[:, 1] - V[:, 2]) * inv, (U[:, 2] - U[:, 1]) * inv, (U[:, 1] * V[:, 2] - V[:, 1] * U[:, 2]) * inv
    A1, B1, E1 = (V[:, 2] - V[:, 0]) * inv, (U[:, 0] - U[:, 2]) * inv, (U[:, 2] * V[:, 0] - V[:, 2] * U[:, 0]) * inv
    coef = np.stack([A0, B0, E0, A1, B1, E1], axis=1).astype(np.float32)
    dw = cmax - cmin
    dh = rmax - rmin
    frag_pix, frag_tri, frag_b0, frag_b1 = [], [], [], []
    big = (dw + 1) * (dh + 1) > BIG_TRIANGLE_PIXELS
    if big.any():
        _scanline(np.flatnonzero(big), coef, cmin, rmin, dw, dh, w, frag_pix, frag_tri, frag_b0, frag_b1)
    small = np.flatnonzero(~big)
    bw = _next_pow2(dw[small] + 1)
    bh = _next_pow2(dh[small] + 1)
    group = bw * 4096 + bh
    order = np.argsort(group, kind="stable")
    group_sorted = group[order]
    starts = np.flatnonzero(np.r_[True, group_sorted[1:] != group_sorted[:-1]]) if len(order) else np.zeros(0, np.int64)
    ends = np.r_[starts[1:], len(order)]
    for s, e in zip(starts, ends):
        t = small[order[s:e]]
        gw, gh = int(bw[order[s]]), int(bh[order[s]])
        oc = np.tile(np.arange(gw, dtype=np.int32), gh)
        orr = np.repeat(np.arange(gh, dtype=np.int32), gw)
        ocf, orf = oc.astype(np.float32), orr.astype(np.float32)
        ct = coef[t]
        b0 = ct[:, 2, None] + ct[:, 0, None] * ocf + ct[:, 1, None] * orf
        b1 = ct[:, 5, None] + ct[:, 3, None] * ocf + ct[:, 4, None] * orf
        inside = (b0 >= 0) & (b1 >= 0) & (b0 + b1 <= 1)
        if gw > 1:
            inside &= oc[None, :] <= dw[t, None]
        if gh > 1:
            inside &= orr[None, :] <= dh[t, None]
        ti, ci = np.nonzero(inside)
        if len(ti) == 0:
            continue
        tt = t[ti]
        frag_pix.append((rmin[tt] + orr[ci]) * w + cmin[tt] + oc[ci])
        frag_tri.append(tt)
        frag_b0.append(b0[ti, ci])
        frag_b1.append(b1[ti, ci])
    if not frag_pix:
        return Raster(tri_img.reshape(h, w), depth_img.reshape(h, w), bary_img.reshape(h, w, 3))
    pix = np.concatenate(frag_pix)
    tri = np.concatenate(frag_tri)
    b0, b1 = np.concatenate(frag_b0), np.concatenate(frag_b1)
    # 1/z is affine in screen space: interpolate it with the screen-space barycentrics
    iz = (1.0 / fz).astype(np.float32)
    izt = iz[tri]
    inv_z = izt[:, 2] + b0 * (izt[:, 0] - izt[:, 2]) + b1 * (izt[:, 1] - izt[:, 2])
    depth = 1.0 / inv_z
    hit, win = zbuffer(pix, depth, h * w)
    tw = tri[win]
    tri_img[hit] = tri_id[tw]
    depth_img[hit] = depth[win]
    # perspective-correct barycentrics of the winners only
    bw0, bw1 = b0[win], b1[win]
    bary_img[hit] = np.stack([bw0, bw1, 1.0 - bw0 - bw1], axis=1) * iz[tw] * depth[win, None]
    return Raster(tri_img.reshape(h, w), depth_img.reshape(h, w), bary_img.reshape(h, w, 3))
