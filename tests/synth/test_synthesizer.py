import numpy as np
import pytest

from corevla.synth import EgoCamera, HeldObject, SynthesisError, SynthesisInputError, Synthesizer
from corevla.synth.toyscene import OBJECT_ID0, pinhole
from corevla.types import ObjectPose
from synth_testlib import HAND, Q0, capture_poses, exo_camera

RES = 96
KW = pinhole(RES, RES, np.pi / 2)


def _build(toy, arm_model, n_capture=6):
    scene, poses = toy
    kx, cx = exo_camera(RES)
    syn = Synthesizer(["cube", "block"], ["base"], {"hand": EgoCamera(HAND, KW, RES, RES)}, arm=arm_model)
    lab = scene.labels()
    for q in capture_poses(n_capture):
        frames = {
            "base": scene.render(q, poses, kx, cx, RES, RES),
            "hand": scene.render(q, poses, KW, arm_model.camera_pose(q, HAND), RES, RES),
        }
        syn.capture(frames, {"base": lab, "hand": lab}, poses)
    syn.flush()
    syn.set_anchor({"base": scene.render(Q0, poses, kx, cx, RES, RES)}, {"base": lab}, Q0, poses)
    return syn


@pytest.fixture(scope="module")
def synth(toy, arm_model):
    syn = _build(toy, arm_model)
    yield syn
    syn.close()


def _gt(toy, arm_model, q, poses):
    scene, _ = toy
    kx, cx = exo_camera(RES)
    return {
        "base": scene.render(q, poses, kx, cx, RES, RES),
        "hand": scene.render(q, poses, KW, arm_model.camera_pose(q, HAND), RES, RES),
    }


def _l1(a, b, m=None):
    d = np.abs(a.astype(np.int32) - b.astype(np.int32)).mean(-1)
    return float(d.mean() if m is None else d[m].mean())


Q1 = Q0 + np.array([0.3, 0.15, -0.1, 0.0, 0.2, 0.3, 0.5])


def test_anchor_state_reproduces_the_anchor_frame(synth, toy, arm_model):
    scene, poses = toy
    out = synth.synthesize(Q0, poses)
    gt = _gt(toy, arm_model, Q0, poses)
    assert _l1(out["base"], gt["base"].rgb) < 1.0
    # the wrist view is rebuilt from the stores (LOD colours blur the sharp toy checker)
    assert _l1(out["hand"], gt["hand"].rgb) < 15.0


def test_moved_arm_and_displaced_object_match_ground_truth(synth, toy, arm_model):
    scene, poses = toy
    p1 = dict(poses)
    p1["cube"] = scene.resting_pose("cube", 0.55, 0.2, 0.5)
    out = synth.synthesize(Q1, p1)
    assert synth.displaced(synth.imagined_poses(Q1, p1)) == ["cube"]
    gt = _gt(toy, arm_model, Q1, p1)
    anchor = synth._anchor["base"].frame
    cube_new = gt["base"].segmentation == OBJECT_ID0
    cube_old = (anchor.segmentation == OBJECT_ID0) & ~cube_new
    assert cube_new.sum() > 10 and cube_old.sum() > 10
    assert _l1(out["base"], gt["base"].rgb) < 3.0
    # the cube is drawn at its imagined pose and its old place shows the table again, both
    # much closer to the truth than the unedited anchor frame
    for region in (cube_new, cube_old):
        assert _l1(out["base"], gt["base"].rgb, region) < 0.7 * _l1(anchor.rgb, gt["base"].rgb, region)
    assert _l1(out["base"], gt["base"].rgb, cube_old) < 25.0
    assert _l1(out["hand"], gt["hand"].rgb) < 20.0
    assert set(out) == {"base", "hand"} and all(v.dtype == np.uint8 and v.shape == (RES, RES, 3) for v in out.values())


def test_displaced_object_silhouette_matches_ground_truth(toy, arm_model):
    from corevla.synth.objects import render_objects
    from corevla.synth.voxels import SceneStores

    scene, poses = toy
    res = 192
    kx, cx = exo_camera(res)
    stores = SceneStores(["cube", "block"])
    for q in capture_poses(4):
        stores.fuse(scene.render(q, poses, kx, cx, res, res), scene.labels(), poses)
    for x, y, yaw in [(0.55, 0.2, 0.3), (0.35, 0.0, 0.5), (0.5, -0.05, 0.1)]:
        p1 = dict(poses)
        p1["cube"] = scene.resting_pose("cube", x, y, yaw)
        truth = scene.render(Q0, p1, kx, cx, res, res).segmentation == OBJECT_ID0
        lay, who = render_objects(stores.object_stores, p1, ["cube"], kx, cx, res, res)
        iou = (lay.mask & truth).sum() / (lay.mask | truth).sum()
        assert iou > 0.75, (x, y, yaw, iou)
    # every voxel culled as facing away (seen in the bench at an imagined pose): an empty layer, not an IndexError
    lay, who = render_objects(stores.object_stores, poses, ["cube"], kx, cx, res, res, backface_cos=1.01)
    assert not lay.mask.any() and (who == -1).all() and who.shape == (res, res)


