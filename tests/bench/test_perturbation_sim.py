"""Perturbed LangSwitch episodes (corevla.bench.perturbation) on the real simulator: the
clean reference, the validity rules, and CoRe's unchanged-instruction recovery with the
stand-in policy."""

import dataclasses
import json

import numpy as np
import pytest

from corevla.bench.perturbation import clean_rollout, run_perturbed_episode, table_markdown
from corevla.config import CoReConfig
from corevla.envs.langswitch import perturb as P
from corevla.envs.langswitch.pairs import draw_instructions

pytestmark = [pytest.mark.sim]


@pytest.fixture(scope="module")
def env():
    from corevla.envs.langswitch.env import LangSwitchEnv

    e = LangSwitchEnv(camera_size=128)
    yield e
    e.close()


def test_the_clean_reference_is_the_configuration_before_every_step(env):
    from corevla.bench.controllers import ExpertController

    q, objects, rec = clean_rollout(env, ExpertController(), 4, "pick")
    assert rec["success"] and q.shape == (rec["steps"], 7) and set(objects) == set(env.layout.colors)
    assert all(v.shape == (rec["steps"], 7) for v in objects.values())
    env.reset(4, draw_instructions(4, "pick")[0])
    assert np.allclose(q[0, :6], env.qpos()[:6])  # before step 0: the reset configuration
    # the target first moves when the expert grasps it, then rises and is released later
    assert 0 < rec["first_move"] <= rec["lift"] < rec["release"] <= rec["steps"]


def test_a_perturbation_that_never_fires_makes_the_episode_invalid(env):
    from corevla.bench.controllers import ExpertController

    ins = draw_instructions(4, "pick")[0]
    late = P.PerturbSpec(4, "pick", "drop", "deep", ins, tick=10_000)
    rec = run_perturbed_episode(env, ExpertController(), late)
    assert not rec["valid"] and rec["invalid_reason"] == "perturbation never fired: the task finished first"
    early = P.PerturbSpec(4, "pick", "displace", "shallow", ins, tick=8)
    rec = run_perturbed_episode(env, ExpertController(), early)
    assert rec["valid"] and rec["perturb_step"] == 8 and rec["perturb"]["object"] == ins.color


def _records(task: str, timing: str, seed: int, methods: list[str]) -> list[dict]:
    """The records of one seed for ``methods``, with the stand-in and its bank."""
    from corevla.bench.demo import demo_policy
    from corevla.bench.perturbation import run_seed
    from corevla.bench.runner import EpisodeWorker

    policy, key, bank, _ = demo_policy()
    worker = EpisodeWorker()
    try:
        return run_seed(worker, dict(policy=policy, methods=methods, task=task, timing=timing,
                                     seed=seed, phases=P.load_phases(key), bank=str(bank)))["records"]
    finally:
        worker.close()


def _bare_and_core(task: str, timing: str, seed: int) -> tuple[dict, dict]:
    """The bare and the CoRe record of one seed."""
    bare, core = _records(task, timing, seed, ["bare", "core"])
    return bare, core


def test_core_restores_a_displaced_cube_where_the_bare_policy_fails():
    """pick+displace, mid timing, seed 0: the stand-in goes on to where the cube was and
    fails; CoRe's detector fires, Eq. 4's second case anchors before the displacement
    (the clean rollout's objects disagree from then on), the cube is put back and the
    same frozen policy completes the task."""
    bare, core = _bare_and_core("pick+displace", "mid", 0)
    assert bare["valid"] and core["valid"] and bare["perturb_step"] == core["perturb_step"] == 26
    assert not bare["success"], "the bare policy should fail after the displacement"
    assert core["success"], f"CoRe should recover: {core.get('recoveries')}"
    rec = core["recoveries"][0]
    target = core["perturb"]["object"]
    assert rec["trigger_step"] > core["perturb_step"] > rec["anchor_step"]
    assert rec["anchor_kind"] == "onset" and rec["trigger_reason"] in ("consec", "plateau")
    assert rec["restore"] == [target] and target in rec["result"]["restored"]
    assert core["false_triggers"] == 0 and core["clean_success"]


