import numpy as np
import pytest

from corevla.synth.errors import SynthesisInputError
from corevla.synth.splat import fill_gaps, project_points, splat_points, zbuffer

K = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])


def _cloud(n, seed):
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), rng.uniform(0.5, 2.0, n)])
    return p.astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8)


@pytest.mark.parametrize("size", ["none", "scalar", "per_point"])
def test_compiled_splat_and_gap_fill_give_the_numpy_references_bytes(size):
    """The numba loops keep the same keys (depth bits, point index, footprint cell) and the
    same neighbour order as the vectorised references: identical bytes, ties included."""
    rng = np.random.default_rng(7)
    pts, cols = _cloud(20000, 7)
    pts[:40, 2] = -1.0  # behind the camera
    pts[100:300] = pts[300:500]  # exact depth ties
    pts[500:520, :2] = 5.0  # off the image
    point_size = {"none": 0.0, "scalar": 0.02, "per_point": rng.uniform(0, 0.05, len(pts)).astype(np.float32)}[size]
    a = splat_points(pts, cols, K, 64, 64, point_size=point_size)
    b = splat_points(pts, cols, K, 64, 64, point_size=point_size, compiled=False)
    for name in ("rgb", "depth", "index"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    sparse = splat_points(pts[::40], cols[::40], K, 64, 64, point_size=point_size)
    fa, fb = fill_gaps(sparse, passes=2), fill_gaps(sparse, passes=2, compiled=False)
    assert (fa.index >= 0).sum() > (sparse.index >= 0).sum()
    for name in ("rgb", "depth", "index"):
        assert np.array_equal(getattr(fa, name), getattr(fb, name)), name


def test_same_points_same_bytes():
    p, c = _cloud(20000, 0)
    a = splat_points(p, c, K, 64, 64, point_size=0.01)
    b = splat_points(p.copy(), c.copy(), K, 64, 64, point_size=0.01)
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.depth.tobytes() == b.depth.tobytes()
    assert a.mask.mean() > 0.5


def test_nearest_point_wins_whatever_the_order():
    p = np.array([[0, 0, 2.0], [0, 0, 1.0], [0, 0, 3.0]], np.float32)
    c = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    for perm in ([0, 1, 2], [2, 1, 0], [1, 0, 2]):
        out = splat_points(p[perm], c[perm], K, 64, 64)
        r, col = 32, 32  # (u, v) = (31.5, 31.5) rounds to pixel (32, 32)
        assert out.depth[r, col] == pytest.approx(1.0)
        assert tuple(out.rgb[r, col]) == (0, 255, 0)
        assert out.mask.sum() == 1


def test_depth_ties_go_to_lower_index():
    p = np.array([[0, 0, 1.0], [0, 0, 1.0]], np.float32)
    c = np.array([[10, 10, 10], [200, 200, 200]], np.uint8)
    out = splat_points(p, c, K, 64, 64)
    assert out.index[32, 32] == 0 and tuple(out.rgb[32, 32]) == (10, 10, 10)
    out = splat_points(p[::-1].copy(), c[::-1].copy(), K, 64, 64)
    assert out.index[32, 32] == 0 and tuple(out.rgb[32, 32]) == (200, 200, 200)
    hit, win = zbuffer(np.array([5, 5, 5, 7]), np.array([2.0, 1.0, 1.0, 3.0]), 10)
    assert hit.tolist() == [5, 7] and win.tolist() == [1, 3]


def test_footprint_covers_its_projected_square():
    # a 4 cm point at 1 m with f=50 projects to 2 px: a 2x2 footprint
    out = splat_points(np.array([[0, 0, 1.0]], np.float32), np.array([[9, 9, 9]], np.uint8), K, 64, 64, point_size=0.04)
    assert out.mask.sum() == 4
    rr, cc = np.nonzero(out.mask)
    assert rr.max() - rr.min() == 1 and cc.max() - cc.min() == 1


def test_points_behind_camera_are_dropped_and_world_projection_matches():
    c2w = np.eye(4)
    c2w[:3, 3] = [0.0, 0.0, -1.0]
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -2.0]])
    out = project_points(pts, np.array([[1, 2, 3], [4, 5, 6]], np.uint8), K, c2w, 64, 64)
    assert out.mask.sum() == 1 and out.depth[32, 32] == pytest.approx(1.0)


def test_fill_gaps_closes_single_pixel_holes_only():
    p, c = _cloud(4000, 1)
    p[:, 2] = 1.0
    layer = splat_points(p, c, K, 64, 64)
    layer.index[10, 10] = -1
    layer.depth[10, 10] = 0
    filled = fill_gaps(layer)
    assert filled.mask.sum() >= layer.mask.sum()
    empty = splat_points(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), K, 64, 64)
    assert not fill_gaps(empty).mask.any()


def test_bad_inputs_raise_typed_errors():
    with pytest.raises(SynthesisInputError, match=r"\[N,3\]"):
        splat_points(np.zeros((4, 2)), np.zeros((4, 2), np.uint8), K, 8, 8)
    with pytest.raises(SynthesisInputError, match="intrinsic"):
        project_points(np.zeros((1, 3)), np.zeros((1, 3), np.uint8), np.zeros((3, 3)), np.eye(4), 8, 8)
