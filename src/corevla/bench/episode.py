"""Run one LangSwitch episode under the paper's validity rules.

An episode is invalid when scene construction fails, when the switch never fires (the
pre-switch task finished first, or the episode ended before the switch tick), or when
the post-switch goal is already satisfied at switch time (Appendix "Evaluation Metrics").
Success is the current instruction's predicate, read at every control step.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from corevla.bench.controllers import Controller
from corevla.envs.langswitch.env import LangSwitchEnv
from corevla.envs.langswitch.pairs import PAIR_BY_NAME, EpisodeSpec

FrameHook = Callable[[LangSwitchEnv, int], None]


def run_episode(
    env: LangSwitchEnv,
    controller: Controller,
    spec: EpisodeSpec,
    method: str = "bare",
    on_step: FrameHook | None = None,
) -> dict:
    t0 = time.perf_counter()
    rec = dict(
        bench="langswitch",
        policy=controller.name,
        method=method,
        task=spec.task,
        family=PAIR_BY_NAME[spec.task].family if spec.is_switch else "no-switch",
        timing=spec.timing,
        seed=spec.seed,
        instruction=spec.old.text,
        new_instruction=spec.new.text if spec.new else None,
        switch_tick=spec.switch_tick,
        valid=True,
        invalid_reason=None,
        success=False,
        steps=0,
    )
    try:
        env.reset(spec.seed, spec.old)
    except Exception as e:  # scene construction failed: invalid for every method alike
        rec.update(valid=False, invalid_reason=f"scene construction failed: {e}")
        rec["wall_s"] = time.perf_counter() - t0
        return rec
    controller.start(env, spec.old, spec.seed)
    switched = False
    step = -1
    policy_steps = 0  # the cap counts policy control steps; recovery motions are not counted
    while policy_steps < spec.cap:
        step += 1
        if spec.is_switch and not switched and policy_steps == spec.switch_tick:
            env.set_instruction(spec.new)
            if env.success_now:
                rec.update(valid=False, invalid_reason="post-switch goal already satisfied at switch time")
                break
            controller.switch(spec.new)
            switched = True
        ok = env.step(controller.act())
        if not getattr(controller, "in_recovery", False):
            policy_steps += 1
        rec["steps"] = step + 1
        if on_step is not None:
            on_step(env, step)
        if ok:
            if spec.is_switch and not switched:
                rec.update(valid=False, invalid_reason="switch never fired: pre-switch task finished first")
            else:
                rec["success"] = True
            break
    else:
        if spec.is_switch and not switched:
            rec.update(valid=False, invalid_reason="switch never fired: episode ended before the switch tick")
    return finish_record(rec, controller, t0)


def finish_record(rec: dict, controller: Controller, t0: float) -> dict:
    """Add what the controller reports of the episode (CoRe: triggers, recoveries), the
    post-handoff steps and the wall time to an episode record."""
    info = getattr(controller, "episode_info", None)
    if info is not None:
        rec.update(info())
        first = rec.get("first_trigger_step")
        if first is not None:  # control steps after the first trigger, recoveries excluded
            rec["post_handoff_steps"] = rec["steps"] - first - rec.get("recovery_steps", 0)
    rec["wall_s"] = round(time.perf_counter() - t0, 3)
    return rec
