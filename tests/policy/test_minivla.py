"""minivla: the bundled small VLA (issue 3).

Everything here runs the real network with the real frozen encoders (EfficientNet-Lite0,
all-MiniLM-L6-v2) on a tiny synthetic dataset: joint 0 of the target is +0.3 rad for
"push the red cube" and -0.3 rad for "push the blue cube", the image shows a square of
that colour, the gripper closes half way through each episode.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from corevla.policy.minivla import MiniVLAConfig, MiniVLAPolicy, TrainConfig, load_policy
from corevla.policy.minivla.data import load_training_frames
from corevla.policy.minivla.normalization import Normalizer
from corevla.policy.minivla.train import main as train_main
from corevla.policy.minivla.train import train, vision_feature_cache
from corevla.policy.minivla.weights import TRAIN_STATE_FILE, WEIGHTS_FILE, load_weights
from corevla.policy.protocol import Policy, check_output
from corevla.types import Observation

torch.set_num_threads(1)

COLORS = {"red": (220, 30, 30), "blue": (30, 30, 220)}
OFFSET = 0.3


def make_frames(seed: int, episodes: int = 12, length: int = 6) -> dict:
    rng = np.random.default_rng(seed)
    n = episodes * length
    imgs = {k: np.full((n, 128, 128, 3), 60, np.uint8) for k in ("base", "wrist")}
    state = np.zeros((n, 7), np.float32)
    action = np.zeros((n, 7), np.float32)
    tasks = {}
    for e in range(episodes):
        col = ("red", "blue")[e % 2]
        tasks[e] = f"push the {col} cube"
        q0 = rng.normal(0, 0.3, 6)
        for t in range(length):
            i = e * length + t
            x, y = (int(v) for v in rng.integers(5, 100, 2))
            imgs["base"][i, y : y + 20, x : x + 20] = COLORS[col]
            imgs["wrist"][i] = rng.integers(40, 80, (128, 128, 3))
            state[i, :6] = q0 + 0.02 * t
            action[i, :6] = state[i, :6]
            action[i, 0] += OFFSET if col == "red" else -OFFSET
            action[i, 6] = 0.8 * (t >= length // 2)
    return dict(images=imgs, state=state, action=action, episode_index=np.repeat(np.arange(episodes), length),
                tasks=tasks)


def obs_of(frames: dict, i: int) -> Observation:
    return Observation(images={k: v[i] for k, v in frames["images"].items()}, state=frames["state"][i])


def fast_config(**kw) -> TrainConfig:
    base = dict(steps=60, batch_size=16, warmup_steps=5, lr=1e-3, ckpt_every=1000, log_every=10)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def frames():
    return make_frames(0)


@pytest.fixture(scope="module")
def trained(frames, tmp_path_factory):
    """A checkpoint trained for 60 steps on the synthetic set, and its training summary."""
    out = tmp_path_factory.mktemp("minivla") / "ckpt"
    res = train(frames, out, config=fast_config(), progress=False)
    return out, res


@pytest.fixture(scope="module")
def policy(trained):
    return load_policy(trained[0], seed=0)


# --------------------------------------------------------------------------- inference


def test_policy_protocol_shapes_and_metadata(policy, frames):
    assert isinstance(policy, Policy)
    m = policy.metadata
    assert m.name.startswith("minivla@") and len(m.name) == len("minivla@") + 12
    assert (m.action_dim, m.chunk_length, m.state_dim) == (7, 16, 7)
    assert 0 < m.executed_steps < m.chunk_length
    assert m.image_keys == ("base", "wrist") and m.image_size == (128, 128)
    assert m.latent_dim == policy.cfg.expert_width and m.delta_actions is False
    out = policy.infer(obs_of(frames, 0), "push the red cube", samples=3, noise=0)
    check_output(out, m, 3)
    assert out.actions.dtype == np.float32 and out.latent.dtype == np.float32
    assert out.latent.shape == (3, m.latent_dim)


def test_same_noise_is_bit_identical(policy, frames):
    o = obs_of(frames, 3)
    a = policy.infer(o, "push the blue cube", samples=4, noise=11)
    b = policy.infer(o, "push the blue cube", samples=4, noise=11)
    c = policy.infer(o, "push the blue cube", samples=4, noise=torch.Generator().manual_seed(11))
    for x in (b, c):
        assert np.array_equal(a.actions, x.actions) and np.array_equal(a.latent, x.latent)


def test_different_noise_gives_different_samples(policy, frames):
    o = obs_of(frames, 3)
    a = policy.infer(o, "push the blue cube", samples=4, noise=1)
    b = policy.infer(o, "push the blue cube", samples=4, noise=2)
    assert np.abs(a.actions - b.actions).max() > 1e-3
    assert np.abs(a.latent - b.latent).max() > 1e-4
    # the K samples of one query are distinct draws
    assert np.abs(a.actions[0] - a.actions[1]).max() > 1e-3


def test_generator_stream_advances_and_continues(policy, frames):
    """One generator used twice == the first and second query of that stream."""
    o = obs_of(frames, 1)
    g = torch.Generator().manual_seed(5)
    first = policy.infer(o, "push the red cube", samples=2, noise=g)
    second = policy.infer(o, "push the red cube", samples=2, noise=g)
    assert not np.array_equal(first.actions, second.actions)
    again = policy.infer(o, "push the red cube", samples=2, noise=5)
    assert np.array_equal(first.actions, again.actions)


def test_rng_state_save_and_restore(policy, frames):
    o = obs_of(frames, 2)
    policy.reset(seed=123)
    saved = policy.get_rng_state()
    assert isinstance(saved, bytes)
    a1 = policy.infer(o, "push the red cube", samples=2)
    a2 = policy.infer(o, "push the red cube", samples=2)
    assert not np.array_equal(a1.actions, a2.actions)  # the stream advanced
    policy.set_rng_state(saved)
    assert np.array_equal(policy.infer(o, "push the red cube", samples=2).actions, a1.actions)
    assert np.array_equal(policy.infer(o, "push the red cube", samples=2).actions, a2.actions)
    policy.reset(seed=123)
    assert np.array_equal(policy.infer(o, "push the red cube", samples=2).actions, a1.actions)
    with pytest.raises(ValueError, match="RNG state"):
        policy.set_rng_state(b"not a state")


def test_k_samples_share_one_prefix_pass(policy, frames, monkeypatch):
    """K=8 runs the frozen encoders and the prefix once, and the expert on a batch of 8."""
    calls = {"vision": 0, "prefix": 0, "expert_batches": []}
    vision_forward, embed_prefix = policy.vision.forward, policy.model.embed_prefix

    def count_vision(x):
        calls["vision"] += 1
        return vision_forward(x)

    def count_prefix(*a, **k):
        calls["prefix"] += 1
        return embed_prefix(*a, **k)

    monkeypatch.setattr(policy.vision, "forward", count_vision)
    monkeypatch.setattr(policy.model, "embed_prefix", count_prefix)
    hook = policy.model.action_out_proj.register_forward_pre_hook(
        lambda mod, inp: calls["expert_batches"].append(inp[0].shape[0])
    )
    try:
        policy.infer(obs_of(frames, 0), "push the red cube", samples=8, noise=0)
    finally:
        hook.remove()
    assert calls["vision"] == 1 and calls["prefix"] == 1
    assert calls["expert_batches"] == [8] * policy.cfg.euler_steps


def test_sample_k_of_a_batch_equals_the_kth_draw(policy, frames):
    """Sample 0 of K=8 is the K=1 answer with the same seed: the samples are independent
    given the shared prefix (the block structure of the joint attention) and sample k
    takes the k-th noise draw."""
    o = obs_of(frames, 4)
    one = policy.infer(o, "push the blue cube", samples=1, noise=9)
    eight = policy.infer(o, "push the blue cube", samples=8, noise=9)
    np.testing.assert_allclose(eight.actions[:1], one.actions, atol=1e-5)
    np.testing.assert_allclose(eight.latent[:1], one.latent, atol=1e-5)


def test_per_step_latents_pool_to_the_policy_latent(policy, frames):
    """sample(per_step=True) returns one chunk-mean latent per Euler step; their mean is
    the latent infer() reports (latent_pool="all") and the actions are the same."""
    o = obs_of(frames, 5)
    out = policy.infer(o, "push the red cube", samples=3, noise=4)
    gen = torch.Generator().manual_seed(4)
    cfg = policy.cfg
    eps = torch.stack([torch.randn(cfg.chunk_length, cfg.action_dim, generator=gen) for _ in range(3)])
    with torch.inference_mode():
        prefix, bias = policy.embed_prefix(o, "push the red cube")
        x, steps = policy.model.sample(prefix, bias, eps[None], per_step=True)
        x0, pooled = policy.model.sample(prefix, bias, eps[None])
    assert steps.shape == (1, 3, cfg.euler_steps, cfg.expert_width)
    assert torch.equal(x, x0)
    np.testing.assert_allclose(policy.model.pool_steps(steps[0].numpy()), out.latent, atol=1e-6)
    np.testing.assert_allclose(pooled[0].numpy(), out.latent, atol=1e-6)
    assert (steps[0, :, 0] - steps[0, :, -1]).abs().max() > 1e-4  # the steps do differ


def test_expert_kv_buffer_equals_joint_attention_over_the_concatenation(policy):
    """The expert writes each pass's chunk keys/values into the tail of a buffer whose
    prefix part is filled once per query; reused over passes it must give exactly the
    attention over [prefix KV ; this pass's chunk KV] (pi0's joint attention)."""
    blk = policy.model.expert_blocks[0]
    g = torch.Generator().manual_seed(3)
    prefix = torch.randn(1, 20, policy.cfg.prefix_width, generator=g)
    kv = blk.cache(prefix, 3, 16)
    pk, pv = blk.prefix_kv(prefix).view(1, 20, 2, blk.h, blk.d).permute(2, 0, 3, 1, 4)
    with torch.no_grad():
        for _ in range(2):  # the second pass overwrites the first pass's chunk slots
            x = torch.randn(3, 16, policy.cfg.expert_width, generator=g)
            q, k, v = blk.qkv(blk.ln1(x)).view(3, 16, 3, blk.h, blk.d).permute(2, 0, 3, 1, 4)
            keys, values = torch.cat([pk.expand(3, -1, -1, -1), k], 2), torch.cat([pv.expand(3, -1, -1, -1), v], 2)
            y = torch.nn.functional.scaled_dot_product_attention(q, keys, values)
            y = x + blk.o(y.transpose(1, 2).reshape(3, 16, -1))
            want = y + blk.mlp(blk.ln2(y))
            torch.testing.assert_close(blk(x, kv, None), want, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="fewer than the chunk"):
        blk(torch.randn(3, 16, policy.cfg.expert_width), blk.cache(prefix[:, :5], 3, 0), None)


def test_bad_inputs_get_clear_errors(policy, frames):
    o = obs_of(frames, 0)
    with pytest.raises(ValueError, match="wrist"):
        policy.infer(Observation(images={"base": o.images["base"]}, state=o.state), "push the red cube")
    with pytest.raises(ValueError, match=r"uint8 \(128, 128, 3\)"):
        policy.infer(Observation(images={**o.images, "base": o.images["base"][:64]}, state=o.state), "push")
    with pytest.raises(ValueError, match="state"):
        policy.infer(Observation(images=o.images, state=np.zeros(6)), "push the red cube")
    with pytest.raises(ValueError, match="samples"):
        policy.infer(o, "push the red cube", samples=0)
    with pytest.raises(TypeError, match="noise"):
        policy.infer(o, "push the red cube", noise=1.5)
    with pytest.raises(ValueError, match="instruction"):
        policy.infer(o, "  ")
    with pytest.raises(ValueError, match="text_max_tokens"):
        policy.infer(o, " ".join(["cube"] * 40))


# --------------------------------------------------------------------------- data and normalisation


def test_chunk_targets_pad_with_the_episode_last_action(frames):
    f = load_training_frames(frames, ("base", "wrist"))
    idx = f.chunk_index(16)
    # episode 0 has rows 0..5: chunk of row 0 = 0..5 then 5 repeated; never row 6 (episode 1)
    assert idx[0].tolist() == [0, 1, 2, 3, 4, 5] + [5] * 10
    assert idx[5].tolist() == [5] * 16
    assert idx[6].tolist() == [6, 7, 8, 9, 10, 11] + [11] * 10
    assert f.frame_tasks()[0] == ["push the blue cube", "push the red cube"]


def test_non_contiguous_episodes_are_rejected(frames):
    ep = frames["episode_index"].copy()
    ep[12:18] = 0  # episode 0 at rows 0..5 and again at rows 12..17
    bad = dict(frames, episode_index=ep)
    with pytest.raises(ValueError, match="contiguous"):
        load_training_frames(bad, ("base", "wrist"))


def test_normaliser_round_trip_and_relative_arm_targets(frames):
    f = load_training_frames(frames, ("base", "wrist"))
    idx = f.chunk_index(16)
    norm = Normalizer.fit(f.state, f.action, idx, relative_dims=6)
    chunk = torch.from_numpy(f.action[idx])
    state = torch.from_numpy(f.state)
    z = norm.chunk_to_target(chunk, state)
    assert torch.allclose(z.reshape(-1, 7).mean(0), torch.zeros(7), atol=1e-4)
    np.testing.assert_allclose(norm.target_to_chunk(z, state).numpy(), chunk.numpy(), atol=1e-5)
    # arm targets are modelled relative to the state: joint 0 target mean is +-OFFSET (+ small drift)
    rel0 = (chunk[..., 0] - state[:, None, 0]).numpy()
    assert abs(float(norm.target_mean[0]) - rel0.mean()) < 1e-5
    assert float(norm.target_std[0]) == pytest.approx(rel0.std(), rel=1e-4)


# --------------------------------------------------------------------------- training


def test_training_lowers_the_loss_and_learns_the_instruction(trained, policy, frames):
    _, res = trained
    losses = [v for _, v in res["losses"]]
    assert len(losses) == 60
    assert np.mean(losses[-10:]) < 0.85 * np.mean(losses[:5])
    # same observation, two instructions: joint 0 moves the way the instruction says
    o = obs_of(frames, 0)
    red = policy.infer(o, "push the red cube", samples=8, noise=0).actions[:, 0, 0].mean() - o.state[0]
    blue = policy.infer(o, "push the blue cube", samples=8, noise=0).actions[:, 0, 0].mean() - o.state[0]
    assert red - blue > OFFSET  # the true gap is 2 * OFFSET


def test_checkpoint_contents(trained, frames):
    out, res = trained
    cfg, model_sd, norm, info, sha = load_weights(out)
    assert cfg == MiniVLAConfig()
    assert info["step"] == 60 and info["frames"] == len(frames["state"]) and info["tasks"] == 2
    f = load_training_frames(frames, ("base", "wrist"))
    ref = Normalizer.fit(f.state, f.action, f.chunk_index(cfg.chunk_length), cfg.relative_dims)
    for k, v in ref.state_dict().items():
        assert torch.equal(getattr(norm, k), v), k
    # only the trainable network ships: no frozen-encoder tensors, far under 50 MB
    assert all(not k.startswith(("vision.", "text.")) for k in model_sd)
    size = (out / WEIGHTS_FILE).stat().st_size
    assert size < 50e6
    n_params = sum(v.numel() for v in model_sd.values())
    assert n_params * 4 <= size < n_params * 4 + 1e6


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(frames, tmp_path):
    cfg = fast_config(steps=8, ckpt_every=4)
    full = train(frames, tmp_path / "full", config=cfg, progress=False)
    part = train(frames, tmp_path / "part", config=cfg, stop_after=4, progress=False)
    assert part["step"] == 4 and load_weights(tmp_path / "part")[3]["step"] == 4
    rest = train(frames, tmp_path / "part", config=cfg, progress=False)  # resumes at step 4
    assert rest["step"] == 8 and [s for s, _ in rest["losses"]] == list(range(1, 9))
    assert rest["losses"] == full["losses"]
    _, sd_full, *_ = load_weights(tmp_path / "full")
    _, sd_part, *_ = load_weights(tmp_path / "part")
    assert sd_full.keys() == sd_part.keys()
    for k in sd_full:
        assert torch.equal(sd_full[k], sd_part[k]), k
    # a finished run is not trained further; a changed setting is refused
    again = train(frames, tmp_path / "part", config=cfg, progress=False)
    assert again["step"] == 8 and again["losses"] == full["losses"]
    with pytest.raises(ValueError, match="different settings"):
        train(frames, tmp_path / "part", config=replace(cfg, lr=5e-4), progress=False)


def _split(frames: dict, rows: slice) -> dict:
    return {"images": {k: v[rows] for k, v in frames["images"].items()}, "state": frames["state"][rows],
            "action": frames["action"][rows], "episode_index": frames["episode_index"][rows], "tasks": frames["tasks"]}


def test_several_sources_train_as_their_concatenation(frames, tmp_path):
    """demonstrations + takeover episodes: a list of sources is one training set, episode
    boundaries kept (chunks never cross from one source into the next)."""
    from corevla.policy.minivla.data import concat_frames

    a, b = _split(frames, slice(0, 30)), _split(frames, slice(30, 72))
    keys = ("base", "wrist")
    whole = load_training_frames(frames, keys)
    both = concat_frames([load_training_frames(a, keys), load_training_frames(b, keys)])
    assert np.array_equal(both.chunk_index(16), whole.chunk_index(16))
    assert both.episode_task == whole.episode_task and both.fingerprint() != whole.fingerprint()
    cfg = fast_config(steps=6)
    ref = train(frames, tmp_path / "one", config=cfg, progress=False)
    two = train([a, b], tmp_path / "two", config=cfg, progress=False)
    np.testing.assert_allclose([v for _, v in two["losses"]], [v for _, v in ref["losses"]], rtol=1e-3)
    # live per-frame masks label the second source only: its keypoints get the extra loss
    fb = load_training_frames(b, keys)
    lengths = fb.episode_to - fb.episode_from
    index = np.full((fb.num_frames, 2, 3), -1, np.int32)
    index[:, 0, 0] = np.arange(fb.num_frames)
    maps = np.full((fb.num_frames, 32, 32), 1 / 1024, np.float16)
    np.savez(tmp_path / "b_masks.npz", format="frames", maps=maps, index=index, episode_length=lengths,
             episode_index=np.arange(len(lengths)), cameras=np.array(keys))
    masked = train([a, b], tmp_path / "masked", config=cfg, progress=False, object_masks=[None, tmp_path / "b_masks.npz"])
    extra = np.array([v for _, v in masked["losses"]]) - np.array([v for _, v in two["losses"]])
    assert np.all(np.isfinite(extra)) and extra.max() > 0.1 * cfg.keypoint_mask_weight  # a flat target: CE >= log 1024
    with pytest.raises(ValueError, match="object-mask files for 2 data sources"):
        train([a, b], tmp_path / "bad", config=cfg, progress=False, object_masks=[None, None, None])
    small = _split(make_frames(1, episodes=2), slice(0, 12))
    small["state"] = small["state"][:, :6]
    with pytest.raises(ValueError, match="disagree"):
        concat_frames([load_training_frames(a, keys), load_training_frames(small, keys)])


def test_dropped_episodes_never_reach_a_batch(frames, tmp_path):
    """drop_episodes ("SOURCE=REGEX", --drop DIR=REGEX) leaves a source's matching episodes
    out of the batches and the normaliser: dropping every blue episode (joint 0 at -0.3 rad)
    moves joint 0's target mean to about +0.3; the setting is part of the run."""
    from corevla.policy.minivla.train import _drop_specs, batch_pool

    keys = ("base", "wrist")
    a, b = _split(frames, slice(0, 30)), _split(frames, slice(30, 72))
    parts = [load_training_frames(a, keys), load_training_frames(b, keys)]
    pool = batch_pool(parts, ("1=blue",))
    kept_b = [t for t in parts[1].episode_task if "blue" not in t]
    assert len(pool) == 30 + 6 * len(kept_b)
    rows_b = pool[pool >= 30] - 30
    assert all("blue" not in parts[1].episode_task[np.searchsorted(parts[1].episode_to, r, "right")] for r in rows_b)
    assert np.array_equal(batch_pool(parts, ()), np.arange(72))
    with pytest.raises(ValueError, match="names source 2"):
        batch_pool(parts, ("2=blue",))
    with pytest.raises(ValueError, match="leaves no frame"):
        batch_pool(parts, ("0=cube", "1=cube"))
    with pytest.raises(ValueError, match="SOURCE=REGEX"):
        fast_config(drop_episodes=("blue",))
    with pytest.raises(ValueError, match="bad regex"):
        fast_config(drop_episodes=("0=(",))
    assert _drop_specs([f"{tmp_path}/b/=^push the blue"], [str(tmp_path / "a"), str(tmp_path / "b")]) == ("1=^push the blue",)
    with pytest.raises(ValueError, match="not one of the --data"):
        _drop_specs([f"{tmp_path}/c=blue"], [str(tmp_path / "a")])

    cfg = fast_config(steps=4, drop_episodes=("0=blue",))
    res = train(frames, tmp_path / "red", config=cfg, progress=False)
    _, _, norm, info, _ = load_weights(tmp_path / "red")
    assert info["frames_trained_on"] == 36 and info["frames"] == 72
    assert float(norm.target_mean[0]) > 0.25
    red = np.flatnonzero(np.array(["red" in frames["tasks"][e] for e in frames["episode_index"]]))
    np.testing.assert_allclose(norm.action_mean.numpy(), frames["action"][red].mean(0), rtol=1e-6, atol=1e-7)
    train(frames, tmp_path / "all", config=fast_config(steps=4), progress=False)
    _, _, norm_all, _, _ = load_weights(tmp_path / "all")
    assert abs(float(norm_all.target_mean[0])) < 0.1
    assert json.loads((tmp_path / "red" / "train_config.json").read_text())["drop_episodes"] == ["0=blue"]
    with pytest.raises(ValueError, match="different settings"):
        train(frames, tmp_path / "red", config=replace(cfg, steps=8, drop_episodes=()), progress=False)
    assert res["step"] == 4


