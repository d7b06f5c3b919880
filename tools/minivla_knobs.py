"""A minivla checkpoint run with other deployment settings, for any ``--policy`` argument.

The registry loads ``file.py:factory`` policies, so the evaluation and diagnosis tools
can run a checkpoint with, e.g., N = 4 actions executed per query or 10 Euler steps
without a new command-line option. Settings come from the environment (worker processes
inherit it): ``CKPT`` (checkpoint folder, required), ``NEXEC`` (executed_steps),
``EULER`` (euler_steps) and ``NOISE`` (noise_scale, the flow-noise temperature). An
evaluation's results store keys episodes on the ``--policy`` string, which does not show
these variables: give each setting its own ``--out``.

    CKPT=checkpoints/minivla_r6s_s17 EULER=10 .venv/bin/python tools/diagnose_stack.py \\
        --policy tools/minivla_knobs.py:make
"""

from __future__ import annotations

import os


def make(**options):
    from corevla.policy.minivla.weights import load_policy

    if "CKPT" not in os.environ:
        raise ValueError("tools/minivla_knobs.py needs CKPT=<minivla checkpoint folder> in the environment")
    env = {"executed_steps": os.environ.get("NEXEC"), "euler_steps": os.environ.get("EULER"),
           "noise_scale": os.environ.get("NOISE")}
    return load_policy(os.environ["CKPT"], **options, **{k: v for k, v in env.items() if v})  # load_policy casts
