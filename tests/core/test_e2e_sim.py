"""End to end on the real simulator with the bundled policy and its bank (issue 7), or,
until they ship, the committed stand-in checkpoint and its bank (``demo_policy``).

The demo episode (``corevla.bench.demo``): the bare frozen policy fails after the
instruction switch; wrapped by CoRe, the same policy with the same seeds recovers.
"""

import pytest

from corevla.bench.demo import demo_policy

pytestmark = [pytest.mark.sim]


def test_bare_fails_and_core_recovers_on_the_demo_episode():
    from corevla.bench.controllers import PolicyController
    from corevla.bench.demo import DEMO_PAIR, DEMO_SEED, DEMO_TIMING
    from corevla.bench.episode import run_episode
    from corevla.core import CoReController
    from corevla.detect import load_bank
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.registry import load_policy

    policy, key, bank, _ = demo_policy()
    assert bank is not None, "neither the bundled weights and bank nor the stand-in checkpoint with its bank.npz"
    pol = load_policy(policy)
    spec = make_spec(DEMO_SEED, DEMO_PAIR, DEMO_TIMING, load_min_completion(key))
    env = LangSwitchEnv(camera_size=128)
    try:
        bare = run_episode(env, PolicyController(pol), spec)
        core = run_episode(env, CoReController(pol, load_bank(bank)), spec, method="core")
    finally:
        env.close()
    assert bare["valid"] and core["valid"]
    assert not bare["success"], "the bare policy should fail this switch episode"
    assert core["success"], f"CoRe should recover: {core.get('recoveries')}"
    assert core["n_recoveries"] >= 1 and core["false_triggers"] == 0
    first = core["recoveries"][0]
    assert first["trigger_step"] > spec.switch_tick and first["anchor_step"] <= first["trigger_step"]
    assert first["planning_s"] > 0 and first["physical_steps"] > 0
    # the score trace runs from the switch to the trigger, which ends a run of >= n_consec (3) queries
    assert first["trigger_reason"] in ("consec", "plateau") and len(first["score_trace"]) >= 3
    assert first["score_trace"][-1] == round(first["trigger_score"], 3) > first["trigger_threshold"] * 0.9


WALL_CLOCK_KEYS = {"wall_s", "planning_s", "imagined_chunk_s", "check"}  # timings, and the checksum over them


def _without_wall_clock(x):
    if isinstance(x, dict):
        return {k: _without_wall_clock(v) for k, v in x.items() if k not in WALL_CLOCK_KEYS}
    if isinstance(x, list):
        return [_without_wall_clock(v) for v in x]
    return x


def test_core_through_a_policy_server_repeats_the_in_process_episode(tmp_path):
    """``corevla eval --method core --policy-server``: CoRe queries the frozen policy over
    openpi's protocol (a ``corevla serve`` process) and the episode is the in-process one,
    step for step: detection, the onset anchor's divergence passes, the imagined rollout,
    a probe and a restoration (push->push deep, seed 2015, in the committed CoRe table)."""
    from corevla.bench.manifest import Cell, build_manifest
    from corevla.bench.runner import make_method_controller, make_pool, run_manifest
    from corevla.core import CoReController
    from corevla.envs.langswitch.pairs import load_min_completion
    from corevla.policy.remote import RemotePolicy
    from corevla.policy.serve import start_server_process

    policy, key, bank, _ = demo_policy()
    man = build_manifest(policy, ["core"], [Cell("push-push", "deep")], 1, m_a=load_min_completion(key),
                         seed_start=2015, seed_stop=2016, validity="static", bank=bank)
    assert [e.seed for e in man.episodes] == [2015]
    proc, port = start_server_process(["--policy", policy, "--threads", "1", "--port", "0"])
    records = {}
    try:
        ctl = make_method_controller(policy, "core", f"ws://127.0.0.1:{port}", str(bank))
        assert isinstance(ctl, CoReController) and isinstance(ctl.policy, RemotePolicy)  # the worker's controller
        ctl.policy.close()
        for name, server in (("in_process", None), ("served", f"ws://127.0.0.1:{port}")):
            pool = make_pool("local", 1, policy_server=server)
            try:
                (records[name],) = run_manifest(man, tmp_path / name, pool, progress=False, bank=bank).records
            finally:
                pool.close()
    finally:
        proc.kill()
        proc.wait()
    here, served = (_without_wall_clock(records[k]) for k in ("in_process", "served"))
    assert here["n_recoveries"] >= 1 and here["recoveries"][0]["anchor_kind"] == "onset"
    assert here["recoveries"][0]["probes"], "the episode should probe a subset"
    assert served == here