def test_source_weights_set_each_sources_share_of_the_batches(frames, tmp_path):
    """source_weights ("SOURCE=W", --source-weight DIR=W) draws a source's frames W times as
    often: weighting the 42-frame second source by 5 against the 30-frame first gives it
    210/240 of the mass, the seeded draws follow, and the run records the shares."""
    from corevla.policy.minivla.train import _source_specs, batch_pool, batch_weights

    keys = ("base", "wrist")
    a, b = _split(frames, slice(0, 30)), _split(frames, slice(30, 72))
    parts = [load_training_frames(a, keys), load_training_frames(b, keys)]
    pool = batch_pool(parts, ())
    w, share = batch_weights(parts, pool, ())
    assert w is None and share == [round(30 / 72, 4), round(42 / 72, 4)]
    w, share = batch_weights(parts, pool, ("1=5",))
    assert share == [0.125, 0.875] and w.shape == (72,) and float(w[:30].sum()) == 30 and float(w[30:].sum()) == 210
    draws = pool[torch.multinomial(w, 20_000, replacement=True, generator=torch.Generator().manual_seed(0)).numpy()]
    assert abs((draws >= 30).mean() - 0.875) < 0.01
    with pytest.raises(ValueError, match="names source 2"):
        batch_weights(parts, pool, ("2=3",))
    for bad in ("1", "1=0", "1=-2", "1=x", "one=2", "1=inf"):
        with pytest.raises(ValueError, match="SOURCE=W with W > 0"):
            fast_config(source_weights=(bad,))
    with pytest.raises(ValueError, match="weights a source twice"):
        fast_config(source_weights=("0=2", "0=3"))
    data = [str(tmp_path / "a"), str(tmp_path / "b")]
    assert _source_specs([f"{tmp_path}/b/=3"], data, "--source-weight", "W", "W/demos40x=2") == ("1=3",)
    with pytest.raises(ValueError, match="expected DIR=W"):
        _source_specs([f"{tmp_path}/b"], data, "--source-weight", "W", "W/demos40x=2")

    cfg = fast_config(steps=4)
    plain = train([a, b], tmp_path / "plain", config=cfg, progress=False)
    heavy = train([a, b], tmp_path / "heavy", config=replace(cfg, source_weights=("1=5",)), progress=False)
    assert [v for _, v in heavy["losses"]] != [v for _, v in plain["losses"]]
    _, _, _, info, _ = load_weights(tmp_path / "heavy")
    assert info["source_share"] == [0.125, 0.875]
    assert json.loads((tmp_path / "heavy" / "train_config.json").read_text())["source_weights"] == ["1=5"]
    with pytest.raises(ValueError, match="different settings"):
        train([a, b], tmp_path / "heavy", config=replace(cfg, steps=8), progress=False)


