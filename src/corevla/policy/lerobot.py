"""LeRobot backbones (pi0, pi05, smolvla, groot, xvla) behind the Policy protocol.

Runs inside the LeRobot environment (``tools/lerobot_env.sh``: Python 3.12, lerobot 0.6.1)
and is reached from corevla's own environment through ``corevla serve`` (docs/serving.md).

What the adapter adds to a LeRobot ``PreTrainedPolicy``:

- observation mapping by config: camera name -> LeRobot feature key, client image size ->
  the feature's (C, H, W) (bilinear resize), state -> ``observation.state``, prompt ->
  ``task``; LeRobot's own pre/post-processor pipelines normalize and tokenize;
- K samples in one batch: the preprocessed batch of one is repeated K times;
- explicit noise: pi0/pi05/smolvla take ``predict_action_chunk(batch, noise=...)``; GR00T
  and X-VLA draw their noise with ``torch.randn`` inside the model, so every such draw during
  the call is served from the caller's generator (a TorchFunctionMode), equally explicit;
- the suffix latent (paper, Sec. "Online Suffix OOD Detection": the action expert's last
  hidden state before motor decoding): a forward pre-hook on the module that produces the
  actions (``action_out_proj``; ``action_decoder`` for GR00T and X-VLA) keeps its input at
  every Euler step (:class:`~corevla.policy.latent_hook.SuffixLatentHook`); the latent is that
  input at the final step, over the last H tokens, mean-pooled over the chunk -> [K, D].

``make_tiny_<family>()`` builds each family offline with random weights from tiny local
configs (no hub): lerobot's own modeling code, only the widths and depths shrunk, with a
tiny word-level tokenizer (and processor files) written to a local folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from corevla.policy.latent_hook import SuffixLatentHook
from corevla.policy.rng import generator_state, set_generator_state
from corevla.policy.protocol import PolicyMetadata, check_output
from corevla.types import Observation, PolicyOutput

FAMILIES = ("pi0", "pi05", "smolvla", "groot", "xvla")
_NOISE_KW_FAMILIES = ("pi0", "pi05", "smolvla")  # predict_action_chunk(batch, noise=...)
_OUTPUT_MODULE = {"pi0": "action_out_proj", "pi05": "action_out_proj", "smolvla": "action_out_proj",
                  "groot": "action_decoder", "xvla": "action_decoder"}


@dataclass(frozen=True)
class LeRobotAdapterConfig:
    """How corevla observations map onto a LeRobot policy's inputs.

    ``cameras`` maps corevla camera names to LeRobot feature keys; when empty, every visual
    feature ``observation.images.<name>`` becomes camera ``<name>``. ``image_size`` is the
    client-side (H, W); images are resized to each feature's configured shape.
    """

    cameras: dict[str, str] = field(default_factory=dict)
    image_size: tuple[int, int] | None = None
    state_key: str = "observation.state"
    executed_steps: int | None = None  # N; default: config.n_action_steps, clipped below H
    delta_actions: bool = False
    name: str | None = None
    device: str = "cpu"
    seed: int = 0  # the policy's own sampling stream (used when noise is None)


class _NoiseFromGenerator(torch.overrides.TorchFunctionMode):
    """Serve every ``torch.randn``/``randn_like`` inside the block from ``generator`` (CPU)."""

    def __init__(self, generator: torch.Generator):
        super().__init__()
        self.generator = generator
        self.draws = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is torch.randn or func is torch.randn_like:
            if func is torch.randn_like:
                ref = args[0]
                size, dtype, device = ref.shape, kwargs.get("dtype") or ref.dtype, kwargs.get("device") or ref.device
            else:
                size = kwargs.get("size") or (args[0] if len(args) == 1 and not isinstance(args[0], int) else args)
                dtype = kwargs.get("dtype") or torch.get_default_dtype()
                device = kwargs.get("device") or "cpu"
            self.draws += 1
            # the mode is inactive inside its own handler, so this call is not intercepted
            x = torch.randn(tuple(int(s) for s in size), generator=self.generator, dtype=torch.float32)
            return x.to(device=device, dtype=dtype)
        return func(*args, **kwargs)


def _family_of(policy) -> str:
    name = getattr(policy, "name", None) or getattr(policy.config, "type", None)
    if name not in FAMILIES:
        raise ValueError(f"unsupported LeRobot policy type {name!r}; supported: {FAMILIES}")
    return name


def _chunk_size(cfg) -> int:
    for attr in ("chunk_size", "action_horizon"):
        if getattr(cfg, attr, None):
            return int(getattr(cfg, attr))
    raise ValueError(f"cannot find the chunk length in config {type(cfg).__name__}")


class LeRobotPolicy:
    """A LeRobot ``PreTrainedPolicy`` as a corevla Policy (module docstring)."""

    def __init__(self, policy, preprocessor, postprocessor, adapter: LeRobotAdapterConfig = LeRobotAdapterConfig()):
        self.family = _family_of(policy)
        self.policy = policy.eval().to(adapter.device)
        self.pre, self.post = preprocessor, postprocessor
        self.adapter = adapter
        cfg = policy.config
        visual = {k: tuple(f.shape) for k, f in cfg.input_features.items() if f.type.name == "VISUAL"}
        cameras = dict(adapter.cameras) or {k.rsplit(".", 1)[-1]: k for k in visual}
        for cam, key in cameras.items():
            if key not in visual:
                raise ValueError(f"camera {cam!r} maps to {key!r}, which is not a visual feature of this "
                                 f"{self.family} policy; visual features: {sorted(visual)}")
        self.cameras = cameras
        # X-VLA's own pipeline expects pixels in [0, 255] and divides by 255 itself.
        steps = getattr(preprocessor, "steps", [])
        self._pixel_scale = 1.0 if any(type(s).__name__ == "XVLAImageToFloatProcessorStep" for s in steps) else 255.0
        self.feature_hw = {key: visual[key][1:] for key in cameras.values()}
        if adapter.state_key not in cfg.input_features:
            raise ValueError(f"state key {adapter.state_key!r} is not an input feature; have {sorted(cfg.input_features)}")
        state_dim = int(cfg.input_features[adapter.state_key].shape[0])
        image_size = tuple(adapter.image_size or next(iter(self.feature_hw.values())))

        self._latent = SuffixLatentHook(self.policy, _OUTPUT_MODULE[self.family])
        self.output_module_name = self._latent.name
        self._chunk = _chunk_size(cfg)
        self._rng = torch.Generator().manual_seed(adapter.seed)

        # One dry run on a blank observation fixes H, A and D from what the model returns.
        meta0 = PolicyMetadata(
            name="probe", action_dim=int(cfg.output_features["action"].shape[0]), chunk_length=self._chunk,
            executed_steps=1, image_keys=tuple(cameras), image_size=image_size, state_dim=state_dim,
            latent_dim=0, delta_actions=adapter.delta_actions,
        )
        blank = Observation(images={c: np.zeros((*image_size, 3), np.uint8) for c in cameras},
                            state=np.zeros(state_dim, np.float32))
        self.metadata = meta0
        actions, latent = self._run(blank, "", 1, torch.Generator().manual_seed(0))
        horizon = actions.shape[1]
        n = adapter.executed_steps or int(getattr(cfg, "n_action_steps", horizon))
        self.metadata = PolicyMetadata(
            name=adapter.name or f"lerobot-{self.family}", action_dim=actions.shape[2], chunk_length=horizon,
            executed_steps=max(1, min(n, horizon - 1)) if horizon > 1 else 1, image_keys=tuple(cameras),
            image_size=image_size, state_dim=state_dim, latent_dim=latent.shape[1], delta_actions=adapter.delta_actions,
        )

    def _batch(self, obs: Observation, prompt: str) -> dict:
        batch = {}
        for cam, key in self.cameras.items():
            if cam not in obs.images:
                raise ValueError(f"observation lacks camera {cam!r}; have {sorted(obs.images)}")
            img = torch.from_numpy(np.ascontiguousarray(obs.images[cam])).permute(2, 0, 1).float()[None]
            h, w = self.feature_hw[key]
            if img.shape[-2:] != (h, w):
                img = torch.nn.functional.interpolate(img, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
                img = img.clamp(0.0, 255.0)
            batch[key] = img / self._pixel_scale
        batch[self.adapter.state_key] = torch.from_numpy(np.asarray(obs.state, dtype=np.float32)).reshape(1, -1)
        batch["task"] = [prompt]
        return batch

    @staticmethod
    def _repeat(x, k: int):
        if isinstance(x, torch.Tensor) and x.ndim > 0 and x.shape[0] == 1:
            return x.expand(k, *x.shape[1:]).contiguous()
        if isinstance(x, list) and len(x) == 1:
            return x * k
        if isinstance(x, dict):
            return {kk: LeRobotPolicy._repeat(v, k) for kk, v in x.items()}
        return x

    @torch.no_grad()
    def _run(self, obs: Observation, prompt: str, samples: int, gen: torch.Generator):
        # repeat the raw observation K times, then preprocess: some pipelines (GR00T) flatten
        # vision patches across the batch, so a preprocessed batch cannot simply be tiled
        batch = self.pre(self._repeat(self._batch(obs, prompt), samples))
        self._latent.clear()
        self.policy.reset()
        if self.family in _NOISE_KW_FAMILIES:
            cfg = self.policy.config
            noise = torch.randn((samples, self._chunk, cfg.max_action_dim), generator=gen, dtype=torch.float32)
            actions = self.policy.predict_action_chunk(batch, noise=noise.to(self.adapter.device))
        else:
            mode = _NoiseFromGenerator(gen)
            with mode:
                actions = self.policy.predict_action_chunk(batch)
            if mode.draws == 0:
                raise RuntimeError(f"{self.family} drew no noise through torch.randn; cannot control its sampling")
        actions = self.post(actions)
        latent = self._latent.pooled(self._chunk, steps="last")  # the action tokens of the final Euler step
        return (actions.float().cpu().numpy().astype(np.float32),
                latent.cpu().numpy().astype(np.float32))

    # -- Policy protocol
    def infer(self, obs: Observation, prompt: str, samples: int = 1, noise=None) -> PolicyOutput:
        if noise is None:
            gen = self._rng
        elif isinstance(noise, torch.Generator):
            gen = noise
        else:
            gen = torch.Generator().manual_seed(int(noise))
        actions, latent = self._run(obs, prompt, samples, gen)
        out = PolicyOutput(actions=actions[:, : self.metadata.chunk_length], latent=latent)
        return check_output(out, self.metadata, samples)

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset()
        if seed is not None:
            self._rng.manual_seed(seed)

    def get_rng_state(self) -> bytes:
        return generator_state(self._rng)

    def set_rng_state(self, state: bytes) -> None:
        set_generator_state(self._rng, state, "LeRobot policy")

    # -- loading
    @classmethod
    def from_pretrained(cls, path, tokenizer_dir: str | None = None, **adapter_options) -> "LeRobotPolicy":
        """A LeRobot checkpoint folder (config.json, model.safetensors, policy_*processor.json).

        ``tokenizer_dir`` points the tokenizer step at a local folder (offline use).
        """
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        path = Path(path)
        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.device = adapter_options.get("device", "cpu")
        policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        overrides = {"device_processor": {"device": cfg.device}}
        if tokenizer_dir:
            overrides["tokenizer_processor"] = {"tokenizer_name": str(tokenizer_dir)}
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides=overrides)
        digest = hashlib.sha256((path / "config.json").read_bytes()).hexdigest()[:8]
        adapter_options.setdefault("name", f"lerobot-{cfg.type}:{path.name}@{digest}")
        return cls(policy, pre, post, _adapter(adapter_options))


def _adapter(options: dict) -> LeRobotAdapterConfig:
    opts = dict(options)
    if "image_size" in opts and opts["image_size"] is not None:
        opts["image_size"] = tuple(opts["image_size"])
    unknown = set(opts) - set(LeRobotAdapterConfig.__dataclass_fields__)
    if unknown:
        raise TypeError(f"unknown LeRobot adapter options {sorted(unknown)}; "
                        f"known: {sorted(LeRobotAdapterConfig.__dataclass_fields__)}")
    return LeRobotAdapterConfig(**opts)


# ============================================================================ tiny offline builds

TINY_CAMERAS = ("base", "hand")
TINY_STATE_DIM = 7
TINY_ACTION_DIM = 7
_WORDS = ("pick place push put stack move open close the a an red green blue yellow cube bin box "
          "left right front back in on into onto up to of and from with gripper").split()


def tiny_assets_dir() -> Path:
    """Where tiny tokenizers and processor files are written (COREVLA_TINY_ASSETS overrides)."""
    root = os.environ.get("COREVLA_TINY_ASSETS") or Path.home() / ".cache" / "corevla" / "lerobot-tiny"
    return Path(root)


def build_tiny_tokenizer(folder: Path, extra_special: dict[str, str] | None = None, chat_template: str | None = None) -> Path:
    """A word-level tokenizer over a small robot-instruction vocabulary, saved with save_pretrained."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    folder = Path(folder)
    if (folder / "tokenizer.json").is_file():
        return folder
    specials = ["<pad>", "<unk>", "<bos>", "<eos>", *(extra_special or {}).values()]
    vocab = {t: i for i, t in enumerate(dict.fromkeys(specials))}
    for w in _WORDS + [str(d) for d in range(10)] + list(".,!?:;'\"-_()/"):
        vocab.setdefault(w, len(vocab))
    tk = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tk, pad_token="<pad>", unk_token="<unk>", bos_token="<bos>", eos_token="<eos>",
        extra_special_tokens=extra_special or {},
    )
    if chat_template:
        fast.chat_template = chat_template
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    fast.save_pretrained(tmp)
    tmp.rename(folder) if not folder.exists() else None
    return folder


