"""Find a policy by name or path: what ``corevla serve --policy NAME_OR_PATH`` loads.

``load_policy`` accepts, in this order:

0. a policy server's address, ``ws://HOST:PORT`` or ``wss://...`` (``corevla serve``, or any
   server speaking its protocol): a :class:`~corevla.policy.remote.RemotePolicy`, the options
   going to it (``api_key``, ``connect_timeout_s``);
1. a registered name (``registered_policies()``), e.g. ``lerobot-tiny/pi0``;
2. ``package.module:factory`` or ``path/to/file.py:factory``: the callable is called with
   the options and must return a Policy;
3. a minivla checkpoint (``corevla train --out`` folder or its ``model.safetensors``);
4. a LeRobot checkpoint folder (``config.json`` whose ``type`` is pi0, pi05, smolvla,
   groot or xvla, plus ``model.safetensors``), wrapped by :mod:`corevla.policy.lerobot`.

Factories are registered as ``"module:attr"`` strings and imported only when used, so this
module imports neither torch nor lerobot. To add a policy (e.g. the bundled MiniVLA):

    register_policy("minivla", "corevla.policy.minivla.loader:load_policy")

either at the bottom of this file (``_BUILTIN``) or from the policy's own package.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import sys
from pathlib import Path
from typing import Callable

from corevla.policy.protocol import Policy

LEROBOT_FAMILIES = ("pi0", "pi05", "smolvla", "groot", "xvla")
SERVER_SCHEMES = ("ws://", "wss://")  # a policy served by `corevla serve` (corevla.policy.remote)

_REGISTRY: dict[str, str | Callable[..., Policy]] = {}


def register_policy(name: str, factory: str | Callable[..., Policy], *, overwrite: bool = False) -> None:
    """Register ``factory`` (callable or ``"module:attr"``) under ``name``."""
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"policy name {name!r} is already registered; pass overwrite=True to replace it")
    _REGISTRY[name] = factory


def registered_policies() -> list[str]:
    return sorted(_REGISTRY)


def _resolve(spec: str) -> Callable[..., Policy]:
    target, _, attr = spec.rpartition(":")
    if not target or not attr:
        raise ValueError(f"factory spec {spec!r} must look like 'module:attr' or 'file.py:attr'")
    if target.endswith(".py"):
        path = Path(target).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"policy factory file {path} does not exist")
        mod_name = f"_corevla_policy_{path.stem}_{abs(hash(str(path)))}"
        if mod_name in sys.modules:
            module = sys.modules[mod_name]
        else:
            sp = importlib.util.spec_from_file_location(mod_name, path)
            module = importlib.util.module_from_spec(sp)
            sys.modules[mod_name] = module
            sp.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    try:
        return getattr(module, attr)
    except AttributeError:
        raise AttributeError(f"{target} has no attribute {attr!r} (from policy spec {spec!r})") from None


def _lerobot_family(folder: Path) -> str | None:
    cfg = folder / "config.json"
    if not cfg.is_file():
        return None
    try:
        kind = json.loads(cfg.read_text()).get("type")
    except (json.JSONDecodeError, AttributeError):
        return None
    return kind if kind in LEROBOT_FAMILIES else None


def load_policy(name_or_path: str, **options) -> Policy:
    """Build the policy named by ``name_or_path`` (see module docstring); options go to its factory."""
    if name_or_path.startswith(SERVER_SCHEMES):
        from corevla.policy.remote import RemotePolicy

        return RemotePolicy(name_or_path, **options)
    if name_or_path in _REGISTRY:
        factory = _REGISTRY[name_or_path]
        if isinstance(factory, str):
            factory = _resolve(factory)
        return factory(**options)
    path = Path(name_or_path)
    if (path.is_dir() and (path / "model.safetensors").is_file() and not (path / "config.json").is_file()) or (
        path.is_file() and path.suffix == ".safetensors"
    ):  # a minivla checkpoint (corevla train --out): its loader checks the format metadata
        from corevla.policy.minivla.weights import load_policy as load_minivla

        return load_minivla(path, **options)
    if path.is_dir():
        family = _lerobot_family(path)
        if family is not None:
            from corevla.policy.lerobot import LeRobotPolicy

            return LeRobotPolicy.from_pretrained(path, **options)
        raise ValueError(
            f"folder {path} is not a LeRobot checkpoint of a supported family {LEROBOT_FAMILIES} "
            "(its config.json lacks a matching 'type')"
        )
    if ":" in name_or_path and not path.exists():
        return _resolve(name_or_path)(**options)
    raise ValueError(
        f"unknown policy {name_or_path!r}: not a registered name {registered_policies()}, "
        "not 'module:factory' or 'file.py:factory', and not a LeRobot checkpoint folder"
    )


# Built-in names. The bundled MiniVLA registers here once it exists, as
#   "minivla": "corevla.policy.minivla:load_policy",
_BUILTIN: dict[str, str] = {
    f"lerobot-tiny/{family}": f"corevla.policy.lerobot:make_tiny_{family}" for family in LEROBOT_FAMILIES
}
_BUILTIN["minivla"] = "corevla.policy.minivla.weights:load_policy"  # the bundled small VLA
_BUILTIN["minivla-untrained"] = "corevla.policy.minivla.weights:load_untrained_policy"  # same compute, random weights
for _name, _spec in _BUILTIN.items():
    register_policy(_name, _spec)