def test_train_command_on_a_lerobot_v3_dataset(frames, tmp_path):
    """`corevla train` entry point reading a dataset written by corevla.data (image storage)."""
    from corevla.data import DatasetWriter, langswitch_features

    root = tmp_path / "ds"
    w = DatasetWriter(root, langswitch_features(128, 128, storage="image"), 20, "xarm6")
    for e in range(2):
        rows = slice(e * 6, (e + 1) * 6)
        w.add_episode(
            {"observation.images.base": frames["images"]["base"][rows],
             "observation.images.wrist": frames["images"]["wrist"][rows],
             "observation.state": frames["state"][rows], "action": frames["action"][rows]},
            frames["tasks"][e], episode_id=e,
        )
    w.finalize(progress=False)
    loaded = load_training_frames(root, ("base", "wrist"), progress=False)
    assert loaded.images is None  # cameras are streamed, not held in memory
    assert loaded.image_hw == {"base": (128, 128), "wrist": (128, 128)}
    assert loaded.episode_task == [frames["tasks"][0], frames["tasks"][1]]
    assert np.array_equal(loaded.action, frames["action"][:12])
    assert np.array_equal(loaded.state, frames["state"][:12])
    # streamed frozen features == features of the same frames held in memory
    mem = load_training_frames({**frames, "images": {k: v[:12] for k, v in frames["images"].items()},
                                "state": frames["state"][:12], "action": frames["action"][:12],
                                "episode_index": frames["episode_index"][:12]}, ("base", "wrist"))
    cfg = MiniVLAConfig()
    f_disk = vision_feature_cache(loaded, cfg, tmp_path / "c1", batch=5, progress=False)
    f_mem = vision_feature_cache(mem, cfg, tmp_path / "c2", batch=7, progress=False)
    assert f_disk.shape == (12, 2, cfg.vision_grid**2, 40 + 112)  # blocks 4 and 10 (colour cells cached apart)
    np.testing.assert_allclose(np.asarray(f_disk, np.float32), np.asarray(f_mem, np.float32), rtol=2e-3, atol=2e-2)
    assert np.abs(np.asarray(f_disk[0], np.float32) - np.asarray(f_disk[6], np.float32)).max() > 0.1
    out = tmp_path / "ckpt"
    rc = train_main(["--data", str(root), "--out", str(out), "--steps", "3", "--batch-size", "4",
                     "--warmup-steps", "1", "--no-progress"])
    assert rc == 0
    assert (out / WEIGHTS_FILE).is_file() and (out / TRAIN_STATE_FILE).is_file()
    assert json.loads((out / "train_config.json").read_text())["steps"] == 3
    assert train_main(["--data", str(tmp_path / "nothing"), "--out", str(out), "--no-progress"]) != 0


