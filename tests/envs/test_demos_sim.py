"""Recording demonstrations into a LeRobot v3 dataset with the real simulator and expert."""

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def _mean_rgb(img, mask):
    """The mask-weighted mean colour of an image (as fractions of R+G+B)."""
    import cv2

    small = cv2.resize(img, mask.shape[::-1], interpolation=cv2.INTER_AREA).astype(float)
    rgb = (small * mask[..., None].astype(float)).sum((0, 1))
    return rgb / rgb.sum()


def test_record_validate_load_and_resume(tmp_path):
    from corevla.data import load_dataset, validate
    from corevla.envs.langswitch.demos import record_dataset

    out = tmp_path / "demos"
    counts = record_dataset(out, episodes_per_skill=1, skills=["pick"], camera_size=64)
    assert counts == {"pick": 1}
    validate(out)
    ds = load_dataset(out)
    arrays = ds.frames
    assert ds.num_episodes == 1 and ds.num_frames > 50 and ds.fps == 20
    assert ds.episode_task[0].startswith(("pick up", "put the", "move the"))
    assert arrays["observation.images.base"].shape[1:] == (64, 64, 3)
    assert arrays["observation.state"].shape[1] == 7 and arrays["action"].shape[1] == 7
    # state follows the commanded joint targets (a real rollout, not noise)
    st, act = arrays["observation.state"], arrays["action"]
    assert np.mean(np.abs(st[1:, :6] - act[:-1, :6])) < 0.05
    # a rerun finds the episode and records nothing new
    assert record_dataset(out, episodes_per_skill=1, skills=["pick"], camera_size=64) == {"pick": 1}


def test_object_masks_mark_the_named_cube(tmp_path):
    """The keypoint labels: the named cube's first-frame mask lies on pixels of its colour."""
    from corevla.cli import main
    from corevla.data import load_dataset
    from corevla.envs.langswitch.demos import record_dataset
    from corevla.envs.langswitch.instructions import COLORS, parse
    from corevla.envs.langswitch.object_masks import first_grasp, record_object_masks

    out = tmp_path / "demos"
    record_dataset(out, episodes_per_skill=1, skills=["pick"], camera_size=64)
    d = np.load(record_object_masks(out, tmp_path / "masks.npz", grid=32, progress=False))
    # the CLI on the finished dataset records nothing new and writes the same masks beside it
    assert main(["data", "langswitch", "--episodes-per-skill", "1", "--skills", "pick", "--camera-size", "64",
                 "--out", str(out), "--object-masks"]) == 0
    assert np.array_equal(np.load(out / "object_masks.npz")["masks"], d["masks"])
    ds = load_dataset(out)
    assert d["masks"].shape == (1, 2, 3, 32, 32) and d["valid"][0, 0].tolist() == [True, True, False]  # cube, marker
    assert np.isclose(d["masks"][0, 0, 0].sum(), 1.0)
    grasp = first_grasp(ds.frames["action"][:, 6])
    n = ds.num_frames
    assert grasp is not None and d["until"][0].tolist() == [[grasp, n, n], [1, 1, 1]]
    rgb = _mean_rgb(ds.frames["observation.images.base"][0], d["masks"][0, 0, 0])
    want = np.array(COLORS[parse(ds.episode_task[0]).color], float)
    assert np.argmax(rgb) == np.argmax(want)  # the dominant channel of the named colour
    assert np.linalg.norm(rgb - want / want.sum()) < 0.25


