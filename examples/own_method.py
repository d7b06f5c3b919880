"""A recovery method of your own, benchmarked beside CoRe on the same episodes.

Any ``corevla eval`` or ``corevla perturb run`` takes ``--method FILE.py:FACTORY`` next to
the built-in methods; every method of a run plays the same manifest (seeds, switch ticks,
policy noise), so the tables pair them episode by episode::

    .venv/bin/corevla eval --policy checkpoints/minivla_s33_robotface250 \\
        --method bare,core,examples/own_method.py:make --pairs all --episodes 20 \\
        --seed-start 2000 --validity static --out runs/mine
    .venv/bin/corevla report runs/mine      # the LangSwitch table with a row per method

``FACTORY(policy, bank)`` gets the loaded frozen Policy and the path of the run's detection
bank (the one beside the policy, or ``--bank``; the run needs one, as CoRe's methods do) and
returns a controller with the members the episode loop calls (``bench.controllers.Controller``):
``name``, ``start(env, instruction, seed)``, ``switch(instruction)``, ``act()`` and
``interrupt()``; optionally ``in_recovery`` (steps it takes while True do not count against
the episode cap), ``episode_info()`` (fields added to the episode record) and, under
``corevla perturb``, ``set_clean_reference(q, objects)``.

The method here is the naive baseline a reader asks about first: **re-query at the switch**.
The frozen policy runs bare, but when the instruction changes it drops the rest of the chunk
in flight and queries the policy under the new instruction at once, instead of finishing
the chunk planned for the old one. No detection, no realignment.
"""

from __future__ import annotations

from corevla.bench.controllers import PolicyController


class RequeryAtSwitch(PolicyController):
    """The bare policy, re-queried as soon as the instruction changes."""

    def start(self, env, instruction, seed: int) -> None:
        super().start(env, instruction, seed)
        self.dropped = 0  # actions of the old instruction's chunk left unexecuted

    def switch(self, instruction) -> None:
        super().switch(instruction)
        self.dropped += len(self.queue)
        self.queue = []  # the next act() queries the policy under the new instruction

    def episode_info(self) -> dict:
        return dict(dropped_actions=self.dropped)


def make(policy, bank=None) -> RequeryAtSwitch:
    """``--method examples/own_method.py:make``; the bank is not used by this method."""
    return RequeryAtSwitch(policy)