def test_same_state_synthesizes_the_same_bytes(synth, toy, arm_model):
    scene, poses = toy
    p1 = dict(poses)
    p1["block"] = ObjectPose("block", np.array([0.5, -0.1, 0.02]), np.array([0.9, 0.0, 0.0, 0.43]))
    a = synth.synthesize(Q1, p1)
    b = synth.synthesize(Q1.copy(), dict(p1))
    other = _build(toy, arm_model)  # a fresh synthesizer from the same captures
    try:
        c = other.synthesize(Q1, p1)
    finally:
        other.close()
    for cam in a:
        assert a[cam].tobytes() == b[cam].tobytes() == c[cam].tobytes()


def test_held_object_follows_the_imagined_gripper(synth, toy, arm_model):
    scene, poses = toy
    # grasped from above at the anchor: centred at the TCP, upright, 17 cm above the table
    grasp = poses["cube"].copy()
    grasp[:3, 3] = arm_model.tcp_pose(Q0)[:3, 3]
    held = HeldObject("cube", np.linalg.inv(arm_model.tcp_pose(Q0)) @ grasp)
    q = np.r_[Q0[:6] + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.3]
    out = synth.synthesize(q, poses, held)
    imagined = synth.imagined_poses(q, poses, held)
    assert np.allclose(imagined["cube"], arm_model.tcp_pose(q) @ held.tcp_from_object)
    assert np.linalg.norm(imagined["cube"][:3, 3] - poses["cube"][:3, 3]) > 0.05
    gt_poses = dict(poses)
    gt_poses["cube"] = imagined["cube"]
    gt = _gt(toy, arm_model, q, gt_poses)
    m = gt["base"].segmentation == OBJECT_ID0
    assert m.sum() > 5
    anchor = synth._anchor["base"].frame  # (a 96 px cube is ~7 px wide: edges dominate)
    assert _l1(out["base"], gt["base"].rgb, m) < 0.9 * _l1(anchor.rgb, gt["base"].rgb, m)
    mh = gt["hand"].segmentation == OBJECT_ID0  # the wrist camera sees the held cube's top
    assert mh.mean() > 0.05
    hand_anchor = synth.synthesize(np.r_[q[:6], 0.3], poses)["hand"]  # same view, cube left on the table
    assert _l1(out["hand"], gt["hand"].rgb, mh) < 0.7 * _l1(hand_anchor, gt["hand"].rgb, mh)


def test_held_by_name_uses_the_recorded_grasp(synth, toy, arm_model):
    scene, poses = toy
    q = np.r_[Q1[:6], 0.4]
    tcp = arm_model.tcp_pose
    p = synth.imagined_poses(q, poses, "cube")  # no grasp recorded: the anchor offset
    assert np.allclose(p["cube"], tcp(q) @ np.linalg.inv(tcp(Q0)) @ poses["cube"])
    lifted = poses["cube"].copy()
    lifted[2, 3] += 0.1
    try:
        h = synth.set_grasp("cube", Q1, lifted)
        p = synth.imagined_poses(q, poses, "cube")
        assert np.allclose(p["cube"], tcp(q) @ h.tcp_from_object)
        assert np.allclose(synth.imagined_poses(Q1, poses, "cube")["cube"], lifted)
    finally:
        synth._grasps.clear()
    with pytest.raises(SynthesisInputError, match="held object"):
        synth.imagined_poses(q, poses, "mug")


def test_proprioception_is_fk_consistent(synth, arm_model):
    pr = synth.proprioception(Q1)
    assert np.all(pr.qvel == 0) and pr.qpos.shape == (12,)
    assert np.allclose(pr.tcp_pose, arm_model.tcp_pose(Q1))
    assert np.allclose(pr.state, Q1)
    obs = synth.observation(Q1, {})
    assert obs.state.shape == (7,) and set(obs.images) == {"base", "hand"}