def test_takeover_episodes_start_where_the_policy_left_the_robot(tmp_path):
    """DAgger-style takeover: the (real, untrained) minivla runs first, then the expert
    takes over from that state; only the expert's frames are recorded, with the named
    cube's live per-frame masks."""
    import json

    from corevla.data import load_dataset
    from corevla.data.schema import SOURCES_PATH
    from corevla.envs.langswitch.demos import record_dataset, takeover_query
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.instructions import COLORS, parse
    from corevla.envs.langswitch.object_masks import part_path, record_object_masks, write_object_masks
    from corevla.policy.minivla import MiniVLAPolicy
    from corevla.policy.minivla.weights import save_weights

    pol = MiniVLAPolicy.untrained(seed=0)
    ckpt = tmp_path / "untrained.safetensors"
    save_weights(ckpt, pol.model, pol.normalizer, pol.cfg, {"step": 0})
    out = tmp_path / "takeover"
    seed = 300_000
    assert record_dataset(out, 1, skills=["push"], seed_start=seed, takeover_policy=str(ckpt), takeover_max_query=2,
                          object_masks=True) == {"push": 1}
    src = [json.loads(line) for line in (out / SOURCES_PATH).read_text().splitlines()]
    kept = src[0]["extra"]
    assert kept["takeover_query"] == takeover_query(kept["seed"], 2) and kept["takeover_policy"].startswith("minivla@")
    ds = load_dataset(out)
    env = LangSwitchEnv(camera_size=128)
    try:
        env.reset(kept["seed"])
        home = env.proprio()
    finally:
        env.close()
    first = ds.frames["observation.state"][0]
    assert np.abs(first[:6] - home[:6]).max() > 1e-3  # the policy moved the arm before the takeover
    assert ds.num_frames > 20
    # live masks: every frame, both cameras, on pixels of the named colour
    m = np.load(write_object_masks(out))
    assert str(m["format"]) == "frames" and m["index"].shape == (ds.num_frames, 2, 3)
    assert m["episode_length"].tolist() == [ds.num_frames]
    cube = m["index"][:, :, 0]
    assert (cube[:, 0] >= 0).mean() > 0.8  # the static camera sees the cube nearly throughout
    assert (cube[:, 1] >= 0).sum() > 10  # the wrist camera during the approach, not only at frame 0
    assert not (m["index"][:, :, 1:] >= 0).any()  # push names one object
    want = np.array(COLORS[parse(ds.episode_task[0]).color], float)
    for cam, key in enumerate(("base", "wrist")):
        seen = np.nonzero(cube[:, cam] >= 0)[0]
        f = int(seen[len(seen) // 2])
        img = ds.frames[f"observation.images.{key}"][f]
        # at 32x32 the cube's cells mix with the table: the mask's colour departs from the
        # image's mean colour toward the named colour
        towards = _mean_rgb(img, m["maps"][cube[f, cam]]) - _mean_rgb(img, np.ones((32, 32)))
        named = want / want.sum() - 1 / 3
        assert towards @ named / (np.linalg.norm(towards) * np.linalg.norm(named)) > 0.5, (key, f, towards)
    # without live masks, a takeover episode gets none (the reset scene is not its scene)
    part_path(out, "push", kept["seed"]).unlink()
    with pytest.raises(ValueError, match="takeover episodes"):
        write_object_masks(out)
    with pytest.raises(ValueError, match="takeover episodes"):
        record_object_masks(out, tmp_path / "masks.npz", progress=False)
    with pytest.raises(ValueError, match="1 <= min <= max"):
        record_dataset(out, 1, skills=["push"], takeover_policy=str(ckpt), takeover_max_query=0)
    with pytest.raises(ValueError, match="1 <= min <= max"):
        record_dataset(out, 1, skills=["push"], takeover_policy=str(ckpt), takeover_min_query=5, takeover_max_query=4)


def test_live_masks_slot_0_follows_the_cube_the_expert_handles(env):
    """A pyramid's live masks: slot 0 marks base b while the expert moves it beside base a
    (the same map as slot 2, b's own), then the top cube as it is carried onto the bases."""
    from corevla.envs.langswitch.demos import record_episode
    from corevla.envs.langswitch.planner import Planner

    frames, text, reason, fm = record_episode(env, Planner(env), "stack", 2, masks=True)
    assert frames is not None, reason
    index = np.stack(fm.index)  # [T, n_cam, 3]
    base0, base2 = index[0, 0, 0], index[0, 0, 2]  # the static camera, frame 0: slot 0 and b
    assert base0 >= 0 and base2 >= 0 and np.array_equal(fm.maps[base0], fm.maps[base2])
    last0, last2 = index[-1, 0, 0], index[-1, 0, 2]
    assert last0 >= 0 and not np.array_equal(fm.maps[last0], fm.maps[last2])


def test_fork_snippets_label_the_policys_states_and_leave_its_rollout_alone(tmp_path):
    """Per-query expert labels: before queries 0 and 2 of the (real, untrained) minivla's
    rollout a 6-step expert snippet is recorded from a snapshot and undone; the rollout goes
    on from where it was (its state at query 2 matches a rollout never forked)."""
    import json

    from corevla.bench.controllers import PolicyController
    from corevla.data import load_dataset
    from corevla.data.schema import SOURCES_PATH
    from corevla.envs.langswitch.demos import FORK_STRIDE, episode_id, record_dataset
    from corevla.envs.langswitch.env import GRIPPER_OPEN, LangSwitchEnv
    from corevla.envs.langswitch.object_masks import write_object_masks
    from corevla.envs.langswitch.pairs import draw_instructions
    from corevla.policy.minivla import MiniVLAPolicy
    from corevla.policy.minivla.weights import save_weights
    from corevla.policy.registry import load_policy

    pol = MiniVLAPolicy.untrained(seed=0)
    ckpt = tmp_path / "untrained.safetensors"
    save_weights(ckpt, pol.model, pol.normalizer, pol.cfg, {"step": 0})
    out, seed = tmp_path / "forks", 300_000
    with pytest.raises(ValueError, match="give takeover_policy"):
        record_dataset(out, 1, skills=["push"], fork_every=2)
    with pytest.raises(ValueError, match="takeover_max_query < 1000"):
        record_dataset(out, 1, skills=["push"], takeover_policy=str(ckpt), takeover_max_query=1000, fork_every=2)
    assert record_dataset(out, 1, skills=["push"], seed_start=seed, takeover_policy=str(ckpt), takeover_max_query=3,
                          fork_every=2, fork_length=6, object_masks=True) == {"push": 1}
    src = [json.loads(line) for line in (out / SOURCES_PATH).read_text().splitlines()]
    assert [s["extra"]["fork_query"] for s in src] == [0, 2]
    assert [s["episode_id"] for s in src] == [episode_id("push", seed) * FORK_STRIDE + q for q in (0, 2)]
    ds = load_dataset(out)
    assert ds.episode_to.tolist() == [6, 12]
    state = ds.frames["observation.state"]

    # the same rollout, never forked, on the same seed and policy noise
    env = LangSwitchEnv(camera_size=128)
    try:
        ins = draw_instructions(seed, "push")[0]
        env.reset(seed, ins)
        home = env.proprio()
        ctrl = PolicyController(load_policy(str(ckpt)))  # as the recorder loads it
        ctrl.start(env, ins, seed)
        for _ in range(2 * ctrl.n_exec):
            env.step(ctrl.act())
        at_q2 = env.proprio()
        # snapshot / restore: exact back, and the same actions land (nearly) where they did.
        # Gentle targets near the arm's pose: the untrained policy's own (jumps of 2-3 rad) can
        # strike the table, and contact amplifies the solver's ~3e-5 warm-start difference
        # after a restore into centimetres (seen on an Intel Xeon, not on AMD EPYC).
        snap = env.snapshot()
        acts = [np.concatenate([at_q2[:6] + 0.01 * (k + 1), [GRIPPER_OPEN]]).astype(np.float32) for k in range(8)]
        for a in acts:
            env.step(a)
        end, cubes = env.proprio(), env.view().cube_pos.copy()
        env.restore(snap)
        assert np.array_equal(env.proprio(), at_q2)
        for a in acts:
            env.step(a)
        assert np.abs(env.proprio() - end).max() < 5e-3 and np.abs(env.view().cube_pos - cubes).max() < 1e-3
    finally:
        env.close()
    assert np.allclose(state[0], home, atol=1e-5)  # the first snippet starts at the reset scene
    moved = np.abs(at_q2[:6] - home[:6]).max()
    assert moved > 1e-3
    assert np.abs(state[6][:6] - at_q2[:6]).max() < min(5e-3, 0.2 * moved)  # the fork at query 0 was undone
    m = np.load(write_object_masks(out))  # each snippet has its live masks
    assert m["episode_length"].tolist() == [6, 6]
    # training draws only the frames of a cut-off snippet whose chunk lies inside it
    from corevla.policy.minivla.data import load_training_frames
    from corevla.policy.minivla.train import batch_pool

    q = load_training_frames(out, ("base", "wrist"), progress=False)
    assert [x.tolist() for x in q.fork_snippets()] == [[True, True], [True, True]]
    assert batch_pool([q], (), horizon=4).tolist() == [0, 1, 2, 6, 7, 8]
    assert batch_pool([q], (), horizon=16).tolist() == [0, 6]
    assert batch_pool([q], ()).tolist() == list(range(12))
    assert batch_pool([q], (), horizon=4, snippet_skip=2).tolist() == [2, 8]
    assert batch_pool([q], (), snippet_skip=4).tolist() == [4, 5, 10, 11]
    assert batch_pool([q], (), horizon=16, snippet_skip=4).tolist() == [0, 6]  # one frame is always kept


def test_a_face_hint_sends_the_second_base_to_that_face_and_sticky_forks_use_it(env):
    """ScriptedExpert(face_hint=): a pyramid's second base goes on the anchor's face closest
    to the hint (at seed 2 every face is free, so the opposite hint gives the opposite
    face); record_fork_snippets(sticky=True) runs its forks with the reset scene's face."""
    from corevla.envs.langswitch.demos import record_fork_snippets
    from corevla.envs.langswitch.expert import ScriptedExpert
    from corevla.envs.langswitch.pairs import draw_instructions
    from corevla.envs.langswitch.planner import Planner
    from corevla.policy.minivla import MiniVLAPolicy

    ins = draw_instructions(2, "stack")[0]
    env.reset(2, ins)
    face = ScriptedExpert(env, ins).base_face()
    assert np.allclose(ScriptedExpert(env, ins, face_hint=face).base_face(), face)
    assert ScriptedExpert(env, ins, face_hint=-face).base_face() @ face < -0.99
    from corevla.envs.langswitch.env import LangSwitchEnv

    env128 = LangSwitchEnv(camera_size=128)  # the policy's resolution
    try:
        snippets, _, reason = record_fork_snippets(env128, Planner(env128), "stack", 2, MiniVLAPolicy.untrained(seed=0),
                                                   every=1, length=3, max_query=2, sticky=True)
    finally:
        env128.close()
    assert [q for q, _, _ in snippets] == [0, 1] and all(len(f["action"]) == 3 for _, f, _ in snippets), reason
