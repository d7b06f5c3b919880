"""What drives the robot in an evaluation episode: one control step at a time."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np

from corevla.bench.tables import CONFORMAL_SUFFIX, ORACLE_SUFFIX, RETIRED_SUFFIXES, TCP_SUFFIX, split_method
from corevla.envs.langswitch.env import LangSwitchEnv
from corevla.envs.langswitch.expert import ScriptedExpert
from corevla.envs.langswitch.instructions import Instruction
from corevla.envs.langswitch.planner import Planner


class Controller(Protocol):
    name: str

    def start(self, env: LangSwitchEnv, instruction: Instruction, seed: int) -> None: ...

    def switch(self, instruction: Instruction) -> None: ...

    def act(self) -> np.ndarray: ...

    def interrupt(self) -> None:
        """Drop the plan in flight (a collision knocked the arm off it); the next ``act``
        plans afresh from the current state."""


class ExpertController:
    """The scripted expert; after a switch it re-plans for the new instruction (an oracle)."""

    name = "expert"

    def __init__(self):
        self._planner: Planner | None = None
        self._env: LangSwitchEnv | None = None
        self.expert: ScriptedExpert | None = None

    def start(self, env: LangSwitchEnv, instruction: Instruction, seed: int) -> None:
        if self._env is not env:
            self._env, self._planner = env, Planner(env)
        self.instruction = instruction
        self.expert = ScriptedExpert(env, instruction, self._planner)

    def switch(self, instruction: Instruction) -> None:
        self.instruction = instruction
        self.expert = ScriptedExpert(self._env, instruction, self._planner)

    def interrupt(self) -> None:
        self.expert = ScriptedExpert(self._env, self.instruction, self._planner)

    def act(self) -> np.ndarray:
        return next(self.expert)


class PolicyController:
    """A frozen VLA run bare: query every N control steps, execute the chunk open loop.

    The sampling noise of an episode is seeded with 10^6 + the environment seed, as in
    the paper's manifest-based runs.
    """

    POLICY_SEED_OFFSET = 1_000_000

    def __init__(self, policy, samples: int = 1, record_latents: bool = False):
        self.policy = policy
        self.samples = samples
        self.record_latents = record_latents
        self.name = policy.metadata.name.split("@")[0]
        self.n_exec = policy.metadata.executed_steps
        self.queue: list[np.ndarray] = []
        self.latents: list[np.ndarray] = []  # [K, D] per query when record_latents
        self.executed: list[np.ndarray] = []  # [N, A] executed chunk prefix per query
        self.prompts: list[str] = []
        self.tasks: list[str] = []  # skill of the instruction each query was issued under

    def start(self, env: LangSwitchEnv, instruction: Instruction, seed: int) -> None:
        import torch

        self.env, self.instruction = env, instruction
        self.gen = torch.Generator().manual_seed(self.POLICY_SEED_OFFSET + seed)
        self.queue = []
        self.latents, self.executed, self.prompts, self.tasks = [], [], [], []

    def switch(self, instruction: Instruction) -> None:
        self.instruction = instruction  # the frozen policy just sees the new prompt

    def query(self):
        obs = self.env.observe()
        out = self.policy.infer(obs, self.instruction.text, samples=self.samples, noise=self.gen)
        if self.record_latents:
            self.latents.append(np.asarray(out.latent))
            self.executed.append(np.asarray(out.actions[0, : self.n_exec]))
            self.prompts.append(self.instruction.text)
            self.tasks.append(self.instruction.skill)
        return out

    def interrupt(self) -> None:
        self.queue = []  # the next act() queries the policy at the current state

    def act(self) -> np.ndarray:
        if not self.queue:
            out = self.query()
            self.queue = list(out.actions[0, : self.n_exec])
        return self.queue.pop(0)


def default_bank(policy: str) -> Path | None:
    """The detection bank that ships beside a policy, if any: ``bank.npz`` in a checkpoint
    folder (or beside a ``.safetensors`` file); for ``minivla``, the bundled bank."""
    from corevla.policy.minivla.weights import BUNDLED_BANK, BUNDLED_WEIGHTS

    if policy == "minivla":
        return BUNDLED_BANK if BUNDLED_WEIGHTS.is_file() and BUNDLED_BANK.is_file() else None
    p = Path(policy)
    folder = p if p.is_dir() else p.parent if p.suffix == ".safetensors" and p.is_file() else None
    if folder is None or not (folder / BUNDLED_BANK.name).is_file():
        return None
    return folder / BUNDLED_BANK.name


def is_method_factory(method: str) -> bool:
    """A method of one's own: ``path/to/file.py:FACTORY`` or ``package.module:FACTORY``."""
    return ":" in method


def resolve_method_factory(method: str):
    """The factory of a method of one's own, imported (no policy or bank is loaded).
    ``factory(policy, bank)`` gets the loaded Policy and the detection bank's path (None
    when the run has none) and returns a :class:`Controller`. Raises ValueError."""
    from corevla.policy.registry import resolve_factory

    try:
        return resolve_factory(method, what="method")
    except (ImportError, AttributeError, FileNotFoundError, ValueError) as e:
        raise ValueError(f"method factory {method!r} cannot be loaded: {e}") from e


