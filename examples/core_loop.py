"""CoRe around a frozen policy in a control loop of your own (no ``corevla eval`` harness).

The loop below is the whole protocol between a robot's control loop and CoRe:
``core.start`` when an episode begins, ``core.switch`` when the instruction changes,
``core.act()`` for every control step's action (the policy's, or during a recovery the
realignment's), and ``core.in_recovery`` to tell them apart. CoRe reads the robot only
through an ``Embodiment`` (``corevla.embodiment``), LangSwitch's here; pass
``CoReController(..., embodiment=lambda env: YourEmbodiment(env))`` for another robot.

    .venv/bin/python examples/core_loop.py                # the demo episode: place -> push, seed 2019
    .venv/bin/python examples/core_loop.py --seed 2001 --pair pick-push --timing mid

It prints each trigger and handoff as it happens and the episode's outcome.
"""

from __future__ import annotations

import argparse


def run(pair: str, timing: str, seed: int, max_policy_steps: int | None = None) -> dict:
    """One LangSwitch switch episode of the stand-in policy wrapped by CoRe; returns
    ``core.episode_info()`` with ``success`` and ``policy_steps`` added."""
    from corevla.bench.runner import worker_setup
    from corevla.core import CoReController
    from corevla.detect import load_bank
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.minivla.weights import STAND_IN, STAND_IN_KEY
    from corevla.policy.registry import load_policy

    worker_setup()  # one torch thread, the kernels eval uses: the same episode as `corevla eval`
    policy = load_policy(str(STAND_IN))
    core = CoReController(policy, load_bank(STAND_IN / "bank.npz"))
    spec = make_spec(seed, pair, timing, load_min_completion(STAND_IN_KEY))  # instructions and switch tick
    cap = spec.cap if max_policy_steps is None else min(spec.cap, max_policy_steps)
    env = LangSwitchEnv(camera_size=policy.metadata.image_size[0])
    try:
        env.reset(seed, spec.old)
        core.start(env, spec.old, seed)
        print(f"instruction: {spec.old.text!r}; at policy step {spec.switch_tick}: {spec.new.text!r}")
        policy_steps, success, recovering, switched = 0, False, False, False
        while policy_steps < cap and not success:
            if policy_steps == spec.switch_tick and not switched:
                switched = True
                env.set_instruction(spec.new)  # the robot's task (and its success predicate) changes
                core.switch(spec.new)  # CoRe is told the new instruction, nothing else
            success = env.step(core.act())
            if core.in_recovery != recovering:
                recovering = core.in_recovery
                r = core.recoveries[-1]
                print(f"policy step {policy_steps}: " + (
                    f"trigger ({r.trigger_reason}, s_t {r.trigger_score or float('nan'):.1f} against tau_k "
                    f"{r.trigger_threshold or float('nan'):.1f}), anchor at step {r.anchor_step}, "
                    f"restoring {r.restore or 'nothing'}" if recovering else "handoff to the policy"))
            policy_steps += 0 if core.in_recovery else 1
    finally:
        env.close()
    info = core.episode_info()
    info.update(success=bool(success), policy_steps=policy_steps)
    print(f"success: {success} after {policy_steps} policy steps and {info['recovery_steps']} recovery steps")
    return info


def main(argv=None) -> int:
    from corevla.bench.demo import DEMO_PAIR, DEMO_SEED, DEMO_TIMING

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pair", default=DEMO_PAIR)
    p.add_argument("--timing", default=DEMO_TIMING)
    p.add_argument("--seed", type=int, default=DEMO_SEED)
    p.add_argument("--max-policy-steps", type=int, default=None, help="stop earlier than the episode cap")
    a = p.parse_args(argv)
    run(a.pair, a.timing, a.seed, a.max_policy_steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