def _tiny_features(image_hw: tuple[int, int]):
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, *image_hw)) for c in TINY_CAMERAS}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (TINY_STATE_DIM,))
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, (TINY_ACTION_DIM,))}


def _tiny_stats(seed: int) -> dict:
    """Deterministic normalization stats for state and action (every mode LeRobot uses)."""
    g = torch.Generator().manual_seed(seed + 7)
    stats = {}
    for key, dim in (("observation.state", TINY_STATE_DIM), ("action", TINY_ACTION_DIM)):
        mean = 0.1 * torch.randn(dim, generator=g)
        std = 0.5 + torch.rand(dim, generator=g)
        stats[key] = {"mean": mean, "std": std, "min": mean - 2 * std, "max": mean + 2 * std,
                      "q01": mean - 2 * std, "q99": mean + 2 * std, "q10": mean - std, "q90": mean + std}
    return stats


@contextlib.contextmanager
def _tiny_paligemma(module, width: int, image_size: int):
    """Shrink the Gemma widths/depths and SigLIP tower that pi0/pi05 hard-code, during construction."""
    from transformers import PaliGemmaConfig
    from transformers.models.siglip import SiglipVisionConfig

    tiny = module.GemmaConfig(width=width, depth=2, mlp_dim=2 * width, num_heads=2, num_kv_heads=1, head_dim=16)
    pins = {"intermediate_size": 2 * width, "projection_dim": width}
    orig_set = SiglipVisionConfig.__setattr__
    had_own = "__setattr__" in SiglipVisionConfig.__dict__

    def pinned_setattr(self, k, v):  # lerobot sets these two after creating the config
        orig_set(self, k, pins.get(k, v) if self.__dict__.get("_corevla_tiny") else v)

    def paligemma_config(*a, **kw):
        c = PaliGemmaConfig()
        v = SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                               patch_size=14, image_size=image_size, projection_dim=width)
        v.__dict__["_corevla_tiny"] = True
        c.vision_config = v
        return c

    class _Mapping:
        def __init__(self, inner):
            self.inner = inner

        def __getitem__(self, k):
            return paligemma_config if k == "paligemma" else self.inner[k]

    saved = module.get_gemma_config, module.CONFIG_MAPPING
    module.get_gemma_config = lambda variant: tiny
    module.CONFIG_MAPPING = _Mapping(saved[1])
    SiglipVisionConfig.__setattr__ = pinned_setattr
    try:
        yield
    finally:
        module.get_gemma_config, module.CONFIG_MAPPING = saved
        if had_own:
            SiglipVisionConfig.__setattr__ = orig_set
        else:
            del SiglipVisionConfig.__setattr__


