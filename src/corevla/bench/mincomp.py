"""Minimum completion time M_A per skill: the earliest success step over clean rollouts.

Paper, Appendix "Perturbation Injection and Timing": M_A is measured per backbone over
20 clean rollouts per skill; switch ticks are fractions of it. Results are merged into
``envs/langswitch/min_completion.json`` under the policy's name.

``from_run`` reads the same figure from the bare No-Switch records of a ``corevla eval``
run instead of rolling out again: per skill the first ``episodes`` seeds in seed order.
"""

from __future__ import annotations

import json
from datetime import date
from pathlib import Path

from tqdm import tqdm

from corevla.envs.langswitch.pairs import MIN_COMPLETION_FILE, make_spec


def measure_min_completion(policy: str, episodes: int, seed_start: int, skills: list[str]) -> dict:
    from corevla.bench.controllers import make_controller
    from corevla.bench.episode import run_episode
    from corevla.envs.langswitch.env import LangSwitchEnv

    env = LangSwitchEnv()
    ctrl = make_controller(policy)
    m_a, rates = {}, {}
    with tqdm(total=episodes * len(skills), desc=f"M_A {policy}", unit="ep") as bar:
        for skill in skills:
            recs = []
            for seed in range(seed_start, seed_start + episodes):
                recs.append(run_episode(env, ctrl, make_spec(seed, skill, None, None)))
                bar.update(1)
            m_a[skill], rates[skill] = _earliest_success(policy, skill, recs)
    env.close()
    return _merge(policy, m_a, rates, episodes, [seed_start, seed_start + episodes - 1])


def from_run(run_dir: Path, policy: str, episodes: int, skills: list[str]) -> dict:
    """M_A from the valid bare No-Switch episodes of an eval run (its checked records)."""
    from corevla.bench.report import load_runs

    recs = [r for r, _ in load_runs([Path(run_dir)])[0]
            if r.get("family") == "no-switch" and r.get("method") == "bare" and r.get("valid")
            and r.get("policy") == policy]
    m_a, rates, seeds = {}, {}, []
    for skill in skills:
        mine = sorted((r for r in recs if r["task"] == skill), key=lambda r: r["seed"])[:episodes]
        if len(mine) < episodes:
            raise ValueError(f"{run_dir}: {len(mine)} bare No-Switch {skill} episodes of {policy}, need {episodes}")
        m_a[skill], rates[skill] = _earliest_success(policy, skill, mine)
        seeds += [r["seed"] for r in mine]
    return _merge(policy, m_a, rates, episodes, [min(seeds), max(seeds)])


def _earliest_success(policy: str, skill: str, recs: list[dict]) -> tuple[int, float]:
    """M_A (the earliest success step) and the success rate of clean episode records."""
    steps = [r["steps"] for r in recs if r["success"]]
    if not steps:
        raise RuntimeError(f"{policy} never succeeded at {skill} in {len(recs)} clean rollouts: M_A undefined")
    return min(steps), len(steps) / len(recs)


def _merge(policy: str, m_a: dict, rates: dict, episodes: int, seeds: list[int]) -> dict:
    table = json.loads(MIN_COMPLETION_FILE.read_text()) if MIN_COMPLETION_FILE.exists() else {}
    entry = table.get(policy, {})  # skills not measured now keep their earlier values
    table[policy] = dict(
        M_A={**entry.get("M_A", {}), **m_a},
        success_rate={**entry.get("success_rate", {}), **rates},
        episodes=episodes, seeds=seeds, date=str(date.today()),
    )
    MIN_COMPLETION_FILE.write_text(json.dumps(table, indent=2, sort_keys=True) + "\n")
    return table[policy]
