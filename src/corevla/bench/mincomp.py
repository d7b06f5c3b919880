"""Minimum completion time M_A per skill: the earliest success step over clean rollouts.

Paper, Appendix "Perturbation Injection and Timing": M_A is measured per backbone over
20 clean rollouts per skill; switch ticks are fractions of it. Results are merged into
``envs/langswitch/min_completion.json`` under the policy's name (a checkpoint path given
another way, absolute say, updates the entry that names the same folder: ``pairs.table_key``).

``from_run`` reads the same figure from the bare No-Switch records of a ``corevla eval``
run instead of rolling out again: per skill the first ``episodes`` seeds in seed order.

A policy that never succeeds at a skill has no M_A, and its switch pairs from that skill
cannot be timed; this is an error unless ``fallback`` names a policy already in the table
(e.g. ``expert``), whose M_A is then used for that skill and recorded under ``M_A_source``
(the paper is silent: its backbones complete every skill). The rate stays the measured 0.
"""

from __future__ import annotations

import json
from datetime import date
from pathlib import Path

from tqdm import tqdm

from corevla.envs.langswitch.pairs import MIN_COMPLETION_FILE, make_spec, table_key


def measure_min_completion(policy: str, episodes: int, seed_start: int, skills: list[str],
                           fallback: str | None = None) -> dict:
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
            m_a[skill], rates[skill] = _earliest_success(policy, skill, recs, fallback)
    env.close()
    return _merge(policy, m_a, rates, episodes, [seed_start, seed_start + episodes - 1], fallback)


def from_run(run_dir: Path, policy: str, episodes: int, skills: list[str], fallback: str | None = None) -> dict:
    """M_A from the valid bare No-Switch episodes of an eval run (its checked records)."""
    from corevla.bench.report import load_runs

    recs = [r for r, _ in load_runs([Path(run_dir)])[0]
            if r.get("family") == "no-switch" and r.get("method") == "bare" and r.get("valid")]
    named = table_key(dict.fromkeys(r["policy"] for r in recs if r.get("policy")), policy)  # the run's name for it
    recs = [r for r in recs if r.get("policy") == named]
    m_a, rates, seeds = {}, {}, []
    for skill in skills:
        mine = sorted((r for r in recs if r["task"] == skill), key=lambda r: r["seed"])[:episodes]
        if len(mine) < episodes:
            raise ValueError(f"{run_dir}: {len(mine)} valid bare No-Switch {skill} episodes of {policy}, need "
                             f"{episodes}: pass --episodes {len(mine)} to use those" if mine else
                             f"{run_dir}: no valid bare No-Switch {skill} episode of {policy}: run them with "
                             f"`corevla eval --policy {policy} --skills {skill} --out DIR`")
        m_a[skill], rates[skill] = _earliest_success(policy, skill, mine, fallback)
        seeds += [r["seed"] for r in mine]
    return _merge(policy, m_a, rates, episodes, [min(seeds), max(seeds)], fallback)


def _earliest_success(policy: str, skill: str, recs: list[dict], fallback: str | None = None) -> tuple[int | None, float]:
    """M_A (the earliest success step; None with a fallback when there is no success) and
    the success rate of clean episode records."""
    steps = [r["steps"] for r in recs if r["success"]]
    if not steps:
        if fallback is None:
            raise RuntimeError(f"{policy} never succeeded at {skill} in {len(recs)} clean rollouts: M_A undefined "
                               "(`corevla mincomp --fallback expert` times its switches by the expert's M_A instead)")
        return None, 0.0
    return min(steps), len(steps) / len(recs)


def _merge(policy: str, m_a: dict, rates: dict, episodes: int, seeds: list[int], fallback: str | None = None) -> dict:
    table = json.loads(MIN_COMPLETION_FILE.read_text()) if MIN_COMPLETION_FILE.exists() else {}
    policy = table_key(table, policy) or policy  # the entry already naming this checkpoint, if any
    entry = table.get(policy, {})  # skills not measured now keep their earlier values
    source = {k: v for k, v in entry.get("M_A_source", {}).items() if k not in m_a}
    missing = [k for k, v in m_a.items() if v is None]
    if missing:
        ref = table.get(table_key(table, fallback) or fallback, {}).get("M_A", {})
        if any(k not in ref for k in missing):
            raise RuntimeError(f"fallback {fallback!r} has no M_A for {', '.join(k for k in missing if k not in ref)} "
                               f"in {MIN_COMPLETION_FILE}; measure it first with `corevla mincomp --policy {fallback}`")
        for k in missing:
            m_a[k] = ref[k]
            source[k] = f"{fallback} (no success of {policy} in {episodes} rollouts)"
    table[policy] = dict(
        M_A={**entry.get("M_A", {}), **m_a},
        success_rate={**entry.get("success_rate", {}), **rates},
        episodes=episodes, seeds=seeds, date=str(date.today()),
    )
    if source:
        table[policy]["M_A_source"] = source
    MIN_COMPLETION_FILE.write_text(json.dumps(table, indent=2, sort_keys=True) + "\n")
    return table[policy]
