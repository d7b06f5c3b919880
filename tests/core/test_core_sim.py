"""Algorithm A1 mechanics on the real simulator, synthesizer, planner and policy code.

The policy is minivla with random weights (no trained weights are needed to exercise the
loop); the bank is fitted on Gaussian latents of the policy's width, so the policy's own
latents score far out of distribution and the detector fires. What is checked is the
machinery: detection -> anchor -> continuation (or its recorded synthesis failure) ->
realignment steps through the episode loop -> handoff, with records of every decision.
"""

import dataclasses

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def gaussian_bank(pol, loc: float, scale: float, seed: int):
    """A bank for every skill fitted on N(loc, scale) latents of the policy's width."""
    from corevla.config import CoReConfig
    from corevla.detect import fit_bank
    from corevla.envs.langswitch.instructions import SKILLS

    d = pol.metadata.latent_dim
    rng = np.random.default_rng(seed)
    eps = {k: [rng.normal(loc, scale, (12, d)) for _ in range(8)] for k in SKILLS}
    return fit_bank(eps, pol.metadata.name, d, 8, CoReConfig(), seeds_by_task={k: list(range(8)) for k in SKILLS},
                    conformal=False, extra=dict(action_std=[0.5] * 7), progress=False)


def test_core_loop_recovers_and_records_every_stage(tmp_path):
    from corevla.bench.episode import run_episode
    from corevla.config import CoReConfig
    from corevla.core import CoReController
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import make_spec
    from corevla.policy.minivla.weights import load_untrained_policy

    pol = load_untrained_policy(0)
    bank = gaussian_bank(pol, 3.0, 0.1, seed=0)  # far from its latents
    env = LangSwitchEnv(camera_size=128)  # minivla's image size
    core = CoReController(pol, bank, dataclasses.replace(CoReConfig(), refractory_queries=2))  # short refractory
    core.frames_dir = tmp_path / "frames"  # what `corevla eval --save-frames` sets
    m_a = dict(pick=132, push=60, pull=55, place=144, stack=310)
    for seed in range(10):
        spec = dataclasses.replace(make_spec(seed, "pick-push", "shallow", m_a), cap=90)
        rec = run_episode(env, core, spec, method="core")
        if rec["valid"]:
            break
    env.close()
    assert rec["valid"]
    assert rec["n_recoveries"] >= 1 and rec["false_triggers"] >= 1  # before the switch: counted, no recovery
    assert len(rec["false_trigger_events"]) == rec["false_triggers"]
    ft = rec["false_trigger_events"][0]
    assert ft["step"] <= spec.switch_tick and ft["query"] < core.switch_query and ft["task"] == "pick"
    assert ft["score"] > ft["threshold"] or ft["reason"] == "plateau"
    first = rec["recoveries"][0]
    assert core.switch_query == -(-spec.switch_tick // pol.metadata.executed_steps)  # first query under l'
    assert first["trigger_step"] > spec.switch_tick
    assert first["anchor_kind"] in ("onset", "start", "fallback")
    assert first["rollout_stop"] in ("contact", "cap", "wall") or first["rollout_stop"].startswith("synthesis failed")
    if not first["rollout_stop"].startswith("synthesis failed"):  # anchor + imagined (+ probe) strips kept
        assert first["frames"][0] == "recovery0_imagined.png"
        assert all((tmp_path / "frames" / f).stat().st_size > 1000 for f in first["frames"])
    assert first["physical_steps"] > 0 and rec["recovery_steps"] == sum(r["physical_steps"] for r in rec["recoveries"])
    assert rec["steps"] == spec.cap + rec["recovery_steps"]  # the cap counts policy steps only
    assert first["result"]["arm_ok"] in (True, False) and "interventions" in first["result"]
    assert len(core.trace) <= first["anchor_index"] + 1 + (rec["steps"] // pol.metadata.executed_steps)


def test_oracle_trigger_recovers_at_the_first_query_after_the_switch():
    """``core+oracle`` (detection ablation): a bank under which the policy's latents are in
    distribution never fires by itself, yet the first query under l' starts a recovery."""
    from corevla.bench.episode import run_episode
    from corevla.core import CoReController
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import make_spec
    from corevla.policy.minivla.weights import load_untrained_policy

    pol = load_untrained_policy(0)
    bank = gaussian_bank(pol, 0.0, 100.0, seed=1)  # wide: everything is inside
    env = LangSwitchEnv(camera_size=128)
    m_a = dict(pick=132, push=60, pull=55, place=144, stack=310)
    for oracle in (False, True):
        core = CoReController(pol, bank, oracle=oracle)
        for seed in range(10):
            spec = dataclasses.replace(make_spec(seed, "pick-push", "shallow", m_a), cap=80)
            rec = run_episode(env, core, spec, method="core+oracle" if oracle else "core")
            if rec["valid"]:
                break
        assert rec["valid"] and rec["false_triggers"] == 0
        if not oracle:
            assert rec["n_recoveries"] == 0
            continue
        first = rec["recoveries"][0]
        assert first["trigger_reason"] == "oracle" and first["trigger_query"] == core.switch_query
        assert first["trigger_step"] == rec["first_trigger_step"] > spec.switch_tick
        assert first["trigger_score"] < first["trigger_threshold"]  # the detector itself would not have fired
    env.close()


def test_the_loop_reads_the_robot_only_through_its_embodiment():
    """``CoReController(embodiment=...)``: every observation, scene state and synthesizer of
    the loop comes from the factory's Embodiment; one lacking the protocol's members is refused."""
    from corevla.core import CoReController
    from corevla.embodiment import Embodiment, Realigner, missing_members
    from corevla.envs.langswitch.embodiment import LangSwitchEmbodiment
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import make_spec
    from corevla.policy.minivla.weights import load_untrained_policy

    class Counting(LangSwitchEmbodiment):
        def __init__(self, env):
            super().__init__(env)
            self.calls = dict(observe=0, scene_state=0, make_synthesizer=0)

        def observe(self):
            self.calls["observe"] += 1
            return super().observe()

        def scene_state(self):
            self.calls["scene_state"] += 1
            return super().scene_state()

        def make_synthesizer(self, obs):
            self.calls["make_synthesizer"] += 1
            return super().make_synthesizer(obs)

    pol = load_untrained_policy(0)
    bank = gaussian_bank(pol, 0.0, 1.0, seed=0)
    env = LangSwitchEnv(camera_size=128)
    try:
        made = []
        core = CoReController(pol, bank, embodiment=lambda e: made.append(Counting(e)) or made[-1])
        spec = make_spec(0, "pick-push", "shallow", dict(pick=132, push=60, pull=55, place=144, stack=310))
        env.reset(spec.seed, spec.old)
        core.start(env, spec.old, spec.seed)
        n = pol.metadata.executed_steps
        for _ in range(2 * n):
            core.act()
        emb = made[0]
        assert len(made) == 1 and isinstance(emb, Embodiment) and isinstance(emb.prims, Realigner)
        assert missing_members(emb) == [] and core.emb is emb
        assert emb.calls == dict(observe=2, scene_state=3, make_synthesizer=1)  # 2 queries; start's initial scene
        assert len(core.trace) == 2

        class Half:  # no synthesis, no primitives
            def observe(self):
                return env.observe(with_frames=True)

        bad = CoReController(pol, bank, embodiment=lambda e: Half())
        with pytest.raises(TypeError, match=r"returned a Half, which lacks .*make_synthesizer.*prims.*Embodiment"):
            bad.start(env, spec.old, spec.seed)
    finally:
        env.close()