@contextlib.contextmanager
def _local_tokenizers(redirect: dict[str, str]):
    """Point lerobot's tokenizer step at local folders for hub names (tiny builds only)."""
    from lerobot.processor import tokenizer_processor as tp

    orig = tp.AutoTokenizer

    class _Auto:
        @staticmethod
        def from_pretrained(name, *a, **kw):
            return orig.from_pretrained(redirect.get(name, name), *a, **kw)

    tp.AutoTokenizer = _Auto
    try:
        yield
    finally:
        tp.AutoTokenizer = orig


def set_step_fields(pipeline, step_type: str, **fields) -> int:
    """Set fields on every step of ``pipeline`` whose class is named ``step_type``; returns the count."""
    n = 0
    for step in getattr(pipeline, "steps", []):
        if type(step).__name__ == step_type:
            for k, v in fields.items():
                setattr(step, k, v)
            n += 1
    return n


def _finish_tiny(family, policy, cfg, seed, tokenizer_redirect, step_fields=None, **options) -> LeRobotPolicy:
    from lerobot.policies.factory import make_pre_post_processors

    with _local_tokenizers(tokenizer_redirect):
        pre, post = make_pre_post_processors(cfg, dataset_stats=_tiny_stats(seed))
    for step_type, fields in (step_fields or {}).items():
        if not set_step_fields(pre, step_type, **fields):
            raise RuntimeError(f"{family} preprocessor has no {step_type} step to configure")
    options.setdefault("name", f"lerobot-tiny/{family}@{seed}")
    options.setdefault("executed_steps", _chunk_size(cfg) // 2)
    options.setdefault("seed", seed)
    return LeRobotPolicy(policy, pre, post, _adapter(options))


@contextlib.contextmanager
def _seeded(seed: int):
    """Random weight init from an explicit seed, leaving the caller's global RNG untouched."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def make_tiny_pi0(seed: int = 0, chunk_size: int = 8, **options) -> LeRobotPolicy:
    """pi0 with 2-layer width-32 Gemmas and a 1-layer SigLIP, random weights (offline)."""
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi0.configuration_pi0 import PI0Config

    return _tiny_pi(modeling_pi0, modeling_pi0.PI0Policy, PI0Config, "pi0", seed, chunk_size, options)


def make_tiny_pi05(seed: int = 0, chunk_size: int = 8, **options) -> LeRobotPolicy:
    """pi0.5 with 2-layer width-32 Gemmas and a 1-layer SigLIP, random weights (offline)."""
    from lerobot.policies.pi05 import modeling_pi05
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    return _tiny_pi(modeling_pi05, modeling_pi05.PI05Policy, PI05Config, "pi05", seed, chunk_size, options)


def _tiny_pi(module, policy_cls, config_cls, family, seed, chunk_size, options):
    hw = 28
    inputs, outputs = _tiny_features((hw, hw))
    cfg = config_cls(
        chunk_size=chunk_size, n_action_steps=chunk_size // 2, max_state_dim=8, max_action_dim=8,
        num_inference_steps=3, image_resolution=(hw, hw), tokenizer_max_length=16, device=options.get("device", "cpu"),
        input_features=inputs, output_features=outputs,
    )
    with _seeded(seed):
        with _tiny_paligemma(module, width=32, image_size=hw):
            policy = policy_cls(cfg)
    tok = build_tiny_tokenizer(tiny_assets_dir() / "word-tokenizer")
    return _finish_tiny(family, policy, cfg, seed, {"google/paligemma-3b-pt-224": str(tok)}, **options)


_SMOLVLM_SPECIAL = {
    "image_token": "<image>", "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>",
    "video_token": "<video>",
}


def build_tiny_smolvlm(folder: Path, image_size: int = 56) -> Path:
    """A local SmolVLM2 folder: tiny config, word-level tokenizer, image/video processor files."""
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor
    from transformers import AutoTokenizer

    folder = Path(folder)
    if (folder / "config.json").is_file() and (folder / "processor_config.json").is_file():
        return folder
    tok_dir = build_tiny_tokenizer(folder.with_name(folder.name + "-tokenizer"), _SMOLVLM_SPECIAL)
    tok = AutoTokenizer.from_pretrained(tok_dir)
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    patch, scale = 14, 2
    seq = (image_size // patch) ** 2 // scale**2
    SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size={"longest_edge": image_size}, max_image_size={"longest_edge": image_size}),
        tokenizer=tok, video_processor=SmolVLMVideoProcessor(), image_seq_len=seq,
    ).save_pretrained(tmp)
    cfg = SmolVLMConfig(
        text_config=dict(model_type="llama", hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=32, vocab_size=len(tok),
                         max_position_embeddings=512),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           patch_size=patch, image_size=image_size),
        scale_factor=scale, image_token_id=tok.convert_tokens_to_ids("<image>"), vocab_size=len(tok),
    )
    cfg.save_pretrained(tmp)
    tmp.rename(folder) if not folder.exists() else None
    return folder


def make_tiny_smolvla(seed: int = 0, chunk_size: int = 8, **options) -> LeRobotPolicy:
    """SmolVLA on a 2-layer width-64 SmolVLM built from a local folder, random weights (offline)."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    hw = 56
    vlm = build_tiny_smolvlm(tiny_assets_dir() / "smolvlm-tiny", image_size=hw)
    inputs, outputs = _tiny_features((hw, hw))
    cfg = SmolVLAConfig(
        chunk_size=chunk_size, n_action_steps=chunk_size // 2, max_state_dim=8, max_action_dim=8, num_steps=3,
        resize_imgs_with_padding=(hw, hw), tokenizer_max_length=16, vlm_model_name=str(vlm), load_vlm_weights=False,
        num_vlm_layers=2, device=options.get("device", "cpu"), input_features=inputs, output_features=outputs,
    )
    with _seeded(seed):
        policy = SmolVLAPolicy(cfg)
    return _finish_tiny("smolvla", policy, cfg, seed, {}, **options)


def make_tiny_xvla(seed: int = 0, chunk_size: int = 8, **options) -> LeRobotPolicy:
    """X-VLA on a tiny Florence-2 (4-stage DaViT, 1-layer BART encoder), random weights (offline)."""
    from transformers import AutoTokenizer

    from lerobot.policies.xvla.configuration_xvla import XVLAConfig
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    hw = 64
    tok_dir = build_tiny_tokenizer(tiny_assets_dir() / "word-tokenizer")
    tok = AutoTokenizer.from_pretrained(tok_dir)
    width = 32
    florence = {
        "vision_config": {
            "depths": [1, 1, 1, 1], "embed_dim": [16, 16, 32, 32], "num_heads": [1, 1, 2, 2],
            "num_groups": [1, 1, 2, 2], "window_size": 2, "projection_dim": width, "drop_path_rate": 0.0,
            "max_position_embeddings": 16, "max_temporal_embeddings": 4,
        },
        "text_config": {
            "d_model": width, "encoder_layers": 1, "decoder_layers": 1, "encoder_attention_heads": 2,
            "decoder_attention_heads": 2, "encoder_ffn_dim": 64, "decoder_ffn_dim": 64,
            "vocab_size": len(tok), "max_position_embeddings": 128,
            "pad_token_id": tok.pad_token_id, "bos_token_id": tok.bos_token_id, "eos_token_id": tok.eos_token_id,
        },
        "pad_token_id": tok.pad_token_id, "bos_token_id": tok.bos_token_id, "eos_token_id": tok.eos_token_id,
    }
    inputs, outputs = _tiny_features((hw, hw))
    cfg = XVLAConfig(
        chunk_size=chunk_size, n_action_steps=chunk_size // 2, florence_config=florence, tokenizer_name=str(tok_dir),
        tokenizer_max_length=16, hidden_size=32, depth=2, num_heads=2, num_domains=2, len_soft_prompts=4,
        dim_time=16, max_len_seq=128, action_mode="auto", num_denoising_steps=3, max_state_dim=8, max_action_dim=8,
        device=options.get("device", "cpu"), input_features=inputs, output_features=outputs,
    )
    with _seeded(seed):
        policy = XVLAPolicy(cfg)
    return _finish_tiny("xvla", policy, cfg, seed, {}, **options)


_QWEN_SPECIAL = {
    "image_token": "<|image_pad|>", "video_token": "<|video_pad|>", "vision_start_token": "<|vision_start|>",
    "vision_end_token": "<|vision_end|>", "im_start_token": "<|im_start|>", "im_end_token": "<|im_end|>",
}
_QWEN_CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% for c in message['content'] %}{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endfor %}"
)