@pytest.mark.parametrize("option", [["--steps", "-3"], ["--batch-size", "0"], ["--executed-steps", "99"]])
def test_train_cli_refuses_bad_options_in_one_line(tmp_path, capsys, option):
    """A config field out of range is a one-line error (exit 2), not a traceback, and nothing is written."""
    out = tmp_path / "ckpt"
    assert train_main(["--data", str(tmp_path), "--out", str(out), "--no-progress", *option]) == 2
    err = capsys.readouterr().err
    assert err.startswith("corevla train: error: ") and "Traceback" not in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_loads_and_infers_without_network(trained, tmp_path):
    """A fresh process with HF_HUB_OFFLINE=1 and every socket connection refused."""
    script = textwrap.dedent(
        f"""
        import socket
        def refuse(*a, **k):
            raise OSError("network access attempted")
        socket.socket.connect = refuse
        socket.socket.connect_ex = refuse
        socket.create_connection = refuse
        import numpy as np, torch
        torch.set_num_threads(1)
        from corevla.policy.minivla import load_policy
        from corevla.types import Observation
        p = load_policy({str(trained[0])!r})
        o = Observation(images={{k: np.zeros((128, 128, 3), np.uint8) for k in ("base", "wrist")}},
                        state=np.zeros(7, np.float32))
        out = p.infer(o, "push the red cube", samples=2, noise=0)
        print("OK", out.actions.shape, out.latent.shape, p.metadata.name)
        """
    )
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "OK (2, 16, 7) (2, 128)" in r.stdout


