"""Runners on the real simulator: Ray and local workers give the same results."""

import pytest

pytestmark = pytest.mark.sim

from corevla.bench.manifest import Cell, build_manifest  # noqa: E402
from corevla.bench.runner import make_pool, run_manifest  # noqa: E402

FIELDS = ("valid", "invalid_reason", "success", "steps", "episode_hash")


def _run(man, out, backend, workers):
    pool = make_pool(backend, workers)
    try:
        s = run_manifest(man, out, pool, progress=False)
    finally:
        pool.close()
    return {r["episode_id"]: tuple(r[f] for f in FIELDS) for r in s.records}, s


def test_ray_and_local_workers_give_the_same_results(tmp_path):
    pytest.importorskip("ray", reason="needs ray (pip install ray==2.60.0)")
    man = build_manifest("expert", ["bare"], [Cell("pick", None)], 2, m_a=None, validity="static", camera_size=64)
    local, s1 = _run(man, tmp_path / "local", "local", 1)
    ray, s2 = _run(man, tmp_path / "ray", "ray", 1)
    assert local == ray and len(local) == 2 and s1.ran == s2.ran == 2
    # a rerun of a finished store runs nothing
    again, s3 = _run(man, tmp_path / "local", "local", 1)
    assert again == local and s3.ran == 0 and s3.resumed == 2


def test_a_method_without_a_controller_is_reported_not_stored(tmp_path):
    from corevla.bench.runner import RunError

    man = build_manifest("expert", ["no-such-method"], [Cell("pick", None)], 1, m_a=None, validity="static", camera_size=64)
    pool = make_pool("local", 1)
    try:
        s = run_manifest(man, tmp_path, pool, progress=False)
    finally:
        pool.close()
    assert s.records == [] and len(s.errors) == 1 and "no-such-method" in s.errors[0]
    assert "ValueError" in (tmp_path / "errors.log").read_text()  # the controller factory refused it
    assert not (tmp_path / "episodes.jsonl").exists() or (tmp_path / "episodes.jsonl").read_text() == ""
    assert RunError  # the CLI turns these into a non-zero exit