def test_a_collision_drives_the_arm_through_the_twist_then_the_policy_resumes(env):
    """The knock replaces the controller for COLLISION_STEPS control steps, which are not
    policy steps; the expert (an oracle that re-plans when interrupted) still finishes."""
    from corevla.bench.controllers import ExpertController

    ins = draw_instructions(4, "pick")[0]
    spec = P.PerturbSpec(4, "pick", "collision", "shallow", ins, tick=20)
    seen = []
    rec = run_perturbed_episode(env, ExpertController(), spec, on_step=lambda e, s: seen.append(e.tcp_pose().p.copy()))
    knock = rec["perturb"]
    assert rec["valid"] and rec["perturb_step"] == 20 and rec["family"] == "arm-collision"
    assert np.allclose(seen[19], knock["tcp_from"], atol=1e-3)  # after 20 policy steps
    # the arm followed the twist: FK's knocked TCP within 1.5 cm once the 5 steps are done
    assert np.linalg.norm(np.subtract(knock["tcp_after"], knock["tcp_to"])) < 0.015
    assert np.linalg.norm(np.subtract(knock["tcp_after"], knock["tcp_from"])) > 0.03
    assert rec["success"], "the expert re-plans from the knocked state"
    short = run_perturbed_episode(env, ExpertController(), dataclasses.replace(spec, cap=30))
    assert short["steps"] == 30 + P.COLLISION_STEPS and not short["success"]  # the cap counts policy steps


def test_core_recovers_from_an_arm_collision_where_the_bare_policy_fails():
    """pick+collision, mid timing, seed 0: the knock lifts the held cube's arm 13 cm off
    its path and the stand-in never finishes; CoRe's detector fires, the anchor falls
    before the grasp, the cube is put back where the anchor had it, and the same frozen
    policy picks it."""
    bare, core = _bare_and_core("pick+collision", "mid", 0)
    assert bare["valid"] and core["valid"] and bare["perturb"]["twist"] == core["perturb"]["twist"]
    assert not bare["success"] and core["success"], core.get("recoveries")
    rec = core["recoveries"][0]
    assert rec["anchor_step"] < core["perturb_step"] < rec["trigger_step"]
    target = core["perturb"]["held"][0]
    assert target in rec["result"]["restored"] and core["false_triggers"] == 0


def test_the_joint_space_anchor_sees_a_knock_under_the_tcp_delta():
    """push+collision, shallow timing, seed 0: the knock moves the TCP 3.5 cm, less than the
    TCP form's delta (8 cm). Eq. 4 in joint space (the default) anchors before the knock and
    the policy finishes after one recovery; in TCP space (``+tcp``) the anchor falls after
    it, so each recovery hands the policy back the knocked state, and the same recovery
    repeats. Since session 54 the TCP form's fallback anchor is the in-distribution frame
    just after the knock, and whether its third or fourth try ends in success depends on
    what ran before in the process (alone: 4 recoveries, a loss; after this file's other
    tests: 3, a success; docs/results.md, session 54), so the outcome is not asserted."""
    joint, tcp = _records("push+collision", "shallow", 0, ["core", "core+tcp"])
    knock = np.linalg.norm(np.subtract(joint["perturb"]["tcp_after"], joint["perturb"]["tcp_from"]))
    assert 0.01 < knock < CoReConfig().anchor_delta_tcp
    first = joint["recoveries"][0]
    assert first["anchor_step"] < joint["perturb_step"] < first["trigger_step"]
    assert joint["success"], joint["recoveries"]
    assert all(r["anchor_step"] > tcp["perturb_step"] for r in tcp["recoveries"])
    assert len(joint["recoveries"]) == 1 and len(tcp["recoveries"]) >= 2