def build_tiny_qwen3vl(folder: Path, width: int = 32) -> Path:
    """A local Qwen3-VL folder (GR00T N1.7's backbone type): tiny config, tokenizer, processors."""
    from transformers import AutoTokenizer, Qwen2VLImageProcessor, Qwen3VLConfig, Qwen3VLVideoProcessor

    folder = Path(folder)
    if (folder / "config.json").is_file():
        return folder
    tok_dir = build_tiny_tokenizer(folder.with_name(folder.name + "-tokenizer"), _QWEN_SPECIAL, _QWEN_CHAT_TEMPLATE)
    tok = AutoTokenizer.from_pretrained(tok_dir)
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    tok.save_pretrained(tmp)
    px = 32 * 32
    Qwen2VLImageProcessor(min_pixels=px, max_pixels=px, patch_size=16, merge_size=2, temporal_patch_size=2).save_pretrained(tmp)
    Qwen3VLVideoProcessor(size={"shortest_edge": px, "longest_edge": px}, patch_size=16, merge_size=2,
                          temporal_patch_size=2).save_pretrained(tmp)
    ids = {k: tok.convert_tokens_to_ids(v) for k, v in _QWEN_SPECIAL.items()}
    Qwen3VLConfig(
        text_config=dict(hidden_size=width, intermediate_size=2 * width, num_hidden_layers=2, num_attention_heads=2,
                         num_key_value_heads=1, head_dim=16, vocab_size=len(tok), max_position_embeddings=1024,
                         rope_scaling={"rope_type": "default", "mrope_section": [2, 3, 3], "mrope_interleaved": True}),
        vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=16,
                           spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=width,
                           num_position_embeddings=64, deepstack_visual_indexes=[]),
        image_token_id=ids["image_token"], video_token_id=ids["video_token"],
        vision_start_token_id=ids["vision_start_token"], vision_end_token_id=ids["vision_end_token"],
    ).save_pretrained(tmp)
    tmp.rename(folder) if not folder.exists() else None
    return folder