class MethodSpec(NamedTuple):
    variant: str  # "bare", a CoRe variant (corevla.core.VARIANTS) or a method factory spec
    threshold: str  # the detector's threshold kind: "quantile" or "conformal"
    oracle: bool  # a trigger at the switch (detection oracle), besides the detector's own
    anchor_space: str = "joint"  # Eq. 4's unchanged-instruction d_t: "joint" or "tcp" (+tcp)


def parse_method(method: str) -> MethodSpec:
    """``bare``, a CoRe variant (core, core-no-subset, anchor-rollback, episode-reset), or a
    variant with suffixes, each at most once, in any order: ``+conformal`` (its detector
    uses the conformal band instead of the fixed 0.95 quantile), ``+oracle`` (a detection
    oracle: the first query under the new instruction triggers a recovery; not the paper's
    method, an ablation that shows what the stages after detection achieve) and ``+tcp``
    (with the instruction unchanged, Eq. 4's d_t in TCP space, the paper's LIBERO form,
    instead of joint space)."""
    from corevla.core import VARIANTS

    if is_method_factory(method):
        resolve_method_factory(method)
        return MethodSpec(method, "quantile", False)
    for old, advice in RETIRED_SUFFIXES.items():
        if old in method:
            raise ValueError(f"method {method!r}: {advice}")
    variant, flags = split_method(method)
    spec = MethodSpec(variant, "conformal" if CONFORMAL_SUFFIX in flags else "quantile", ORACLE_SUFFIX in flags,
                      "tcp" if TCP_SUFFIX in flags else "joint")
    if variant == "bare" and not flags:
        return spec
    if variant not in VARIANTS:
        raise ValueError(f"unknown method {method!r}; valid: bare, {', '.join(VARIANTS)}, each variant "
                         f"optionally with {CONFORMAL_SUFFIX}, {ORACLE_SUFFIX} and/or {TCP_SUFFIX} "
                         f"(e.g. core{CONFORMAL_SUFFIX}), or a method of your own as FILE.py:FACTORY")
    return spec


def check_policy(policy: str, policy_server: str | None = None) -> None:
    """Refuse, before any worker starts, a policy that no episode could build: ``expert`` and
    a run whose every query goes to ``policy_server`` need nothing here; any other name must
    resolve in the policy registry (no weights are loaded). Raises ``PolicySpecError``."""
    if policy == "expert" or policy_server:
        return
    from corevla.policy.registry import resolve_policy

    resolve_policy(policy)


def make_controller(policy, method: str = "bare", bank: str | None = None) -> Controller:
    """``expert``, any name/path the policy registry loads (e.g. ``minivla``, or a policy
    server's ``ws://HOST:PORT``), or a Policy object (e.g. a ``RemotePolicy``), run bare or
    wrapped by CoRe (``method`` = core, core-no-subset, anchor-rollback, episode-reset,
    each optionally ``+conformal``, ``+oracle`` and/or ``+tcp``, see :func:`parse_method`; these need the detection
    ``bank`` made by ``corevla calibrate``), or by a method of one's own (``FILE.py:FACTORY``,
    :func:`resolve_method_factory`)."""
    if policy == "expert":
        if method != "bare":
            raise ValueError("the scripted expert runs bare only")
        return ExpertController()
    from corevla.policy.registry import load_policy

    if is_method_factory(method):
        return _own_method(policy, method, bank)
    variant, threshold, oracle, anchor_space = parse_method(method)
    if variant != "bare" and bank is None:
        name = policy if isinstance(policy, str) else policy.metadata.name
        raise ValueError(f"method {method!r} needs a detection bank: make one with `corevla calibrate --policy {name}`")
    pol = load_policy(policy) if isinstance(policy, str) else policy
    if variant == "bare":
        return PolicyController(pol)
    from corevla.config import CoReConfig
    from corevla.core import CoReController
    from corevla.detect import load_bank

    config = dataclasses.replace(CoReConfig(), anchor_space=anchor_space)
    return CoReController(pol, load_bank(bank), config=config, variant=variant, threshold=threshold, oracle=oracle)


def _own_method(policy, method: str, bank: str | None) -> Controller:
    """A method of one's own (``FILE.py:FACTORY``): ``factory(policy, bank)`` around the
    loaded policy, checked for the Controller members the episode loops call."""
    from corevla.embodiment import missing_members
    from corevla.policy.registry import load_policy

    factory = resolve_method_factory(method)
    pol = load_policy(policy) if isinstance(policy, str) else policy
    ctl = factory(pol, bank)
    missing = missing_members(ctl, Controller)  # the protocol's own member list, as for an Embodiment
    if missing:
        raise TypeError(f"method factory {method!r} returned a {type(ctl).__name__}, which lacks "
                        f"{', '.join(missing)} of corevla.bench.controllers.Controller")
    return ctl