def test_the_table_pairs_seeds_that_every_method_ran_validly(tmp_path):
    from corevla.bench.perturbation import (episode_id, moved_by_perturbation, plot_restored, plot_timing,
                                            store_contents, write_outputs)

    def r(m, seed, ok, valid=True):
        return dict(method=m, task="pick+drop", timing="mid", seed=seed, success=ok, valid=valid, perturb_step=20,
                    recoveries=[] if m == "bare" else [dict(anchor_step=10, trigger_step=40, planning_s=0.5)],
                    post_handoff_steps=None if m == "bare" else 20 + 20 * seed,
                    n_restored=0 if m == "bare" else 1)

    recs = [r("bare", 0, False), r("core", 0, True), r("bare", 1, True), r("core", 1, False, valid=False),
            r("bare", 2, False), r("core", 2, True)]
    md = table_markdown(recs, ["bare", "core"], ["pick+drop"], ["mid"])
    assert "| pick+drop | bare | 0 (2) | 0.0 |" in md and "| pick+drop | core | 100 (2) | 100.0 |" in md
    # summary: seed 1 is left out for both; two core recoveries, both anchored before the drop
    assert "| core | 100.0 | 100.0 | 2 | 1.00 | 2 of 2 | 1.00 | 0 | 0.50 | 40.0 |" in md  # seeds 0 and 2: 20 and 60 steps
    png = plot_timing(recs, ["bare", "core"], ["pick+drop"], ["mid"], tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 1000 and png.endswith("t.png")
    plot_restored(recs, ["bare", "core"], ["pick+drop"], ["mid"], tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 1000
    assert moved_by_perturbation(dict(perturbation="rearrange", perturb=dict(n_moved=3))) == 3
    assert moved_by_perturbation(dict(perturbation="displace", perturb={})) == 1
    assert moved_by_perturbation(dict(perturbation="collision", perturb={})) is None
    page = write_outputs(tmp_path, recs, ["bare", "core"], ["pick+drop"], ["mid"])
    text = page.read_text()
    assert "<td>pick+drop</td><td>core</td><td>100 (2)</td>" in text and 'src="restored.png"' in text
    for f in ("table.md", "success.md", "success.csv", "recoveries.md", "recoveries.csv", "success_by_timing.png",
              "restored.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    assert (tmp_path / "success.csv").read_text().splitlines()[2] == "pick+drop,core,100 (2),100.0"
    assert store_contents(list(reversed(recs))) == (["bare", "core"], ["pick+drop"], ["mid"])
    mixed = [dict(method=m, task="pick+drop", timing="mid") for m in
             ("core+tcp", "episode-reset", "bare-k8", "core", "core-no-subset+tcp", "bare", "core-no-subset")]
    assert store_contents(mixed)[0] == ["bare", "bare-k8", "core", "core+tcp", "core-no-subset",
                                        "core-no-subset+tcp", "episode-reset"]  # the paper's order, not the store's
    # `corevla perturb report` writes the same from a store, running nothing
    from corevla.bench.store import seal
    from corevla.cli import main

    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(SystemExit, match="no .*results.jsonl: --out must be the folder of a `corevla perturb run`"):
        main(["perturb", "report", "--out", str(run)])
    sealed = [seal(dict(r, episode_id=episode_id("p", r["method"], r["task"], r["timing"], r["seed"]))) for r in recs]
    (run / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in sealed))
    with pytest.raises(SystemExit, match="methods must start with bare"):
        main(["perturb", "report", "--out", str(run), "--method", "core"])
    assert main(["perturb", "report", "--out", str(run)]) == 0
    assert (run / "index.html").read_text() == text and (run / "table.md").read_text() == md


@pytest.mark.parametrize("args, message", [
    (["--tasks", "push+displace"], "displace does not apply to 'push'"),
    (["--tasks", "pick+drop", "--method", "core"], "methods must start with bare"),
])
def test_the_command_refuses_what_it_cannot_run(tmp_path, args, message):
    from corevla.bench.demo import demo_policy
    from corevla.cli import main

    policy = demo_policy()[0]
    with pytest.raises(SystemExit, match=message):
        main(["perturb", "run", "--policy", str(policy), "--out", str(tmp_path / "o"), *args])
    assert not (tmp_path / "o" / "results.jsonl").exists()


def test_a_clean_reference_of_the_wrong_shape_is_refused():
    from corevla.bench.demo import demo_policy
    from corevla.core import CoReController
    from corevla.detect import load_bank
    from corevla.policy.registry import load_policy

    policy, _, bank, _ = demo_policy()
    ctl = CoReController(load_policy(policy), load_bank(bank))
    with pytest.raises(ValueError, match=r"\[T >= 1, 7\]"):
        ctl.set_clean_reference(np.zeros((10, 6)))
    with pytest.raises(ValueError, match="must be \\[T=10, 7\\]"):
        ctl.set_clean_reference(np.zeros((10, 7)), {"red": np.zeros((9, 7))})
    with pytest.raises(ValueError, match="finite"):
        ctl.set_clean_reference(np.full((10, 7), np.nan))

    with pytest.raises(ValueError, match="anchor_space must be 'tcp' or 'joint'"):
        CoReController(load_policy(policy), load_bank(bank), config=dataclasses.replace(CoReConfig(), anchor_space="x"))


def test_phases_are_measured_from_clean_successes_and_merged(tmp_path, monkeypatch):
    from corevla.bench.perturbation import measure_phases
    from corevla.envs.langswitch.pairs import load_min_completion

    table = tmp_path / "perturb_phases.json"
    table.write_text('{"expert": {"phases": {"stack": {"carry": 7}}}}')
    monkeypatch.setattr(P, "PHASES_FILE", table)
    entry = measure_phases("expert", 1, 4, ["pick"])
    pick = entry["phases"]["pick"]
    assert entry["success_rate"] == {"pick": 1.0} and entry["phases"]["stack"] == {"carry": 7}  # kept
    assert 0 < pick["pre_contact"] < 600 and 0 < pick["carry"] < 600
    loaded = P.load_phases("expert")["pick"]
    assert {k: v for k, v in loaded.items() if k != "completion"} == pick
    assert loaded["completion"] == load_min_completion("expert")["pick"]  # M_A, for the collisions


def test_a_method_added_later_runs_only_its_own_episodes(tmp_path):
    """``corevla perturb run`` resumes: a second call with one more method keeps every
    stored record and adds that method's episode on the seed already scanned."""
    from corevla.bench.demo import demo_policy
    from corevla.bench.perturbation import run_perturbation
    from corevla.bench.store import ResultStore

    _, policy, bank, _ = demo_policy()  # the key the phase table knows it by (as `corevla perturb run --policy`)
    kw = dict(tasks=["pick+displace"], timings=["mid"], episodes=1, out=tmp_path, bank=bank)
    first = run_perturbation(policy, ["bare"], **kw)
    assert [r["method"] for r in first] == ["bare"] and first[0]["valid"] and first[0]["seed"] == 0
    lines = (tmp_path / "results.jsonl").read_bytes()
    both = run_perturbation(policy, ["bare", "core"], **kw)
    assert sorted(r["method"] for r in both) == ["bare", "core"]
    assert (tmp_path / "results.jsonl").read_bytes().startswith(lines)  # the bare record was not rerun
    assert len(ResultStore(tmp_path / "results.jsonl").records()) == 2
    assert "| pick+displace | core | 100 (1) |" in (tmp_path / "table.md").read_text()
    assert (tmp_path / "success_by_timing.png").is_file()


@pytest.mark.slow
def test_the_perturbation_demo_shows_bare_failing_and_core_recovering(tmp_path):
    """``corevla perturb demo`` (about 45 s): the video, the imagined frames, the page, and
    the records of the demo episode, where the policy queried as CoRe queries it fails."""
    import json

    from corevla.bench.demo import run_perturb_demo

    page = run_perturb_demo(tmp_path)
    bare, core = (json.loads((tmp_path / f).read_text()) for f in ("bare.json", "core.json"))
    assert not bare["success"] and core["success"] and bare["perturb_step"] == core["perturb_step"]
    assert (tmp_path / "side_by_side.mp4").stat().st_size > 10_000 and list(tmp_path.glob("recovery0_imagined.png"))
    assert "object-displace perturbation fires at policy step 26" in page.read_text()
