"""minivla behind the :class:`corevla.policy.protocol.Policy` protocol.

One query: the frozen encoders and the prefix run once; the K stochastic samples are one
batch through the action expert, sharing the prefix KV cache (CoRe Sec. "Online Suffix
OOD Detection" draws K samples per query). Sample k's flow noise is the k-th [H, A]
standard-normal draw of the noise stream (times ``noise_scale``, 1 unless set), so sample
0 of a K=8 query equals the single sample of a K=1 query with the same seed (up to float
rounding of the batched matmuls).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from corevla.policy.rng import generator_state, set_generator_state
from corevla.policy.minivla.configuration import MiniVLAConfig
from corevla.policy.minivla.encoders import FrozenTextEncoder, FrozenVisionEncoder, images_tensor
from corevla.policy.minivla.modeling import MiniVLA
from corevla.policy.minivla.normalization import Normalizer
from corevla.policy.protocol import PolicyMetadata
from corevla.types import Observation, PolicyOutput


@functools.lru_cache(maxsize=4)
def vision_encoder(image_size: tuple[int, int], blocks: tuple[int, ...], grid: int, colour_cells: int = 0
                   ) -> FrozenVisionEncoder:
    """Frozen vision encoder, shared by every policy of the process (it has no state)."""
    cfg = MiniVLAConfig(image_size=image_size, vision_blocks=blocks, vision_grid=grid, colour_cells=colour_cells)
    return FrozenVisionEncoder(cfg)


@functools.lru_cache(maxsize=2)
def text_encoder(max_tokens: int) -> FrozenTextEncoder:
    """Frozen text encoder with its per-instruction cache, shared within the process."""
    return FrozenTextEncoder(max_tokens)


def encoders_for(cfg: MiniVLAConfig) -> tuple[FrozenVisionEncoder, FrozenTextEncoder]:
    return (
        vision_encoder(tuple(cfg.image_size), tuple(cfg.vision_blocks), cfg.vision_grid, cfg.colour_cells),
        text_encoder(cfg.text_max_tokens),
    )


def noise_generator(noise) -> torch.Generator:
    if isinstance(noise, torch.Generator):
        return noise
    if isinstance(noise, (int, np.integer)) and not isinstance(noise, bool):
        return torch.Generator().manual_seed(int(noise))
    raise TypeError(f"noise must be None, an integer seed or a torch.Generator, got {type(noise).__name__}")


class MiniVLAPolicy:
    """The bundled small VLA. Build it with :func:`corevla.policy.minivla.load_policy`."""

    def __init__(
        self,
        cfg: MiniVLAConfig,
        model: MiniVLA,
        normalizer: Normalizer,
        name: str = "minivla@untrained",
        info: dict | None = None,
        seed: int = 0,
    ):
        self.cfg = cfg
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.normalizer = normalizer
        self.info = dict(info or {})
        self.vision, self.text = encoders_for(cfg)
        self.metadata = PolicyMetadata(
            name=name,
            action_dim=cfg.action_dim,
            chunk_length=cfg.chunk_length,
            executed_steps=cfg.executed_steps,
            image_keys=tuple(cfg.image_keys),
            image_size=tuple(cfg.image_size),
            state_dim=cfg.state_dim,
            latent_dim=cfg.expert_width,
            delta_actions=False,
        )
        self._rng = torch.Generator().manual_seed(int(seed))

    @classmethod
    def from_state(cls, cfg, model_sd, normalizer, name, info=None, seed=0) -> "MiniVLAPolicy":
        vis, _ = encoders_for(cfg)
        model = MiniVLA(cfg, vis.out_dim)
        missing, unexpected = model.load_state_dict(model_sd, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"checkpoint does not match the minivla network: missing {missing[:5]}, unexpected {unexpected[:5]}"
            )
        return cls(cfg, model, normalizer, name=name, info=info, seed=seed)

    @classmethod
    def untrained(cls, cfg: MiniVLAConfig | None = None, seed: int = 0) -> "MiniVLAPolicy":
        """Randomly initialised network with identity normalisation (benchmarks, tests)."""
        cfg = cfg or MiniVLAConfig()
        vis, _ = encoders_for(cfg)
        zs, os_ = torch.zeros(cfg.state_dim), torch.ones(cfg.state_dim)
        za, oa = torch.zeros(cfg.action_dim), torch.ones(cfg.action_dim)
        norm = Normalizer(
            cfg.relative_dims, state_mean=zs, state_std=os_, target_mean=za, target_std=oa, action_mean=za, action_std=oa
        )
        return cls(cfg, MiniVLA(cfg, vis.out_dim, seed=seed), norm, name="minivla@untrained", seed=seed)

    # ------------------------------------------------------------- protocol
    def infer(self, obs: Observation, prompt: str, samples: int = 1, noise=None) -> PolicyOutput:
        """K samples of an action chunk: actions [K, H, 7] absolute targets, latent [K, D]."""
        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
            raise ValueError(f"samples must be a positive integer, got {samples!r}")
        k = int(samples)
        gen = self._rng if noise is None else noise_generator(noise)
        cfg = self.cfg
        s = self._state(obs)
        with torch.inference_mode():
            prefix, bias = self.embed_prefix(obs, prompt, state=s)
            eps = torch.stack([torch.randn(cfg.chunk_length, cfg.action_dim, generator=gen) for _ in range(k)])
            if cfg.noise_scale != 1.0:
                eps = eps * cfg.noise_scale  # the stream advances as at scale 1
            x, latent = self.model.sample(prefix, bias, eps[None])
            actions = self.normalizer.target_to_chunk(x[0], s)
        return PolicyOutput(actions=actions.numpy().astype(np.float32), latent=latent[0].numpy().astype(np.float32))

    def _state(self, obs: Observation) -> torch.Tensor:
        """The observation's state as a [1, state_dim] tensor (checked)."""
        state = np.asarray(obs.state, dtype=np.float32).reshape(-1)
        if state.shape != (self.cfg.state_dim,) or not np.all(np.isfinite(state)):
            raise ValueError(f"observation state must be {self.cfg.state_dim} finite numbers, got {obs.state!r}")
        return torch.from_numpy(state)[None]

    def embed_prefix(self, obs: Observation, prompt: str, with_aux: bool = False, state=None) -> tuple:
        """``MiniVLA.embed_prefix`` of one observation and instruction: (prefix, bias), plus
        the keypoints and heatmaps (``aux``) with ``with_aux``; ``state``: the observation's
        already checked state tensor, if at hand. Call under inference_mode."""
        vis = self.vision(images_tensor(obs.images, self.cfg))[None]  # [1, n_cam, G, C], both cameras in one batch
        txt = self.text(prompt)[None]
        state = self.normalizer.normalize_state(self._state(obs) if state is None else state)
        return self.model.embed_prefix(vis, txt, torch.ones(txt.shape[:2], dtype=torch.bool), state, with_aux=with_aux)

    def reset(self, seed: int | None = None) -> None:
        """New episode. minivla has no temporal state; a seed re-seeds the sampling stream."""
        if seed is not None:
            self._rng.manual_seed(int(seed))

    def get_rng_state(self) -> bytes:
        return generator_state(self._rng)

    def set_rng_state(self, state: bytes) -> None:
        set_generator_state(self._rng, state, "minivla")

    # ------------------------------------------------------------- extras
    @property
    def action_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of the training set's absolute actions (CoRe's std-normalised actions, Eq. 4)."""
        return self.normalizer.action_mean.numpy().copy(), self.normalizer.action_std.numpy().copy()
