"""The nine LangSwitch switch pairs, the three timings and per-episode specs.

Paper, Appendix "LangSwitch" (pair table) and "Perturbation Injection and Timing":
switch tick = max(8, floor(f * M_A)) with f in {0.30, 0.55, 0.75} and M_A the policy's
minimum completion time of the pre-switch skill; caps of 600 control steps (1,200 for
stack->stack). Instructions are drawn from the episode seed's own generator.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from corevla.envs.langswitch.instructions import SKILLS, SLOTS, TEMPLATES, Instruction
from corevla.envs.langswitch.layout import Layout, layout_rng, sample_layout


@dataclass(frozen=True)
class Pair:
    name: str  # "old-new"
    family: str  # re-grounding | re-skilling | conflict
    old: str
    new: str
    relation: str


PAIRS: tuple[Pair, ...] = (
    Pair("pick-pick", "re-grounding", "pick", "pick", "different color"),
    Pair("push-push", "re-grounding", "push", "push", "different color"),
    Pair("place-place", "re-grounding", "place", "place", "different color and bin"),
    Pair("pick-push", "re-skilling", "pick", "push", "different color"),
    Pair("place-pull", "re-skilling", "place", "pull", "different color"),
    Pair("stack-pick", "re-skilling", "stack", "pick", "leftover cube"),
    Pair("push-pull", "conflict", "push", "pull", "same color"),
    Pair("place-push", "conflict", "place", "push", "same color"),
    Pair("stack-stack", "conflict", "stack", "stack", "different top color"),
)
PAIR_BY_NAME = {p.name: p for p in PAIRS}
FAMILIES = ("re-grounding", "re-skilling", "conflict")
TIMINGS = {"shallow": 0.30, "mid": 0.55, "deep": 0.75}
CAP = 600
CAP_STACK_STACK = 1200
MIN_SWITCH_TICK = 8
MIN_COMPLETION_FILE = Path(__file__).with_name("min_completion.json")


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that determines one LangSwitch episode (besides the policy)."""

    seed: int
    task: str  # skill name (No-Switch) or pair name
    timing: str | None
    old: Instruction
    new: Instruction | None
    switch_tick: int | None
    cap: int

    @property
    def is_switch(self) -> bool:
        return self.new is not None


def parse_pair(name: str) -> Pair:
    if name not in PAIR_BY_NAME:
        raise ValueError(f"unknown pair {name!r}; valid pairs: {', '.join(PAIR_BY_NAME)}")
    return PAIR_BY_NAME[name]


def _draw_instruction(rng, skill: str, color: str, *, base=None, slot=None) -> Instruction:
    template = int(rng.integers(len(TEMPLATES[skill])))
    if skill in ("pick", "place") and slot is None:
        slot = SLOTS[int(rng.integers(2))]
    return Instruction(skill, color, slot=slot if skill in ("pick", "place") else None, base=base, template=template)


def draw_instructions(seed: int, task: str, layout: Layout | None = None) -> tuple[Instruction, Instruction | None]:
    """Old (and for a pair, new) instruction of an episode, keyed by its seed."""
    lay = layout or sample_layout(seed)
    rng = layout_rng(seed, 1)
    cols = list(lay.colors)
    order = [cols[i] for i in rng.permutation(len(cols))]
    if task in SKILLS:
        return _draw(rng, task, order), None
    pair = parse_pair(task)
    old = _draw(rng, pair.old, order)
    if pair.name == "stack-pick":
        leftover = next(c for c in cols if c not in old.referenced_colors)
        new = _draw_instruction(rng, "pick", leftover)
    elif pair.name == "stack-stack":
        new_top = old.base[int(rng.integers(2))]
        other = next(c for c in old.base if c != new_top)
        new = _draw_instruction(rng, "stack", new_top, base=(old.color, other))
    elif pair.relation == "same color":
        new = _draw_instruction(rng, pair.new, old.color)
    else:
        color = next(c for c in order if c != old.color)
        slot = None
        if pair.name == "place-place":
            slot = next(s for s in SLOTS if s != old.slot)
        new = _draw_instruction(rng, pair.new, color, slot=slot)
    return old, new


def _draw(rng, skill: str, order: list[str]) -> Instruction:
    if skill == "stack":
        return _draw_instruction(rng, "stack", order[0], base=(order[1], order[2]))
    return _draw_instruction(rng, skill, order[0])


def switch_tick(timing: str, m_a: int) -> int:
    if timing not in TIMINGS:
        raise ValueError(f"unknown timing {timing!r}; valid timings: {', '.join(TIMINGS)}")
    return max(MIN_SWITCH_TICK, math.floor(TIMINGS[timing] * m_a))


class MinCompletionMissing(LookupError):
    """No minimum completion times M_A were measured for a policy (``corevla mincomp``)."""


_SOURCE_ROOT = Path(__file__).resolve().parents[4]  # the checkout, when run from it


def table_key(table: dict, policy: str) -> str | None:
    """The key of a per-policy table (min_completion.json, perturb_phases.json) that names
    ``policy``: the same string, or, for a checkpoint path, a key naming the same folder
    (relative keys read against the working directory and the checkout's root), so that
    ``/abs/path/checkpoints/X`` finds ``checkpoints/X``."""
    if policy in table:
        return policy
    path = Path(policy)
    if not path.exists():
        return None
    target = path.resolve()
    for key in table:
        if any((base / key).resolve() == target for base in (Path.cwd(), _SOURCE_ROOT)):
            return key
    return None


def load_min_completion(policy: str) -> dict[str, int]:
    """M_A per skill for ``policy`` (written by ``corevla mincomp``); raises
    :class:`MinCompletionMissing` with what to run when there are none."""
    table = json.loads(MIN_COMPLETION_FILE.read_text()) if MIN_COMPLETION_FILE.exists() else {}
    key = table_key(table, policy)
    if key is None:
        raise MinCompletionMissing(
            f"no minimum completion times M_A for policy {policy!r} in {MIN_COMPLETION_FILE} (switch ticks are "
            f"fractions of M_A): measure them with `corevla mincomp --policy {policy}`, or from a No-Switch run "
            f"with `corevla mincomp --policy {policy} --from-run DIR` (known: {', '.join(table) or 'none'})"
        )
    return {k: int(v) for k, v in table[key]["M_A"].items()}


def make_spec(seed: int, task: str, timing: str | None, m_a: dict[str, int] | None) -> EpisodeSpec:
    old, new = draw_instructions(seed, task)
    if new is None:
        return EpisodeSpec(seed, task, None, old, None, None, CAP)
    if timing is None or m_a is None:
        raise ValueError("a switch episode needs a timing and the policy's minimum completion times")
    cap = CAP_STACK_STACK if task == "stack-stack" else CAP
    return EpisodeSpec(seed, task, timing, old, new, switch_tick(timing, m_a[old.skill]), cap)