def make_tiny_groot(seed: int = 0, chunk_size: int = 8, **options) -> LeRobotPolicy:
    """GR00T N1.7 on a tiny Qwen3-VL backbone and a 2-layer DiT action head, random weights (offline).

    lerobot builds GR00T from a checkpoint folder, so the random-weight model is first saved
    to a local folder (seeded, reused when present).
    """
    from lerobot.policies.groot.configuration_groot import GrootConfig
    from lerobot.policies.groot.groot_n1_7 import GR00TN17, GR00TN17Config
    from lerobot.policies.groot.modeling_groot import GrootPolicy

    hw, width = 32, 32
    backbone = build_tiny_qwen3vl(tiny_assets_dir() / "qwen3vl-tiny", width=width)
    ckpt = tiny_assets_dir() / f"groot-tiny-h{chunk_size}-seed{seed}"
    with _seeded(seed):
        if not (ckpt / "config.json").is_file():
            gcfg = GR00TN17Config(
                model_name=str(backbone), backbone_embedding_dim=width, select_layer=2, hidden_size=32,
                input_embedding_dim=32, max_state_dim=8, max_action_dim=8, action_horizon=chunk_size, max_seq_len=128,
                max_num_embodiments=32, image_crop_size=None, image_target_size=[hw, hw], num_inference_timesteps=3,
                model_dtype="float32", dtype="float32", attn_dropout=0.0,
                diffusion_model_cfg={"positional_embeddings": None, "num_layers": 2, "num_attention_heads": 2,
                                     "attention_head_dim": 16, "norm_type": "ada_norm", "dropout": 0.0,
                                     "final_dropout": True, "output_dim": 32, "interleave_self_attention": True},
                vl_self_attention_cfg={"positional_embeddings": None, "num_layers": 1, "num_attention_heads": 2,
                                       "attention_head_dim": 16, "dropout": 0.0, "final_dropout": True},
            )
            tmp = ckpt.with_name(ckpt.name + f".tmp{os.getpid()}")
            GR00TN17(gcfg, load_backbone_weights=False).save_pretrained(tmp)
            tmp.rename(ckpt) if not ckpt.exists() else None
        inputs, outputs = _tiny_features((hw, hw))
        cfg = GrootConfig(
            base_model_path=str(ckpt), chunk_size=chunk_size, n_action_steps=chunk_size, max_state_dim=8,
            max_action_dim=8, input_features=inputs, output_features=outputs, device=options.get("device", "cpu"),
            use_bf16=False, image_size=(hw, hw),
        )
        policy = GrootPolicy(cfg)
    # lerobot's VLM-encode step names the hub backbone; point it at the local one (built lazily).
    return _finish_tiny("groot", policy, cfg, seed, {}, {"GrootN17VLMEncodeStep": {"model_name": str(backbone)}},
                        **options)
