import numpy as np
import pytest

from corevla.synth.arm import ArmModel, ArmRenderer, WristMount, xarm6_dir
from corevla.synth.errors import SynthesisError, SynthesisInputError
from corevla.synth.toyscene import look_at, pinhole
from synth_testlib import HAND, Q0

K = pinhole(128, 128, np.deg2rad(50))
CLOSED = np.r_[Q0[:6], 0.81]


def _rot_z(a):
    t = np.eye(4)
    t[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return t


def _project(p_world, c2w):
    pc = np.linalg.inv(c2w) @ np.r_[p_world, 1.0]
    uv = K @ pc[:3] / pc[2]
    return int(round(uv[1])), int(round(uv[0])), pc[2]


def test_render_is_deterministic(arm_model):
    r = ArmRenderer(arm_model)
    c2w = look_at([1.0, 0.6, 0.7], [0.2, 0.0, 0.2])
    a, b = r.render(Q0, K, c2w, 128, 128), r.render(Q0.copy(), K, c2w.copy(), 128, 128)
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.depth.tobytes() == b.depth.tobytes()
    assert 0.02 < a.mask.mean() < 0.6


@pytest.mark.parametrize("eye", [[0.9, 0.0, 0.4], [0.5, 0.7, 0.5], [0.6, -0.6, 0.9]])
def test_closed_gripper_tcp_projects_inside_the_silhouette(arm_model, eye):
    r = ArmRenderer(arm_model)
    tcp = arm_model.tcp_pose(CLOSED)[:3, 3]
    c2w = look_at(eye, tcp)
    out = r.render(CLOSED, K, c2w, 128, 128)
    row, col, z = _project(tcp, c2w)
    assert out.mask[row, col]
    assert out.depth[row, col] <= z + 0.01  # the surface hit is at or before the TCP
    gripper = {n for n in out.link_names if "finger" in n or "knuckle" in n or "robotiq" in n}
    assert out.link_names[out.link[row, col]] in gripper


def test_joint1_rotation_equals_rotating_the_camera(arm_model):
    """FK consistency: joint1 turns about the world z axis through the base."""
    r = ArmRenderer(arm_model)
    c2w = look_at([1.0, 0.5, 0.6], [0.2, 0.0, 0.25])
    a = 0.7
    q = Q0.copy()
    q[0] += a
    moved = r.render(q, K, _rot_z(a) @ c2w, 128, 128)
    ref = r.render(Q0, K, c2w, 128, 128)
    base = moved.link_names.index("link_base")
    ma, mb = (moved.link >= 0) & (moved.link != base), (ref.link >= 0) & (ref.link != base)
    iou = (ma & mb).sum() / (ma | mb).sum()
    assert iou > 0.97
    both = ma & mb
    assert np.median(np.abs(moved.depth[both] - ref.depth[both])) < 1e-4


def test_gripper_opening_moves_the_fingers(arm_model):
    def pad_gap(g):
        p = arm_model.link_poses(np.r_[Q0[:6], g])
        return np.linalg.norm(p["left_inner_finger_pad"][:3, 3] - p["right_inner_finger_pad"][:3, 3])

    gaps = [pad_gap(g) for g in (0.0, 0.4, 0.81)]
    assert gaps[0] > gaps[1] > gaps[2] and gaps[0] - gaps[2] > 0.05
    full = arm_model.full_qpos(np.r_[Q0[:6], 0.5])
    j = list(arm_model.joint_names)
    assert full[j.index("left_inner_finger_joint")] == pytest.approx(-0.5)
    assert full[j.index("right_inner_knuckle_joint")] == pytest.approx(0.5)


def test_wrist_camera_pose_follows_fk(arm_model):
    c2w = arm_model.camera_pose(Q0, HAND)
    link = arm_model.link_poses(Q0)["camera_link"]
    assert np.allclose(c2w, link @ HAND.link_from_camera)
    # SAPIEN mount: OpenCV optical axis = SAPIEN camera x axis
    m = WristMount.from_sapien("camera_link", [0, 0, -0.05], [0.70710678, 0, 0.70710678, 0])
    from corevla.geometry import pose_matrix

    sap = pose_matrix(np.array([0, 0, -0.05]), np.array([0.70710678, 0, 0.70710678, 0]))
    assert np.allclose(m.link_from_camera[:3, 2], sap[:3, 0])
    assert np.allclose(m.link_from_camera[:3, 0], -sap[:3, 1])
    # the wrist camera sees the gripper fingers, the TCP in front of it
    tcp_cam = np.linalg.inv(c2w) @ np.r_[arm_model.tcp_pose(Q0)[:3, 3], 1.0]
    assert tcp_cam[2] > 0.05
    out = ArmRenderer(arm_model).render(Q0, pinhole(128, 128, np.pi / 2), c2w, 128, 128)
    names = {out.link_names[i] for i in np.unique(out.link[out.link >= 0])}
    assert any("finger" in n for n in names) and "link2" not in names


def test_pyrender_backend_agrees_with_numpy_rasteriser(arm_model):
    from corevla.synth.arm import PyrenderArmRenderer

    c2w = look_at([1.0, 0.6, 0.7], [0.2, 0.0, 0.2])
    pr = PyrenderArmRenderer(arm_model)
    try:
        a = pr.render(Q0, K, c2w, 128, 128)
    finally:
        pr.close()
    b = ArmRenderer(arm_model).render(Q0, K, c2w, 128, 128)
    iou = (a.mask & b.mask).sum() / (a.mask | b.mask).sum()
    assert iou > 0.95
    both = a.mask & b.mask
    assert np.median(np.abs(a.depth[both] - b.depth[both])) < 2e-3
    assert np.mean(a.link[both] == b.link[both]) > 0.97


@pytest.mark.parametrize("res", [128, 224])
def test_compiled_rasteriser_matches_the_numpy_reference(arm_model, res):
    """The numba kernel replays the reference's float32 edge functions and depths: the same
    triangle, depth and barycentrics at every pixel but a handful of big-triangle edge
    pixels (the reference walks those in float64 spans); and the arm renders agree."""
    from corevla.synth.raster import rasterize, rasterize_numpy

    rng = np.random.default_rng(res)
    k = pinhole(res, res, np.deg2rad(55))
    for eye in ([1.0, 0.6, 0.7], [0.5, -0.7, 0.4], [0.35, 0.1, 0.45]):  # the last one close up: big triangles
        q = np.r_[Q0[:6] + rng.normal(0, 0.3, 6), 0.4]
        c2w = look_at(eye, [0.2, 0.0, 0.2])
        vc, _ = arm_model.posed_vertices(q, c2w)
        a, b = rasterize(vc, arm_model.faces, k, res, res), rasterize_numpy(vc, arm_model.faces, k, res, res)
        assert a.mask.sum() > 200
        same = a.tri == b.tri
        assert (~same).sum() <= max(3, 0.002 * a.mask.sum())
        assert np.array_equal(a.depth[same], b.depth[same]) and np.array_equal(a.bary[same], b.bary[same])
        ra = ArmRenderer(arm_model).render(q, k, c2w, res, res)
        rb = ArmRenderer(arm_model, rasterizer="numpy").render(q, k, c2w, res, res)
        assert np.mean(ra.rgb == rb.rgb) > 0.995 and np.mean(ra.link == rb.link) > 0.998


def test_rasteriser_small_triangles_are_exact_and_ties_go_to_the_lower_index():
    from corevla.synth.raster import rasterize, rasterize_numpy

    rng = np.random.default_rng(0)
    k = pinhole(64, 64, np.deg2rad(60))
    centres = np.c_[rng.uniform(-0.4, 0.4, (300, 2)), rng.uniform(0.8, 1.5, 300)]
    verts = (centres[:, None, :] + rng.normal(0, 0.04, (300, 3, 3))).reshape(-1, 3).astype(np.float32)
    faces = np.arange(900).reshape(300, 3)
    a, b = rasterize(verts, faces, k, 64, 64), rasterize_numpy(verts, faces, k, 64, 64)
    assert a.mask.sum() > 400
    for field in ("tri", "depth", "bary"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    twice = rasterize(verts, np.r_[faces, faces], k, 64, 64)  # exact duplicates tie everywhere
    assert np.array_equal(twice.tri, a.tri)
    with pytest.raises(ValueError, match="face indices"):
        rasterize(verts, faces + 1, k, 64, 64)


def test_bad_inputs(arm_model, monkeypatch, tmp_path):
    with pytest.raises(SynthesisInputError, match="rasterizer must be one of"):
        ArmRenderer(arm_model, rasterizer="opengl")
    with pytest.raises(SynthesisInputError, match="qpos must have"):
        arm_model.full_qpos(np.zeros(5))
    with pytest.raises(SynthesisInputError, match="non-finite"):
        arm_model.link_poses(np.r_[np.nan, np.zeros(5)])
    with pytest.raises(SynthesisInputError, match="not in"):
        ArmModel(joint_names=("joint1", "nope"))
    monkeypatch.setenv("COREVLA_XARM6_DIR", str(tmp_path))
    with pytest.raises(SynthesisError, match="COREVLA_XARM6_DIR"):
        xarm6_dir()
