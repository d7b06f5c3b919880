"""A VLA of your own, in process: the Policy protocol in one file.

Run CoRe around it (any ``corevla`` command takes ``--policy FILE.py:FACTORY``)::

    .venv/bin/corevla eval --policy examples/own_policy.py:make --skills pick --episodes 5 --out runs/own
    .venv/bin/corevla calibrate --policy examples/own_policy.py:make --episodes-per-task 50 --out runs/own_bank.npz
    .venv/bin/corevla eval --policy examples/own_policy.py:make --method bare,core --bank runs/own_bank.npz \\
        --pairs all --out runs/own_core

What CoRe needs from a policy (``corevla.policy.protocol.Policy``):

- ``metadata``: name (recorded in banks and results: a bank fitted for one name is refused
  for another), action and state widths, chunk length H and executed prefix N < H, camera
  names and image size, latent width D;
- ``infer(obs, prompt, samples=K, noise)``: K stochastic action chunks [K, H, A] in one
  batched pass, and the suffix latent h_t [K, D] (paper, Sec. "Online Suffix OOD
  Detection"). ``noise`` is None (the policy's own stream), an integer seed or a
  ``torch.Generator``; the same inputs and noise must give the same bytes;
- ``reset(seed)``, ``get_rng_state()`` and ``set_rng_state(state)``: CoRe's handoff puts the
  sampling stream back where it was when the recovery began.

Here "your model" is the stand-in minivla network driven through its raw pieces, as you
would drive your own: the three numbered calls in :meth:`OwnVLA.infer` are the ones to
replace. The suffix latent is not read from the model's outputs: a ``SuffixLatentHook`` on
the action head's output layer (``action_out_proj``, as in pi0) captures it, which is how
to get h_t from a model whose code you would rather not change.
``tests/policy/test_own_policy_example.py`` checks that the hook gives minivla's own latent
and actions, and runs an episode through ``corevla eval``.
"""

from __future__ import annotations

import numpy as np
import torch

from corevla.policy.latent_hook import SuffixLatentHook
from corevla.policy.protocol import PolicyMetadata, check_output
from corevla.policy.rng import generator_state, set_generator_state
from corevla.types import Observation, PolicyOutput


class OwnVLA:
    """A frozen VLA behind corevla's Policy protocol (see the module docstring)."""

    def __init__(self, net, seed: int = 0):
        self.net = net  # your model
        cfg = net.cfg
        self.latent = SuffixLatentHook(net.model, "action_out_proj")  # the action head's output layer
        self.metadata = PolicyMetadata(
            name="own-vla@" + net.metadata.name.rpartition("@")[2],
            action_dim=cfg.action_dim, chunk_length=cfg.chunk_length, executed_steps=cfg.executed_steps,
            image_keys=tuple(cfg.image_keys), image_size=tuple(cfg.image_size), state_dim=cfg.state_dim,
            latent_dim=cfg.expert_width, delta_actions=False,
        )  # fmt: skip
        self._rng = torch.Generator().manual_seed(seed)

    def infer(self, obs: Observation, prompt: str, samples: int = 1, noise=None) -> PolicyOutput:
        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
            raise ValueError(f"samples must be a positive integer, got {samples!r}")
        m = self.metadata
        gen = self._rng if noise is None else noise if isinstance(noise, torch.Generator) \
            else torch.Generator().manual_seed(int(noise))
        state = torch.from_numpy(np.asarray(obs.state, dtype=np.float32).reshape(1, m.state_dim))
        with torch.inference_mode():
            # the K noise chunks, drawn from the caller's generator (one draw per sample)
            eps = torch.stack([torch.randn(m.chunk_length, m.action_dim, generator=gen) for _ in range(samples)])
            # 1. encode both images, the state and the instruction once for the K samples
            prefix, bias = self.net.embed_prefix(obs, prompt, state=state)
            # 2. denoise the K chunks (the model's own latent is discarded: the hook has it)
            self.latent.clear()
            x, _ = self.net.model.sample(prefix, bias, eps[None])
            # 3. map the normalised chunk to absolute joint-and-gripper targets
            actions = self.net.normalizer.target_to_chunk(x[0], state)
            latent = self.latent.pooled(m.chunk_length, steps="all")  # mean over chunk and Euler steps
        out = PolicyOutput(actions=actions.numpy().astype(np.float32), latent=latent.numpy().astype(np.float32))
        return check_output(out, m, samples)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self._rng.manual_seed(int(seed))

    def get_rng_state(self) -> bytes:
        return generator_state(self._rng)

    def set_rng_state(self, state: bytes) -> None:
        set_generator_state(self._rng, state, self.metadata.name)


def make(ckpt: str | None = None, seed: int = 0) -> OwnVLA:
    """The factory ``--policy examples/own_policy.py:make`` calls (``--option`` values of
    ``corevla serve`` arrive as keyword arguments)."""
    from corevla.policy.minivla.weights import STAND_IN, load_policy

    return OwnVLA(load_policy(ckpt or STAND_IN), seed=seed)