def test_record_latents_writes_every_query_of_a_bare_policy_episode(tmp_path):
    import numpy as np

    man = build_manifest("minivla-untrained", ["bare"], [Cell("push", None)], 1, m_a=None, validity="static",
                         camera_size=128)
    pool = make_pool("local", 1)
    try:
        s = run_manifest(man, tmp_path, pool, progress=False, record_latents=2)
    finally:
        pool.close()
    (rec,) = s.records
    assert rec["samples"] == 2
    z = np.load(tmp_path / "latents" / rec["latents_file"])
    n_queries = -(-rec["steps"] // 8)  # one query per executed prefix of N = 8 actions
    assert z["latents"].shape == (n_queries, 2, 128) and np.isfinite(z["latents"]).all()
    assert list(z["tasks"]) == ["push"] * n_queries and int(z["switch_query"]) == -1
    assert str(z["episode_id"]) == rec["episode_id"]
    # the two samples of a query differ (independent flow noise), the queries differ too
    assert not np.allclose(z["latents"][:, 0], z["latents"][:, 1])


def test_only_method_runs_a_subset_of_a_shared_manifest(tmp_path):
    from corevla.bench.manifest import ManifestError

    man = build_manifest("expert", ["bare", "no-such-method"], [Cell("pick", None)], 1, m_a=None, validity="static",
                         camera_size=64)
    pool = make_pool("local", 1)
    try:
        s = run_manifest(man, tmp_path, pool, progress=False, only_methods=["bare"])
        assert s.ran == 1 and [r["method"] for r in s.records] == ["bare"] and not s.errors
        with pytest.raises(ManifestError, match="not in the manifest's methods"):
            run_manifest(man, tmp_path, pool, progress=False, only_methods=["core"])
    finally:
        pool.close()


def test_calibrate_in_parallel_reports_too_few_successes(tmp_path):
    """The calibration pool runs real rollouts in worker processes; a policy with fewer
    successes than a fit/calibration split needs (random weights: none, or a lucky one)
    gets a clear error, not a bank."""
    from corevla.bench.calibrate import calibrate

    with pytest.raises((RuntimeError, ValueError), match="succeeded in no calibration rollout|Collect more successes"):
        calibrate("minivla-untrained", tmp_path / "bank.npz", episodes_per_task=1, skills=["pull"],
                  seed_range=(0, 2), workers=2)
    assert not (tmp_path / "bank.npz").exists()


def test_calibrate_caps_the_rollouts_of_a_task(tmp_path):
    """--max-tries-per-task stops a task the policy never succeeds at after N seeds (the
    default would roll out all of seeds 0-500), and a bad cap fails before any rollout."""
    from corevla.bench.calibrate import calibrate

    with pytest.raises(RuntimeError, match=r"\(2 tried\)"):
        calibrate("minivla-untrained", tmp_path / "bank.npz", episodes_per_task=5, skills=["pull"],
                  max_tries_per_task=2)
    with pytest.raises(ValueError, match="max_tries_per_task"):
        calibrate("minivla-untrained", tmp_path / "bank.npz", max_tries_per_task=0)
    assert not (tmp_path / "bank.npz").exists()


@pytest.mark.filterwarnings("ignore:task 'push'.*rank-deficient:UserWarning")  # 10 episodes, not the paper's 50
def test_calibrate_through_a_policy_server_gives_the_in_process_bank(tmp_path, capsys):
    """``corevla calibrate --policy ws://HOST:PORT``: each rollout worker queries a
    ``corevla serve`` process, and the bank (every array and the metadata: policy
    identity, latent width, action std) is the one calibrated in process. The in-process
    bank is made in two runs: the first, too small to fit, keeps its rollouts, and the
    second reads them back instead of rolling those seeds out again."""
    import numpy as np

    from corevla.bench.calibrate import calibrate
    from corevla.bench.demo import demo_policy
    from corevla.policy.serve import start_server_process

    policy, _, bank, _ = demo_policy()
    assert bank is not None, "the stand-in checkpoint is committed"
    proc, port = start_server_process(["--policy", policy, "--threads", "1", "--port", "0"])
    try:
        kw = dict(episodes_per_task=10, skills=["push"], workers=1)  # 7 fit and 3 calibration episodes (>= 20 queries)
        with pytest.raises(ValueError, match=r"need >= 2 of each.*rollouts are kept in .*in_process.npz.rollouts"):
            calibrate(policy, tmp_path / "in_process.npz", **{**kw, "episodes_per_task": 3})
        kept = sorted(p.name for p in (tmp_path / "in_process.npz.rollouts").glob("push_*.npz"))
        assert len(kept) >= 3 and not (tmp_path / "in_process.npz").exists()
        capsys.readouterr()
        here = calibrate(policy, tmp_path / "in_process.npz", **kw)
        assert f"{len(kept)} rollouts read back from" in capsys.readouterr().out
        assert not (tmp_path / "in_process.npz.rollouts").exists()  # removed once the bank is written
        served = calibrate(f"ws://127.0.0.1:{port}", tmp_path / "served.npz", **kw)
    finally:
        proc.kill()
        proc.wait()
    a, b = np.load(here), np.load(served)
    assert sorted(a.files) == sorted(b.files) and "t0__cov" in a.files
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_bank_for_another_policy_stops_the_run_with_the_mismatch_named(tmp_path):
    """Every episode's controller refuses the bank; the run's error names the first cause
    (not only errors.log), and nothing enters the store."""
    from corevla.bench.evaluate import EvalCell, evaluate
    from corevla.bench.runner import RunError
    from corevla.policy.minivla.weights import STAND_IN

    with pytest.raises(RunError, match=r"The first: .*BankMismatchError: calibration bank does not match: "
                                       r"policy 'minivla@untrained' != bank policy 'minivla@"):
        evaluate("minivla-untrained", [EvalCell("pick", None)], 1, 0, tmp_path / "out", method="core",
                 validity="static", bank=STAND_IN / "bank.npz", progress=False, camera_size=64)
    store = tmp_path / "out" / "episodes.jsonl"
    assert not store.exists() or not store.read_text().strip()
    assert "BankMismatchError" in (tmp_path / "out" / "errors.log").read_text()