def test_rejects_a_file_that_is_not_a_minivla_checkpoint(tmp_path):
    import safetensors.torch as st

    p = tmp_path / "other.safetensors"
    st.save_file({"w": torch.zeros(2)}, str(p), metadata={"format": "something-else"})
    with pytest.raises(ValueError, match="not a minivla checkpoint"):
        load_policy(p)
    with pytest.raises(FileNotFoundError, match="corevla train"):
        load_policy(tmp_path / "missing")


def test_deployment_knobs_change_how_a_checkpoint_runs_and_its_name(trained, policy):
    cfg = policy.cfg
    p = load_policy(trained[0], seed=0, executed_steps=cfg.executed_steps // 2, euler_steps=cfg.euler_steps + 2)
    assert p.metadata.executed_steps == cfg.executed_steps // 2
    assert p.metadata.name == f"{policy.metadata.name}+euler_steps={cfg.euler_steps + 2}+executed_steps={cfg.executed_steps // 2}"
    o = Observation(images={k: np.zeros((128, 128, 3), np.uint8) for k in ("base", "wrist")}, state=np.zeros(7))
    a = policy.infer(o, "pick up the red cube", noise=3).actions
    b = p.infer(o, "pick up the red cube", noise=3).actions
    assert not np.allclose(a, b)  # more Euler steps integrate the same noise differently
    assert load_policy(trained[0], euler_steps=cfg.euler_steps).metadata.name == policy.metadata.name
    cold = load_policy(trained[0], seed=0, noise_scale=0)  # temperature 0: every sample the same chunk
    assert cold.metadata.name == f"{policy.metadata.name}+noise_scale=0.0"
    out = cold.infer(o, "pick up the red cube", samples=3, noise=3).actions
    assert np.allclose(out[0], out[1:], atol=1e-5) and not np.allclose(out[0], a)
    warm = load_policy(trained[0], seed=0, noise_scale=1.0)  # the checkpoint's own setting
    assert warm.metadata.name == policy.metadata.name
    assert np.allclose(warm.infer(o, "pick up the red cube", noise=3).actions, a)
    with pytest.raises(ValueError, match="noise_scale"):
        load_policy(trained[0], noise_scale=-1)
    with pytest.raises(ValueError, match="valid: \\['executed_steps', 'euler_steps', 'noise_scale'\\]"):
        load_policy(trained[0], chunk_length=8)
    with pytest.raises(ValueError, match="executed_steps"):
        load_policy(trained[0], executed_steps=cfg.chunk_length + 1)


def test_knobs_tool_runs_a_checkpoint_from_any_policy_argument(trained, policy, monkeypatch):
    from corevla.policy.registry import load_policy as load_any

    spec = f"{Path(__file__).resolve().parents[2] / 'tools' / 'minivla_knobs.py'}:make"
    monkeypatch.delenv("CKPT", raising=False)
    with pytest.raises(ValueError, match="needs CKPT="):
        load_any(spec)
    monkeypatch.setenv("CKPT", str(trained[0]))
    monkeypatch.setenv("NEXEC", "3")
    p = load_any(spec)
    assert p.metadata.executed_steps == 3 and p.metadata.name == f"{policy.metadata.name}+executed_steps=3"


def test_untrained_policy_for_benchmarks():
    p = MiniVLAPolicy.untrained(seed=1)
    o = Observation(images={k: np.zeros((128, 128, 3), np.uint8) for k in ("base", "wrist")}, state=np.zeros(7))
    out = p.infer(o, "pick up the red cube", samples=2, noise=0)
    check_output(out, p.metadata, 2)


def test_registry_loads_a_checkpoint_folder_or_file(trained, policy, frames):
    from corevla.policy.registry import load_policy as load_any

    out, _ = trained
    for spec in (str(out), str(out / WEIGHTS_FILE)):
        p = load_any(spec, seed=0)
        assert p.metadata.name == policy.metadata.name  # same weights, same identity (sha)


def test_subgoal_deltas_look_ahead_within_each_episode():
    from corevla.policy.minivla.data import load_training_frames

    n = 10
    state = np.arange(n, dtype=np.float32)[:, None].repeat(7, 1)
    d = {"images": {k: np.zeros((n, 32, 32, 3), np.uint8) for k in ("base", "wrist")}, "state": state,
         "action": state.copy(), "episode_index": np.array([0] * 6 + [1] * 4), "tasks": ["a", "b"]}
    f = load_training_frames(d, ("base", "wrist"))
    sg = f.subgoal_deltas((2, 5))
    assert sg.shape == (n, 14)
    assert sg[0, 0] == 2 and sg[0, 7] == 5  # frame 0: 2 and 5 frames ahead
    assert sg[4, 0] == 1 and sg[4, 7] == 1  # clipped to episode 0's last frame (5)
    assert sg[6, 0] == 2 and sg[6, 7] == 3 and sg[9, 0] == 0  # episode 1 never looks into episode 0


def test_cached_training_tokens_equal_the_inference_tokens(tmp_path):
    """Training reads EfficientNet features and colour cells from two caches; inference
    computes both live. They must be the same tokens (up to the float16 feature cache)."""
    import torch

    from corevla.policy.minivla.configuration import MiniVLAConfig
    from corevla.policy.minivla.data import load_training_frames
    from corevla.policy.minivla.encoders import colour_channels
    from corevla.policy.minivla.policy import encoders_for
    from corevla.policy.minivla.train import colour_cache, vision_feature_cache

    rng = np.random.default_rng(3)
    n = 4
    imgs = {k: rng.integers(0, 256, (n, 128, 128, 3), dtype=np.uint8) for k in ("base", "wrist")}
    d = {"images": imgs, "state": np.zeros((n, 7), np.float32), "action": np.zeros((n, 7), np.float32),
         "episode_index": np.zeros(n, int), "tasks": ["t"]}
    cfg = MiniVLAConfig()
    f = load_training_frames(d, ("base", "wrist"))
    feats = vision_feature_cache(f, cfg, tmp_path, batch=3, progress=False)
    cells = colour_cache(f, cfg, tmp_path, batch=3, progress=False)
    assert cells.dtype == np.uint8 and cells.shape == (n, 2, 64, 3 * cfg.colour_cells**2)
    train_tokens = torch.cat([torch.from_numpy(np.asarray(feats, np.float32)),
                              colour_channels(torch.from_numpy(np.asarray(cells)))], -1)
    vis, _ = encoders_for(cfg)
    live = torch.stack([vis(torch.from_numpy(np.stack([imgs["base"][i], imgs["wrist"][i]]))) for i in range(n)])
    assert live.shape == train_tokens.shape
    c = vis.feature_dim
    assert torch.equal(live[..., c:], train_tokens[..., c:])  # colour cells: exact
    assert torch.allclose(live[..., :c], train_tokens[..., :c], atol=2e-2, rtol=2e-3)  # float16 cache


def test_colour_image_reassembles_the_pooled_image():
    """The keypoint net sees the image the colour cells tile: it must be the image itself
    average-pooled to grid*r pixels, not a scrambled token layout."""
    import torch
    import torch.nn.functional as F

    from corevla.policy.minivla.configuration import MiniVLAConfig
    from corevla.policy.minivla.modeling import colour_image
    from corevla.policy.minivla.policy import encoders_for

    cfg = MiniVLAConfig()
    vis, _ = encoders_for(cfg)
    img = torch.from_numpy(np.random.default_rng(5).integers(0, 256, (2, 128, 128, 3), dtype=np.uint8))
    img[0, 10:30, 90:120] = torch.tensor([255, 0, 0], dtype=torch.uint8)  # a red patch, top right
    cells = vis.colour_cells_u8(img).float()
    got = colour_image(cells, cfg.vision_grid, cfg.colour_cells)
    want = torch.round(F.adaptive_avg_pool2d(img.permute(0, 3, 1, 2).float(), cfg.vision_grid * cfg.colour_cells))
    assert torch.equal(got, want)


def test_spatial_soft_argmax_finds_the_peak():
    import torch

    from corevla.policy.minivla.modeling import spatial_soft_argmax

    logits = torch.zeros(1, 2, 32, 32)
    logits[0, 0, 4, 28] = 50.0  # row 4 (top), column 28 (right)
    kp = spatial_soft_argmax(logits)[0]
    axis = torch.linspace(-1, 1, 32)
    assert torch.allclose(kp[0, :2], torch.stack([axis[28], axis[4]]), atol=1e-4)
    assert kp[0, 2] < 0.01 and kp[0, 4] > 40  # sharp and peaked
    assert torch.allclose(kp[1, :2], torch.zeros(2), atol=1e-5) and kp[1, 4].abs() < 1e-5  # flat map: centre, no peak


def test_keypoint_tokens_follow_the_instruction():
    """The instruction-pooled keypoint queries make the prefix depend on which cube is named."""
    import torch

    from corevla.policy.minivla.configuration import MiniVLAConfig
    from corevla.policy.minivla.modeling import MiniVLA

    cfg = MiniVLAConfig()
    model = MiniVLA(cfg, vision_dim=152 + 48, seed=0)
    g = torch.Generator().manual_seed(0)
    col = torch.randn(1, 2, 64, 48, generator=g)
    text = torch.randn(2, 5, 384, generator=g)
    mask = torch.ones(2, 5, dtype=torch.bool)
    tok, kp, _ = model.keypoints(col.expand(2, -1, -1, -1), text, mask)
    assert kp.shape == (2, 2, cfg.keypoint_heads + cfg.keypoint_static, 5)
    assert tok.shape == (2, 2 * (cfg.keypoint_heads + cfg.keypoint_static), cfg.prefix_width)
    n = cfg.keypoint_heads
    assert not torch.allclose(tok[0, :n], tok[1, :n])  # instruction-pooled queries differ
    assert torch.allclose(tok[0, n : n + cfg.keypoint_static], tok[1, n : n + cfg.keypoint_static])  # static ones do not


def test_keypoint_mask_loss_rewards_heatmaps_on_the_labelled_cube(tmp_path):
    import torch

    from corevla.policy.minivla.configuration import MiniVLAConfig
    from corevla.policy.minivla.data import load_training_frames
    from corevla.policy.minivla.train import join_mask_targets, keypoint_mask_loss, keypoint_mask_targets

    n = 6  # two episodes of 3 frames
    d = {"images": {k: np.zeros((n, 128, 128, 3), np.uint8) for k in ("base", "wrist")},
         "state": np.zeros((n, 7), np.float32), "action": np.zeros((n, 7), np.float32),
         "episode_index": np.array([0, 0, 0, 1, 1, 1]), "tasks": ["a", "b"]}
    frames = load_training_frames(d, ("base", "wrist"), progress=False)
    masks = np.zeros((2, 2, 3, 32, 32), np.float32)
    masks[:, :, 0, 5, 7] = 1.0
    valid = np.zeros((2, 2, 3), bool)
    valid[:, :, 0] = True
    np.savez(tmp_path / "m.npz", masks=masks, valid=valid, until=np.array([[2, 1], [3, 1]]),
             cameras=np.array(["base", "wrist"]), episode_index=np.array([0, 1]))
    t = keypoint_mask_targets(tmp_path / "m.npz", frames, MiniVLAConfig())
    assert (t["index"][:, 0, 0] >= 0).tolist() == [True, True, False, True, True, True]  # base: until 2 / 3
    assert (t["index"][:, 1, 0] >= 0).tolist() == [True, False, False, True, False, False]  # wrist: frame 0
    assert not (t["index"][:, :, 1:] >= 0).any()
    on, off = torch.zeros(n, 2, 8, 32, 32), torch.zeros(n, 2, 8, 32, 32)
    on[:, :, 0, 5, 7] = 20.0
    off[:, :, 0, 20, 20] = 20.0
    idx = torch.arange(n)
    assert keypoint_mask_loss(on, t, idx) < 0.01 < 10.0 < keypoint_mask_loss(off, t, idx)
    off[2, :, 0] = 0.0  # an unlabelled frame does not count
    sub = torch.tensor([0, 1, 3, 4, 5])
    assert torch.isclose(keypoint_mask_loss(off, t, idx), keypoint_mask_loss(off[sub], t, sub))
    # the per-frame ("live") format: a map of its own for every labelled frame
    index = np.full((n, 2, 3), -1, np.int32)
    maps = np.zeros((n, 32, 32), np.float16)
    for i in range(n):
        index[i, 1, 0] = i  # the wrist camera, every frame, the cube moving right
        maps[i, 5, 7 + i] = 1.0
    np.savez(tmp_path / "f.npz", format="frames", maps=maps, index=index, episode_index=np.array([0, 1]),
             episode_length=np.array([3, 3]), cameras=np.array(["base", "wrist"]))
    f = keypoint_mask_targets(tmp_path / "f.npz", frames, MiniVLAConfig())
    moving = torch.zeros(n, 2, 8, 32, 32)
    for i in range(n):
        moving[i, 1, 0, 5, 7 + i] = 20.0
    assert keypoint_mask_loss(moving, f, idx) < 0.01 < 10.0 < keypoint_mask_loss(on, f, idx)
    # several sources: rows are offset, an unlabelled source gets none
    assert join_mask_targets([None], [n]) is None
    j = join_mask_targets([t, None, f], [n, 4, n])
    assert j["index"].shape == (2 * n + 4, 2, 3) and not (j["index"][n : n + 4] >= 0).any()
    assert torch.equal(j["index"][:n], t["index"])
    last = torch.arange(n + 4, 2 * n + 4)
    assert torch.isclose(keypoint_mask_loss(on, j, idx), keypoint_mask_loss(on, t, idx))
    assert torch.isclose(keypoint_mask_loss(moving, j, last), keypoint_mask_loss(moving, f, idx))
    np.savez(tmp_path / "short.npz", format="frames", maps=maps, index=index, episode_index=np.array([0, 1]),
             episode_length=np.array([3, 2]), cameras=np.array(["base", "wrist"]))
    with pytest.raises(ValueError, match="episode lengths"):
        keypoint_mask_targets(tmp_path / "short.npz", frames, MiniVLAConfig())
    with pytest.raises(ValueError, match="keypoint_heads"):
        keypoint_mask_targets(tmp_path / "m.npz", frames, MiniVLAConfig(keypoint_heads=2))


def test_named_slot0_drops_the_labels_of_a_base_cube_handled_first(tmp_path):
    """--keypoint-slot0 named: a pyramid's live slot-0 labels of the base it moves first
    (the same map as slot 2's) are dropped; the top cube's labels and other skills' stay."""
    from corevla.policy.minivla.data import load_training_frames
    from corevla.policy.minivla.train import keypoint_mask_targets, named_slot0

    n = 4  # one stack episode: frames 0-1 handle base B (slot 2), frames 2-3 the top T
    maps = np.zeros((3 * n, 32, 32), np.float16)
    index = np.full((n, 2, 3), -1, np.int32)
    for i in range(n):
        b, a, t = 3 * i, 3 * i + 1, 3 * i + 2
        maps[b, 4, 4 + i], maps[a, 20, 20], maps[t, 10, 10] = 1.0, 1.0, 1.0  # B moves, A and T stay
        index[i, 0] = [b if i < 2 else t, a, b]
    index[1, 1] = [3, -1, -1]  # wrist, frame 1: slot 0 without a base label to match stays
    out = named_slot0(maps, index.astype(np.int64), chunk=3)  # chunks smaller than the frames
    assert out[:, 0, 0].tolist() == [-1, -1, 8, 11]
    assert out[1, 1, 0] == 3
    assert np.array_equal(out[..., 1:], index[..., 1:]) and np.array_equal(named_slot0(maps, out), out)
    d = {"images": {k: np.zeros((n, 128, 128, 3), np.uint8) for k in ("base", "wrist")},
         "state": np.zeros((n, 7), np.float32), "action": np.zeros((n, 7), np.float32),
         "episode_index": np.zeros(n, int), "tasks": ["stack"]}
    frames = load_training_frames(d, ("base", "wrist"), progress=False)
    np.savez(tmp_path / "f.npz", format="frames", maps=maps, index=index, episode_index=np.array([0]),
             episode_length=np.array([n]), cameras=np.array(["base", "wrist"]))
    handled = keypoint_mask_targets(tmp_path / "f.npz", frames, MiniVLAConfig())
    named = keypoint_mask_targets(tmp_path / "f.npz", frames, MiniVLAConfig(), slot0="named")
    assert handled["index"][:, 0, 0].tolist() == [0, 3, 8, 11]
    assert named["index"][:, 0, 0].tolist() == [-1, -1, 8, 11]
    with pytest.raises(ValueError, match="keypoint_slot0"):
        TrainConfig(keypoint_slot0="first")


def test_object_mask_files_per_source(tmp_path):
    """`corevla train --object-masks`: one file, one per source ('-' none) or 'auto'."""
    from corevla.policy.minivla.train import _mask_files

    a, b = tmp_path / "demos", tmp_path / "takeover"
    a.mkdir()
    b.mkdir()
    with pytest.raises(ValueError, match="no object_masks.npz"):
        _mask_files(["auto"], [str(a), str(b)])
    (b / "object_masks.npz").write_bytes(b"")
    assert _mask_files(["auto"], [str(a), str(b)]) == [None, str(b / "object_masks.npz")]
    assert _mask_files(["m.npz", "-"], [str(a), str(b)]) == ["m.npz", None]
    assert _mask_files(None, [str(a)]) is None


def test_expert_attention_benchmark_rewrites_agree_with_the_fused_kernel(capsys, load_benchmark):
    """benchmarks/bench_expert_attention.py: its three prefix-sharing rewrites of the expert's
    joint attention agree with the fused kernel (it exits otherwise) and each gets a time."""
    mod = load_benchmark("bench_expert_attention")
    threads = torch.get_num_threads()
    try:
        mod.main(["--samples", "3", "--prefix", "40", "--calls", "2", "--rounds", "1"])
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    for name in ("fused_repeated", "fused_masked", "matmul_masked", "split_prefix_chunk"):
        assert f"  {name}" in out and " us " in out.split(name)[1].splitlines()[0]


def test_policy_speed_benchmark_prints_both_ratios(capsys, load_benchmark):
    """benchmarks/bench_policy.py on the untrained network: K=1 and K=8 timed in alternating
    blocks, the ratio of the medians and the median of the blocks' ratios printed."""
    mod = load_benchmark("bench_policy")
    threads = torch.get_num_threads()
    try:
        mod.main(["--repeats", "2"])
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    ratio = out.split("ratio K=8 / K=1: ")[1].splitlines()[0]
    assert "over the 2 blocks" in ratio  # 3 x 2 timed queries per setting, 4 per block
    assert float(ratio.split()[0]) > 1.0  # eight samples cost more than one
