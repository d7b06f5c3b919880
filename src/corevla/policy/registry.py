"""Find a policy by name or path: what ``corevla serve --policy NAME_OR_PATH`` loads.

``load_policy`` accepts, in this order:

0. a policy server's address, ``ws://HOST:PORT`` or ``wss://...`` (``corevla serve``, or any
   server speaking its protocol): a :class:`~corevla.policy.remote.RemotePolicy`, the options
   going to it (``api_key``, ``connect_timeout_s``);
1. a registered name (``registered_policies()``), e.g. ``minivla`` or ``lerobot-tiny/pi0``;
2. a minivla checkpoint (``corevla train --out`` folder or its ``model.safetensors``);
3. a LeRobot checkpoint folder (``config.json`` whose ``type`` is pi0, pi05, smolvla,
   groot or xvla, plus ``model.safetensors``), wrapped by :mod:`corevla.policy.lerobot`;
4. ``package.module:factory`` or ``path/to/file.py:factory`` (when no such path exists): the
   callable is called with the options and must return a Policy (``examples/own_policy.py``).

:func:`resolve_policy` finds the factory without calling it, so that commands refuse a
name no form accepts before they start any work (:class:`PolicySpecError`).

Factories are registered as ``"module:attr"`` strings and imported only when used, so this
module imports neither torch nor lerobot. To add a policy under a name of its own:

    register_policy("my-vla", "my_package.policies:make")

either at the bottom of this file (``_BUILTIN``) or from the policy's own package.
"""

from __future__ import annotations

import functools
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


class PolicySpecError(ValueError):
    """A policy name or path that no loader accepts (see the module docstring for the forms)."""


def register_policy(name: str, factory: str | Callable[..., Policy], *, overwrite: bool = False) -> None:
    """Register ``factory`` (callable or ``"module:attr"``) under ``name``."""
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"policy name {name!r} is already registered; pass overwrite=True to replace it")
    _REGISTRY[name] = factory


def registered_policies() -> list[str]:
    return sorted(_REGISTRY)


def resolve_factory(spec: str, what: str = "policy") -> Callable:
    """The callable named by ``spec``, ``package.module:attr`` or ``path/to/file.py:attr``
    (a file is imported once per process). ``what`` names the thing in the errors."""
    target, _, attr = spec.rpartition(":")
    if not target or not attr:
        raise ValueError(f"factory spec {spec!r} must look like 'module:attr' or 'file.py:attr'")
    if target.endswith(".py"):
        path = Path(target).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"{what} factory file {path} does not exist")
        mod_name = f"_corevla_{what.replace(' ', '_')}_{path.stem}_{abs(hash(str(path)))}"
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
        raise AttributeError(f"{target} has no attribute {attr!r} (from {what} spec {spec!r})") from None


def _lerobot_family(folder: Path) -> str | None:
    cfg = folder / "config.json"
    if not cfg.is_file():
        return None
    try:
        kind = json.loads(cfg.read_text()).get("type")
    except (json.JSONDecodeError, AttributeError):
        return None
    return kind if kind in LEROBOT_FAMILIES else None


def resolve_policy(name_or_path: str) -> Callable[..., Policy]:
    """The factory :func:`load_policy` calls for ``name_or_path``, found without loading any
    weights (a ``module:factory`` spec is imported), so that a command can refuse a policy it
    cannot build before it starts any work. Raises :class:`PolicySpecError` (a ValueError)
    that says which forms were tried."""
    if name_or_path.startswith(SERVER_SCHEMES):
        from corevla.policy.remote import RemotePolicy

        return functools.partial(RemotePolicy, name_or_path)
    if name_or_path in _REGISTRY:
        factory = _REGISTRY[name_or_path]
        return resolve_factory(factory) if isinstance(factory, str) else factory
    path = Path(name_or_path)
    if (path.is_dir() and (path / "model.safetensors").is_file() and not (path / "config.json").is_file()) or (
        path.is_file() and path.suffix == ".safetensors"
    ):  # a minivla checkpoint (corevla train --out): its loader checks the format metadata
        from corevla.policy.minivla.weights import load_policy as load_minivla

        return functools.partial(load_minivla, path)
    if path.is_dir():
        if _lerobot_family(path) is not None:
            return functools.partial(_load_lerobot, path)
        raise PolicySpecError(
            f"folder {path} is neither a minivla checkpoint (model.safetensors without config.json) nor a "
            f"LeRobot checkpoint of a supported family {LEROBOT_FAMILIES} (config.json with a matching 'type')"
        )
    if ":" in name_or_path and not path.exists():
        try:
            return resolve_factory(name_or_path)
        except (ImportError, AttributeError, FileNotFoundError, ValueError) as e:
            raise PolicySpecError(f"policy factory {name_or_path!r} cannot be loaded: {e}") from e
    raise PolicySpecError(
        f"unknown policy {name_or_path!r}: not a registered name {registered_policies()}, "
        "not 'module:factory' or 'file.py:factory', not a minivla or LeRobot checkpoint folder, "
        "and not a policy server's ws:// address"
    )


def _load_lerobot(path: Path, **options) -> Policy:
    from corevla.policy.lerobot import LeRobotPolicy  # imports torch and lerobot only when used

    return LeRobotPolicy.from_pretrained(path, **options)


def load_policy(name_or_path: str, **options) -> Policy:
    """Build the policy named by ``name_or_path`` (see module docstring); options go to its factory."""
    return resolve_policy(name_or_path)(**options)


# Built-in names, imported only when loaded.
_BUILTIN: dict[str, str] = {
    f"lerobot-tiny/{family}": f"corevla.policy.lerobot:make_tiny_{family}" for family in LEROBOT_FAMILIES
}
_BUILTIN["minivla"] = "corevla.policy.minivla.weights:load_policy"  # the bundled small VLA
_BUILTIN["minivla-untrained"] = "corevla.policy.minivla.weights:load_untrained_policy"  # same compute, random weights
for _name, _spec in _BUILTIN.items():
    register_policy(_name, _spec)