def test_typed_errors(toy, arm_model, synth):
    scene, poses = toy
    bare = Synthesizer(["cube", "block"], ["base"], {"hand": EgoCamera(HAND, KW, RES, RES)}, arm=arm_model)
    try:
        with pytest.raises(SynthesisError, match="no anchor"):
            bare.synthesize(Q0, poses)
        kx, cx = exo_camera(RES)
        bare.set_anchor({"base": scene.render(Q0, poses, kx, cx, RES, RES)}, {"base": scene.labels()}, Q0, poses)
        # nothing was ever captured: the wrist view has nothing to show
        with pytest.raises(SynthesisError):
            bare.synthesize(Q0, poses)
    finally:
        bare.close()
    with pytest.raises(SynthesisInputError, match="unknown object"):
        synth.synthesize(Q0, {"mug": np.eye(4)})
    with pytest.raises(SynthesisInputError, match="4x4"):
        synth.synthesize(Q0, {"cube": np.eye(3)})
    with pytest.raises(SynthesisInputError, match="both"):
        Synthesizer(["cube"], ["a"], {"a": EgoCamera(HAND, KW, RES, RES)}, arm=arm_model)


def test_wrist_anchor_layer_keeps_the_real_wrist_frame_colours(toy, arm_model):
    """With the anchor's wrist frame, the wrist view's background takes that frame's colours
    wherever it saw the same surface (ego.AnchorLayer): at the anchor pose it reproduces the
    frame's background far better than the stores alone, and near it it is closer to the truth."""
    scene, poses = toy
    kx, cx = exo_camera(RES)
    lab = scene.labels()
    anchor = _gt(toy, arm_model, Q0, poses)
    q_near = Q0 + np.array([0.05, 0.03, -0.02, 0.0, 0.04, 0.05, 0.0])
    gt_near = _gt(toy, arm_model, q_near, poses)
    out = {}
    for layer in (True, False):
        syn = Synthesizer(["cube", "block"], ["base"], {"hand": EgoCamera(HAND, KW, RES, RES)}, arm=arm_model,
                          ego_anchor_layer=layer)
        for q in capture_poses(6):
            syn.capture(_gt(toy, arm_model, q, poses), {"base": lab, "hand": lab}, poses)
        syn.flush()
        syn.set_anchor(anchor, {"base": lab, "hand": lab}, Q0, poses)
        out[layer] = (syn.synthesize(Q0, poses)["hand"], syn.synthesize(q_near, poses)["hand"])
        again = syn.synthesize(q_near, poses)["hand"]
        assert np.array_equal(again, out[layer][1])  # still deterministic
        syn.close()
    bg = ~np.isin(anchor["hand"].segmentation, [*lab.arm_ids, *lab.object_ids.values()])
    on, off = _l1(out[True][0], anchor["hand"].rgb, bg), _l1(out[False][0], anchor["hand"].rgb, bg)
    assert on < 0.5 * off and on < 5.0
    assert _l1(out[True][1], gt_near["hand"].rgb) < 0.8 * _l1(out[False][1], gt_near["hand"].rgb)  # 6.6 vs 13.6


def test_stats_name_the_inpainted_pixels(toy, arm_model):
    """``last_stats.holes`` is exactly the mask each view handed the inpainter, and its mean
    is the reported hole fraction (what tools/fidelity_attribution.py's holesGT replaces)."""
    from corevla.synth.inpaint import Inpainter

    class Magenta(Inpainter):
        def __call__(self, rgb, hole):
            self.seen.append(hole.copy())
            out = rgb.copy()
            out[hole] = (255, 0, 255)
            return out

    scene, poses = toy
    paint = Magenta()
    paint.seen = []
    syn = Synthesizer(["cube", "block"], ["base"], {"hand": EgoCamera(HAND, KW, RES, RES)}, arm=arm_model,
                      inpainter=paint, max_hole_fraction=1.0)
    try:
        kx, cx = exo_camera(RES)
        lab = scene.labels()
        syn.capture({"hand": scene.render(Q0, poses, KW, arm_model.camera_pose(Q0, HAND), RES, RES)}, {"hand": lab}, poses)
        syn.flush()
        syn.set_anchor({"base": scene.render(Q0, poses, kx, cx, RES, RES)}, {"base": lab}, Q0, poses)
        out = syn.synthesize(Q1, poses)  # the arm moved: the base view's old arm pixels were never seen
    finally:
        syn.close()
    stats = syn.last_stats
    assert set(stats.holes) == {"base", "hand"} and len(paint.seen) == 2
    for cam, seen in zip(["base", "hand"], paint.seen):
        hole = stats.holes[cam]
        assert hole.dtype == bool and hole.shape == (RES, RES)
        assert np.array_equal(hole, seen)
        assert stats.hole_fraction[cam] == pytest.approx(hole.mean())
        assert (out[cam][hole] == (255, 0, 255)).all()
    # one wrist capture at Q0 leaves part of the wrist view at Q1 and of the base view's arm region unseen
    assert stats.holes["hand"].any() and stats.holes["base"].any()
