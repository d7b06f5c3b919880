"""examples/own_policy.py: a policy of one's own, in process, with its suffix latent taken by
a hook on the action head (corevla.policy.latent_hook), runs where minivla runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from corevla.policy.latent_hook import SuffixLatentHook
from corevla.policy.registry import load_policy
from corevla.types import Observation

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "own_policy.py"
PROMPT = "pick up the red cube"


@pytest.fixture(scope="module")
def pair():
    from corevla.policy.minivla.weights import STAND_IN

    return load_policy(f"{EXAMPLE}:make"), load_policy(str(STAND_IN))


def _obs(meta, seed: int) -> Observation:
    rng = np.random.default_rng(seed)
    images = {k: rng.integers(0, 256, (*meta.image_size, 3), dtype=np.uint8) for k in meta.image_keys}
    return Observation(images=images, state=rng.normal(0.0, 0.3, meta.state_dim).astype(np.float32))


def test_the_hook_gives_the_policys_own_actions_and_latent(pair):
    own, native = pair
    assert own.metadata.name == "own-vla@" + native.metadata.name.split("@")[1]
    obs = _obs(native.metadata, 0)
    a, b = own.infer(obs, PROMPT, 4, noise=7), native.infer(obs, PROMPT, 4, noise=7)
    assert np.array_equal(a.actions, b.actions)
    assert a.latent.shape == (4, native.metadata.latent_dim)
    np.testing.assert_allclose(a.latent, b.latent, rtol=0, atol=1e-5)  # the same mean, summed in another order
    # the policy's own stream: saved, sampled, restored, sampled again -> the same chunk
    state = own.get_rng_state()
    first = own.infer(obs, PROMPT, 2).actions
    own.set_rng_state(state)
    assert np.array_equal(own.infer(obs, PROMPT, 2).actions, first)
    assert not np.array_equal(own.infer(obs, PROMPT, 2).actions, first)


def test_the_hook_refuses_a_missing_layer_and_an_unknown_pooling():
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    with pytest.raises(ValueError, match="expected one module named 'action_out_proj'.*found none"):
        SuffixLatentHook(net, "action_out_proj")
    hook = SuffixLatentHook(net, "1")
    with pytest.raises(RuntimeError, match="never fired"):
        hook.pooled(1)
    x = torch.randn(2, 5, 3)
    net(x), net(x + 1)
    h = net[0](x + 1)
    assert torch.equal(hook.pooled(2), h[:, -2:].mean(dim=1))  # last call, last two tokens
    with pytest.raises(ValueError, match="steps must be one of"):
        hook.pooled(2, steps="first")
    with pytest.raises(ValueError, match=r"tokens >= 6"):  # a chunk longer than the sequence
        hook.pooled(6)
    hook.clear()
    net(x[:, 0])  # [N, D]: no token axis to pool over
    with pytest.raises(ValueError, match=r"received a \(2, 4\) input"):
        hook.pooled(1)
    hook.clear()
    net[1](input=h)  # a head called by keyword is hooked too
    assert torch.equal(hook.pooled(5), h.mean(dim=1))
    hook.remove()
    hook.clear()
    net(x)
    with pytest.raises(RuntimeError, match="never fired"):
        hook.pooled(2)


@pytest.mark.sim
def test_an_episode_runs_through_corevla_eval_with_the_example(tmp_path):
    from corevla.cli import main

    out = tmp_path / "own"
    assert main(["eval", "--policy", f"{EXAMPLE}:make", "--skills", "pick", "--episodes", "1", "--validity",
                 "static", "--no-progress", "--out", str(out)]) == 0
    (rec,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert rec["valid"] and rec["steps"] > 0 and rec["policy"] == f"{EXAMPLE}:make"
