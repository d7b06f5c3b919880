"""minivla checkpoints: safe to load, no network, small.

A checkpoint directory (``corevla train --out CKPT``) holds
- ``model.safetensors``: the trainable weights (``model.*``), the normalisation
  statistics (``norm.*``), and in the safetensors metadata the ``MiniVLAConfig``
  (``config``, JSON) and training facts (``info``, JSON). This file alone is what ships;
  the frozen encoders come from their registry packages. safetensors stores raw tensors
  only, so loading never unpickles an object.
- ``train_state.pt``: optimiser state, step, RNG state and loss log for resuming,
  loaded with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

from corevla.policy.minivla.configuration import MiniVLAConfig
from corevla.policy.minivla.normalization import STAT_NAMES, Normalizer

FORMAT = "corevla-minivla"
FORMAT_VERSION = "1"
WEIGHTS_FILE = "model.safetensors"
TRAIN_STATE_FILE = "train_state.pt"
# Where the bundled, trained weights ship inside the package.
BUNDLED_WEIGHTS = Path(__file__).resolve().parent / "weights" / WEIGHTS_FILE
# Its detection bank (`corevla calibrate --policy minivla`), shipped beside it.
BUNDLED_BANK = BUNDLED_WEIGHTS.parent / "bank.npz"
# Until weights that meet issue 3's floors ship, `make demo` and the end-to-end test run the
# best committed work-in-progress checkpoint and its bank instead: the stand-in. It lives in
# the repository checkout (checkpoints/), not in an installed package; STAND_IN_KEY is its
# name in envs/langswitch/min_completion.json and in the committed eval stores (results/).
STAND_IN_KEY = "checkpoints/minivla_s33_robotface250"
STAND_IN = Path(__file__).resolve().parents[4] / STAND_IN_KEY


def _safetensors():
    try:
        import safetensors.torch as st
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("minivla checkpoints need safetensors: `.venv/bin/pip install safetensors==0.8.0`") from e
    return st


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def weights_path(ckpt: str | os.PathLike) -> Path:
    """A checkpoint directory or a ``.safetensors`` file -> the weights file."""
    p = Path(ckpt)
    if p.is_dir():
        p = p / WEIGHTS_FILE
    if not p.is_file():
        raise FileNotFoundError(
            f"no minivla weights at {p}: pass a checkpoint directory written by `corevla train --out DIR` "
            "or its model.safetensors file"
        )
    return p


def save_weights(path: Path, model: torch.nn.Module, normalizer: Normalizer, cfg: MiniVLAConfig, info: dict) -> None:
    st = _safetensors()
    tensors = {f"model.{k}": v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    tensors.update({f"norm.{k}": v.contiguous() for k, v in normalizer.state_dict().items()})
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(cfg.to_dict(), sort_keys=True),
        "info": json.dumps(info, sort_keys=True),
    }
    _atomic(Path(path), lambda tmp: st.save_file(tensors, str(tmp), metadata=meta))


def load_weights(ckpt: str | os.PathLike) -> tuple[MiniVLAConfig, dict[str, torch.Tensor], Normalizer, dict, str]:
    """-> (config, model state dict, normaliser, info, sha256 of the weights file)."""
    st = _safetensors()
    p = weights_path(ckpt)
    with st.safe_open(str(p), framework="pt") as f:
        meta = f.metadata() or {}
        if meta.get("format") != FORMAT:
            raise ValueError(f"{p} is not a minivla checkpoint (metadata format={meta.get('format')!r})")
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{p} has minivla checkpoint format {meta.get('format_version')!r}; this corevla reads "
                f"{FORMAT_VERSION!r}"
            )
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    cfg = MiniVLAConfig.from_dict(json.loads(meta["config"]))
    info = json.loads(meta.get("info", "{}"))
    model_sd = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    norm = Normalizer(cfg.relative_dims, **{n: tensors[f"norm.{n}"] for n in STAT_NAMES if f"norm.{n}" in tensors})
    sha = hashlib.sha256(p.read_bytes()).hexdigest()
    return cfg, model_sd, norm, info, sha


def save_train_state(path: Path, state: dict) -> None:
    _atomic(Path(path), lambda tmp: torch.save(state, str(tmp)))


def load_train_state(path: Path) -> dict:
    return torch.load(str(path), map_location="cpu", weights_only=True)


# Settings that only change how the trained network is run, not its weights.
DEPLOYMENT_KNOBS = ("executed_steps", "euler_steps", "noise_scale")


def load_policy(ckpt: str | os.PathLike | None = None, seed: int = 0, **knobs: float):
    """Build a :class:`MiniVLAPolicy` from a checkpoint (default: the bundled weights).

    ``knobs`` override deployment settings of the checkpoint's config (``DEPLOYMENT_KNOBS``:
    N executed per query, Euler steps of the flow, the flow-noise temperature); the policy's
    name records them, so results of a run with overrides are not mixed up with the
    checkpoint's own (and a detection bank, tied to the name, is calibrated per setting).
    Needs no network: the frozen encoders load from their installed packages."""
    import dataclasses

    from corevla.policy.minivla.policy import MiniVLAPolicy

    unknown = sorted(set(knobs) - set(DEPLOYMENT_KNOBS))
    if unknown:
        raise ValueError(f"unknown minivla deployment setting(s) {unknown}; valid: {list(DEPLOYMENT_KNOBS)}")

    if ckpt is None:
        if not BUNDLED_WEIGHTS.is_file():
            raise FileNotFoundError(
                f"no bundled minivla weights at {BUNDLED_WEIGHTS} yet (issue 3: no checkpoint meets its "
                f"floors). Pass a checkpoint instead, e.g. the committed stand-in --policy {STAND_IN_KEY} "
                f"(with its bank {STAND_IN_KEY}/bank.npz), or train one with "
                "`corevla train --data DIR --out CKPT`"
            )
        ckpt = BUNDLED_WEIGHTS
    cfg, model_sd, norm, info, sha = load_weights(ckpt)
    knobs = {k: type(getattr(cfg, k))(v) for k, v in knobs.items() if v is not None}  # as the config types it
    knobs = {k: v for k, v in knobs.items() if v != getattr(cfg, k)}
    name = f"minivla@{sha[:12]}" + "".join(f"+{k}={v}" for k, v in sorted(knobs.items()))
    cfg = dataclasses.replace(cfg, **knobs)  # MiniVLAConfig validates the new values
    return MiniVLAPolicy.from_state(cfg, model_sd, norm, name=name, info=info, seed=seed)


def load_untrained_policy(seed: int = 0):
    """The minivla architecture with random weights: same compute, for speed benchmarks and tests."""
    from corevla.policy.minivla.policy import MiniVLAPolicy

    return MiniVLAPolicy.untrained(seed=int(seed))
