"""Tests of the suffix OOD detector (corevla.detect) on synthetic Gaussian latents.

Every draw comes from an explicit numpy Generator. Each task k has latents
h ~ N(m_k, A_k A_k^T) (correlated dimensions), episodes of 20-40 queries.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from corevla.config import CoReConfig
from corevla.detect import (
    BankMismatchError,
    Detector,
    LabelledEpisode,
    TriggerRule,
    auroc,
    compare_thresholds,
    fit_bank,
    load_bank,
    plot_scores,
    plot_tradeoff,
    replace_tasks,
    run_episode,
    sweep_quantiles,
    with_quantile,
)
from corevla.detect.bank import Bank, split_count

D = 24
K = 8
POLICY = "synthetic@0"


def task_params(rng, d=D):
    mean = rng.normal(size=d)
    a = rng.normal(size=(d, d)) / math.sqrt(d) + 0.5 * np.eye(d)
    return mean, a


def episode(rng, params, t, growth=0.0):
    """T queries of h = mean + (1 + growth * t) A eps."""
    mean, a = params
    noise = rng.standard_normal((t, len(mean))) @ a.T
    return mean + noise * (1.0 + growth * np.arange(t))[:, None]


def make_data(rng, tasks=("push", "pull"), n=50, lengths=(20, 40), growth=0.0):
    params = {k: task_params(rng) for k in tasks}
    eps = {k: [episode(rng, params[k], int(rng.integers(*lengths)), growth) for _ in range(n)]
           for k in tasks}
    return params, eps


@pytest.fixture(scope="module")
def world():
    rng = np.random.default_rng(12345)
    params, eps = make_data(rng)
    seeds = {k: [int(s) for s in rng.permutation(500)[:50]] for k in eps}
    bank = fit_bank(eps, POLICY, D, K, seeds_by_task=seeds, progress=False)
    return params, eps, seeds, bank


def brute_force_stats(h_fit, ridge):
    mu = h_fit.mean(0)
    sigma = h_fit.std(0, ddof=1)
    z = (h_fit - mu) / sigma
    zbar = z.mean(0)
    cov = np.cov(z, rowvar=False) + ridge * np.eye(h_fit.shape[1])
    return mu, sigma, zbar, cov


def brute_force_score(h, mu, sigma, zbar, cov):
    d = (h - mu) / sigma - zbar
    return float(np.sqrt(d @ np.linalg.inv(cov) @ d))


# ---- Eq. 2 and the bank -------------------------------------------------------------------
def test_score_equals_brute_force_on_the_fit_split(world):
    params, eps, seeds, bank = world
    rng = np.random.default_rng(1)
    det = Detector(bank)
    for k in eps:
        order = np.argsort(seeds[k], kind="stable")
        n_fit = split_count(50, 0.7)
        assert n_fit == 35
        fit = np.concatenate([eps[k][i] for i in order[:n_fit]])
        cal = [eps[k][i] for i in order[n_fit:]]
        mu, sigma, zbar, cov = brute_force_stats(fit, 1e-2)
        tb = bank.tasks[k]
        np.testing.assert_allclose(tb.model.mu, mu, rtol=1e-12)
        np.testing.assert_allclose(tb.model.cov, cov, rtol=1e-10, atol=1e-12)
        assert tb.fit_seeds == tuple(sorted(seeds[k])[:35])
        for _ in range(20):
            h = episode(rng, params[k], 1)[0] + rng.normal(size=D)
            assert det.score(h, k) == pytest.approx(brute_force_score(h, mu, sigma, zbar, cov), rel=1e-9)
        # tau_k is the 0.95 quantile of the held-out calibration scores
        cal_scores = [brute_force_score(h, mu, sigma, zbar, cov) for e in cal for h in e]
        assert tb.tau == pytest.approx(float(np.quantile(cal_scores, 0.95)), rel=1e-9)
        assert len(tb.cal_scores) == sum(len(e) for e in cal)


def test_k_samples_are_mean_pooled(world):
    params, _, _, bank = world
    rng = np.random.default_rng(2)
    det = Detector(bank)
    raw = episode(rng, params["push"], K)  # K samples of one query
    assert det.score(raw, "push") == pytest.approx(det.score(raw.mean(0), "push"), rel=1e-12)


def test_split_is_by_seed_order_not_list_order(world):
    _, eps, seeds, bank = world
    perm = np.random.default_rng(3).permutation(50)
    eps2 = {k: [eps[k][i] for i in perm] for k in eps}
    seeds2 = {k: [seeds[k][i] for i in perm] for k in eps}
    bank2 = fit_bank(eps2, POLICY, D, K, seeds_by_task=seeds2, conformal=False, progress=False)
    for k in eps:
        assert bank2.tasks[k].tau == bank.tasks[k].tau
        np.testing.assert_array_equal(bank2.tasks[k].model.cov, bank.tasks[k].model.cov)
        assert bank2.tasks[k].cal_seeds == bank.tasks[k].cal_seeds


# ---- detection behaviour on sequences -----------------------------------------------------
@pytest.mark.parametrize("kind", ["quantile", "conformal"])
def test_in_distribution_false_trigger_rate_is_low(world, kind):
    params, _, _, bank = world
    rng = np.random.default_rng(4)
    det = Detector(bank, threshold=kind)
    n, fired, queries_above = 300, 0, 0
    for i in range(n):
        k = ("push", "pull")[i % 2]
        tr = run_episode(det, LabelledEpisode(episode(rng, params[k], 40), (k,) * 40))
        fired += bool(tr.events)
        queries_above += int((tr.scores > tr.thresholds).sum())
    # single queries do exceed tau (about 5% of them for the quantile), but 3-in-a-row
    # or the 5-query plateau almost never happen on in-distribution sequences
    if kind == "quantile":
        assert 0.02 < queries_above / (n * 40) < 0.09
    assert fired / n <= 0.06


def trailing_run(x):
    n = 0
    for v in x[::-1]:
        if not v:
            break
        n += 1
    return n


def test_mean_shift_triggers_after_n_consec_queries(world):
    params, _, _, bank = world
    rng = np.random.default_rng(5)
    det = Detector(bank)
    sigma = bank.tasks["push"].model.sigma
    clean = 0
    for _ in range(40):
        h = episode(rng, params["push"], 45)
        h[20:] += 4.0 * sigma  # a large shift: every post-switch score is far above tau
        tr = run_episode(det, LabelledEpisode(h, ("push",) * 45, switch_query=20))
        assert np.all(tr.scores[20:] > tr.thresholds[20:])
        if any(e.query_index < 20 for e in tr.events):
            continue  # an (unlikely) pre-switch false trigger could sit in its refractory
        clean += 1
        # expected delay: n_consec - 1 = 2 queries, less any run already under way at the
        # switch (pre-switch queries above tau, or above 0.9 tau for the 5-query plateau)
        above = min(trailing_run(tr.scores[:20] > tr.thresholds[:20]), 2)
        plateau = min(trailing_run(tr.scores[:20] > 0.9 * tr.thresholds[:20]), 4)
        expect = min(20 + 2 - above, 20 + 4 - plateau)
        first = [e for e in tr.events if e.query_index >= 20][0]
        assert first.query_index == expect
        assert first.reason == ("consec" if expect == 22 - above else "plateau")
        # sustained OOD re-triggers right after the refractory period: + 16 + 3
        assert [e.query_index for e in tr.events] == [expect, expect + 16 + 3]
    assert clean >= 36


def shifted_episodes(rng, params, bank, n, shift):
    """n 40-query "pull" episodes; the odd ones switch at query 20, where their latents
    move by ``shift`` fitted standard deviations."""
    eps = []
    for i in range(n):
        h = episode(rng, params["pull"], 40)
        if i % 2:
            h[20:] += shift * bank.tasks["pull"].model.sigma
        eps.append(LabelledEpisode(h, ("pull",) * 40, 20 if i % 2 else None, f"e{i}"))
    return eps


def test_moderate_shift_is_detected_with_short_delay(world):
    params, _, _, bank = world
    eps = shifted_episodes(np.random.default_rng(6), params, bank, 60, shift=1.0)
    metrics, traces = compare_thresholds(bank, eps)
    q, c = metrics["quantile"], metrics["conformal"]
    assert q["trigger_rate_after_switch"] >= 0.9
    assert 2 <= q["delay_median"] <= 6
    assert q["auroc_score"] > 0.9 and q["auroc_score"] == c["auroc_score"]
    assert q["false_trigger_rate"] <= 0.1
    # the conformal band is stricter (episode-level alpha), so it is never earlier
    assert c["delay_median"] >= q["delay_median"]
    # metrics agree with the traces they summarise
    unsw = [tr for tr in traces["quantile"] if tr.switch_query is None]
    assert q["false_trigger_episodes"] == sum(bool(tr.events) for tr in unsw)


def test_quantile_sweep_trades_false_triggers_for_detections(world, tmp_path):
    """Raising tau_k's quantile never adds false triggers nor detections; q = 0.95 is the
    bank's own tau_k; q = 1 is each task's largest calibration score; bad q is an error."""
    params, _, _, bank = world
    assert with_quantile(bank, 0.95).tasks["pull"].tau == pytest.approx(bank.tasks["pull"].tau)
    top = with_quantile(bank, 1.0)
    assert top.tasks["push"].tau == pytest.approx(bank.tasks["push"].cal_scores.max())
    assert top.config["tau_quantile"] == 1.0 and bank.config["tau_quantile"] == 0.95
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        with_quantile(bank, 0.0)
    eps = shifted_episodes(np.random.default_rng(11), params, bank, 80, shift=0.6)
    rows = sweep_quantiles(bank, eps, [0.9, 0.95, 0.99, 1.0])
    assert [r["quantile"] for r in rows] == [0.9, 0.95, 0.99, 1.0]
    false = [r["false_trigger_episodes"] for r in rows]
    hits = [r["trigger_rate_after_switch"] for r in rows]
    assert false == sorted(false, reverse=True) and hits == sorted(hits, reverse=True)
    assert false[0] > false[-1]  # the sweep changes something on this data
    q95, _ = compare_thresholds(bank, eps, kinds=("quantile",))
    assert rows[1]["false_trigger_episodes"] == q95["quantile"]["false_trigger_episodes"]
    path = plot_tradeoff(rows, tmp_path / "tradeoff.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---- the trigger state machine on hand-made scores ----------------------------------------
def run_rule(scores, tasks=None, thr=1.0):
    rule = TriggerRule(n_consec=3, plateau_count=5, plateau_frac=0.9, refractory=16)
    tasks = tasks or ["a"] * len(scores)
    out = []
    for t, (s, k) in enumerate(zip(scores, tasks)):
        thr_t = thr[t] if isinstance(thr, list) else thr
        f = rule.step(s, thr_t, k)
        if f:
            out.append((t, f[0]))
    return out, rule


def test_rule_consec():
    assert run_rule([1.1, 1.2, 1.3])[0] == [(2, "consec")]
    assert run_rule([1.1, 1.2, 0.5, 1.1, 1.1])[0] == []
    assert run_rule([1.0, 1.0, 1.0, 1.0, 1.0])[0] == [(4, "plateau")]  # s == tau is not > tau
    assert run_rule([0.5, 2.0, 2.0, 2.0])[0] == [(3, "consec")]


def test_rule_plateau_backup():
    assert run_rule([0.95] * 5)[0] == [(4, "plateau")]
    assert run_rule([0.95] * 4 + [0.5] + [0.95] * 4)[0] == []
    assert run_rule([1.1, 1.1, 0.95, 1.1, 1.1])[0] == [(4, "plateau")]
    assert run_rule([0.9] * 8)[0] == []  # 0.9 tau itself is not above 0.9 tau


def test_rule_refractory_and_time_varying_threshold():
    fired, rule = run_rule([2.0] * 50)
    assert fired == [(2, "consec"), (21, "consec"), (40, "consec")]
    # queries in the refractory period do not count toward a run
    scores = [2.0] * 3 + [0.0] * 14 + [2.0] * 5
    assert run_rule(scores)[0] == [(2, "consec"), (21, "consec")]
    # a threshold that rises with t (the conformal band) is honoured per query
    assert run_rule([1.5] * 6, thr=[1.0, 1.0, 2.0, 1.0, 1.0, 1.0])[0] == [(5, "consec")]


def test_rule_task_change_restarts_runs_and_reset_clears_refractory():
    fired, _ = run_rule([1.1] * 6, tasks=["a", "a", "b", "b", "b", "b"])
    assert fired == [(4, "consec")]
    fired, rule = run_rule([2.0] * 3)
    assert rule.in_refractory
    rule.reset()
    assert not rule.in_refractory
    assert [rule.step(2.0, 1.0, "a") for _ in range(3)][-1][0] == "consec"


def test_a_forced_query_triggers_as_oracle_and_starts_the_refractory_period(world):
    params, _, _, bank = world
    inside = episode(np.random.default_rng(9), params["push"], 20)  # in distribution: no trigger of its own
    far = inside + 10 * bank.tasks["push"].model.sigma
    det = Detector(bank)
    assert [det.update(x, "push") for x in inside[:3]] == [None] * 3
    ev = det.update(inside[3], "push", force=True)
    assert ev.reason == "oracle" and ev.query_index == 3 and ev.score < ev.threshold and ev.run == (ev.score,)
    assert det.history[-1].event is ev and det.rule.in_refractory
    # far-OOD queries cannot fire during the 16 refractory queries that follow, as after any trigger
    events = [det.update(x, "push") for x in far[4:20]]
    assert events == [None] * 16
    # a query that fires on its own keeps its own reason when also forced
    det.reset()
    assert [det.update(x, "push", force=(i == 2)) for i, x in enumerate(far[:3])][-1].reason == "consec"
    # an unscored task (no bank) still takes the forced trigger, with NaN score and threshold
    det = Detector(bank, unbanked="skip")
    ev = det.update(far[0], "stack", force=True)
    assert ev.reason == "oracle" and np.isnan(ev.score) and det.unscored == 1 and det.rule.in_refractory


def test_detector_reset_and_history(world):
    params, _, _, bank = world
    det = Detector(bank)
    h = episode(np.random.default_rng(7), params["push"], 5) + 10 * bank.tasks["push"].model.sigma
    events = [det.update(x, "push") for x in h]
    assert [e.query_index for e in events if e] == [2]
    assert det.t == 5 and [r.refractory for r in det.history] == [False] * 3 + [True] * 2
    det.reset()
    assert det.t == 0 and det.history == [] and not det.rule.in_refractory


def test_a_task_without_a_bank_is_an_error_or_goes_unscored(world):
    params, _, _, bank = world
    far = episode(np.random.default_rng(8), params["push"], 6) + 10 * bank.tasks["push"].model.sigma
    with pytest.raises(KeyError, match="no calibration bank"):
        Detector(bank).update(far[0], "stack")
    with pytest.raises(ValueError, match="unbanked"):
        Detector(bank, unbanked="ignore")
    det = Detector(bank, unbanked="skip")
    # two far-OOD push queries, two unscored stack queries, then push again: the stack
    # queries break the push run, so the trigger needs 3 fresh push queries
    events = [det.update(x, t) for x, t in zip(far, ["push", "push", "stack", "stack", "push", "push"])]
    assert events == [None] * 6
    assert det.unscored == 2 and det.t == 6
    assert [math.isnan(r.score) for r in det.history] == [False, False, True, True, False, False]
    assert det.update(far[0], "push").query_index == 6
    det.reset()
    assert det.unscored == 0
    # an unscored query's latent is still checked: a broken policy output is refused
    with pytest.raises(ValueError, match="NaN or inf"):
        det.update(np.full(D, np.nan), "stack")
    with pytest.raises(ValueError, match="got 3 latent samples"):
        det.update(np.zeros((3, D)), "stack")
    assert det.t == 0 and det.unscored == 0

# ---- conformal band -----------------------------------------------------------------------
def test_the_band_smoothing_stays_centred_on_short_episodes():
    from corevla.detect.band import estimate_band

    curves = [np.arange(4.0) + c for c in (-1.0, 0.0, 1.0, 2.0)]  # t_max = 4 < the 5-query window
    band = estimate_band(curves)
    assert np.allclose(band.mean[1:3], [1.5, 2.5])  # a centred average of a ramp is the ramp


def test_conformal_band_tracks_time_varying_scores():
    rng = np.random.default_rng(8)
    params, eps = make_data(rng, n=50, lengths=(30, 50), growth=0.02)  # spread grows with t
    bank = fit_bank(eps, POLICY, D, K, progress=False)
    assert bank.conformal.available and bank.conformal.n_episodes == 30
    det_q, det_c = Detector(bank, threshold="quantile"), Detector(bank, threshold="conformal")
    band = [det_c.threshold("push", t) for t in range(50)]
    assert band[45] > band[5] * 1.15  # the band rises with the query index
    fired_q = fired_c = outside = 0
    n = 200
    for i in range(n):
        k = ("push", "pull")[i % 2]
        ep = LabelledEpisode(episode(rng, params[k], 50, growth=0.02), (k,) * 50)
        fired_q += bool(run_episode(det_q, ep).events)
        tr = run_episode(det_c, ep)
        fired_c += bool(tr.events)
        outside += bool(np.any(tr.scores > tr.thresholds))
    # whole-curve coverage at alpha = 0.05 (finite-sample: allow sampling slack)
    assert outside / n <= 0.12
    assert fired_c / n <= 0.05
    assert fired_q > 2 * fired_c  # the fixed quantile over-fires late in long episodes


def test_conformal_unavailable_with_few_calibration_episodes():
    rng = np.random.default_rng(9)
    _, eps = make_data(rng, tasks=("push",), n=20)
    bank = fit_bank(eps, POLICY, D, K, progress=False)
    assert not bank.conformal.available and "needs >= 19" in bank.conformal.reason
    with pytest.raises(ValueError, match="no conformal band"):
        Detector(bank, threshold="conformal")
    with pytest.raises(ValueError, match="threshold must be one of"):
        Detector(bank, threshold="sup")


# ---- file format and identity --------------------------------------------------------------
def test_save_load_roundtrip(world, tmp_path):
    params, _, _, bank = world
    path = bank.save(tmp_path / "bank.npz")
    with np.load(path, allow_pickle=False) as z:  # plain arrays only, no pickle
        assert all(z[f].dtype.kind in "fbui" for f in z.files)
    loaded = load_bank(path, policy_name=POLICY, latent_dim=D, samples=K, config=CoReConfig())
    assert loaded.metadata() == bank.metadata()
    assert loaded.config_digest == CoReConfig().digest()
    rng = np.random.default_rng(10)
    for kind in ("quantile", "conformal"):
        a, b = Detector(bank, threshold=kind), Detector(loaded, threshold=kind)
        for k in ("push", "pull"):
            h = episode(rng, params[k], 1)[0]
            assert a.score(h, k) == b.score(h, k)
            assert a.threshold(k, 17) == b.threshold(k, 17)


def test_replace_tasks_swaps_one_task_and_repools_the_band(world, tmp_path):
    from corevla.detect.band import conformal_constant

    params, _, seeds, bank = world
    rng = np.random.default_rng(77)
    more = {"pull": [episode(rng, params["pull"], int(rng.integers(20, 40))) for _ in range(80)]}
    other = fit_bank(more, POLICY, D, K, seeds_by_task={"pull": list(range(80))}, progress=False)
    merged = replace_tasks(bank, other)
    assert merged.tasks["push"] is bank.tasks["push"] and merged.tasks["pull"] is other.tasks["pull"]
    assert len(merged.tasks["pull"].cal_seeds) == 24 and merged.tasks["pull"].tau != bank.tasks["pull"].tau
    devs = np.concatenate([merged.tasks[k].band_deviations for k in ("push", "pull")])
    assert merged.conformal.available and merged.conformal.c == conformal_constant(devs, bank.conformal.alpha)
    assert merged.conformal.n_episodes == 15 + 24 and merged.extra["replaced_tasks"] == ["pull"]
    loaded = load_bank(merged.save(tmp_path / "merged.npz"), policy_name=POLICY)
    assert loaded.metadata() == merged.metadata()
    with pytest.raises(BankMismatchError, match="policy"):
        replace_tasks(bank, dataclasses.replace(other, policy_name="other@1"))
    # a bank re-thresholded at another quantile carries that config's digest: no silent merge
    with pytest.raises(BankMismatchError, match="config digest"):
        replace_tasks(bank, with_quantile(other, 0.99))
    assert with_quantile(other, 0.95).config_digest == bank.config_digest
    q99 = dataclasses.replace(CoReConfig(), tau_quantile=0.99).digest()
    assert with_quantile(other, 0.99).config_digest == q99


def test_identity_mismatch_is_a_clear_error(world, tmp_path):
    _, _, _, bank = world
    path = bank.save(tmp_path / "bank.npz")
    with pytest.raises(BankMismatchError, match="policy 'other@1'"):
        load_bank(path, policy_name="other@1")
    with pytest.raises(BankMismatchError, match="latent width 32"):
        load_bank(path, latent_dim=32)
    with pytest.raises(BankMismatchError, match="K=1"):
        load_bank(path, samples=1)
    other = dataclasses.replace(CoReConfig(), cov_ridge=0.1)
    with pytest.raises(BankMismatchError, match="cov_ridge"):
        Detector(bank, other)
    # trigger parameters are not bank-shaping: a different n_consec is accepted
    assert Detector(bank, dataclasses.replace(CoReConfig(), n_consec=2)).rule.n_consec == 2


def test_bad_bank_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable"):
        Bank.load(junk)
    nometa = tmp_path / "nometa.npz"
    np.savez(nometa, x=np.zeros(3))
    with pytest.raises(ValueError, match="no 'meta'"):
        Bank.load(nometa)
    with pytest.raises(FileNotFoundError):
        Bank.load(tmp_path / "missing.npz")


def test_damaged_bank_metadata_is_a_value_error(world, tmp_path):
    """A bank whose metadata lost a key, or whose tau or calibration scores were damaged,
    is refused with a ValueError that says so (not a bare KeyError, not a NaN tau that
    would never fire)."""
    _, _, _, bank = world
    with np.load(bank.save(tmp_path / "bank.npz")) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes())

    def write(name, m=None, **changed):
        path = tmp_path / name
        a = dict(arrays, **changed)
        if m is not None:
            a["meta"] = np.frombuffer(json.dumps(m).encode(), np.uint8)
        np.savez(path, **a)
        return path

    with pytest.raises(ValueError, match="lacks or garbles 'latent_dim'"):
        Bank.load(write("nodim.npz", {k: v for k, v in meta.items() if k != "latent_dim"}))
    bad_tau = json.loads(json.dumps(meta))
    bad_tau["tasks"][0]["tau"] = float("nan")
    with pytest.raises(ValueError, match="tau=nan"):
        Bank.load(write("nantau.npz", bad_tau))
    with pytest.raises(ValueError, match="calibration scores for episodes of"):
        Bank.load(write("short.npz", t0__cal_scores=arrays["t0__cal_scores"][:-1]))
    with pytest.raises(ValueError, match="not JSON"):
        Bank.load(write("garbled.npz", meta=np.frombuffer(b"\xff{", np.uint8)))
    assert Bank.load(write("same.npz", meta)).metadata() == bank.metadata()


# ---- degenerate inputs ---------------------------------------------------------------------
def test_constant_dimensions_are_excluded_with_a_warning():
    rng = np.random.default_rng(11)
    params, eps = make_data(rng, tasks=("push",), n=30)
    for e in eps["push"]:
        e[:, 0] = 0.0
        e[:, 5] = 3.5
    with pytest.warns(UserWarning, match="2 of 24 latent dimensions are constant"):
        bank = fit_bank(eps, POLICY, D, K, conformal=False, progress=False)
    tb = bank.tasks["push"]
    assert tb.model.active.sum() == D - 2 and not tb.model.active[[0, 5]].any()
    det = Detector(bank)
    fit = np.concatenate(eps["push"][:21])[:, tb.model.active]
    stats = brute_force_stats(fit, 1e-2)
    h = episode(rng, params["push"], 1)[0]
    h[0], h[5] = 0.0, 3.5
    assert det.score(h, "push") == pytest.approx(brute_force_score(h[tb.model.active], *stats), rel=1e-9)
    h2 = h.copy()
    h2[0] = 100.0  # documented fallback: a constant dimension does not enter the score
    assert det.score(h2, "push") == det.score(h, "push")


def test_all_constant_latents_are_an_error():
    eps = {"push": [np.ones((30, D)) for _ in range(10)]}
    with pytest.raises(ValueError, match="every latent dimension is constant"):
        fit_bank(eps, POLICY, D, K, progress=False)


def test_non_finite_latents_are_errors(world):
    rng = np.random.default_rng(12)
    _, eps = make_data(rng, tasks=("push",), n=10)
    eps["push"][3][5, 2] = np.nan
    with pytest.raises(ValueError, match=r"task 'push' episode 3: NaN or inf latent at query 5"):
        fit_bank(eps, POLICY, D, K, progress=False)
    params, _, _, bank = world
    det = Detector(bank)
    h = episode(rng, params["push"], 1)[0]
    h[1] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        det.update(h, "push")
    assert det.t == 0 and det.history == []


def test_latent_width_and_sample_count_mismatch(world):
    rng = np.random.default_rng(13)
    _, eps = make_data(rng, tasks=("push",), n=10)
    with pytest.raises(ValueError, match="latent width mismatch, got D=24, expected latent_dim=32"):
        fit_bank(eps, POLICY, 32, K, progress=False)
    with pytest.raises(ValueError, match="config.detection_samples=8"):
        fit_bank(eps, POLICY, D, 4, progress=False)
    _, _, _, bank = world
    det = Detector(bank)
    with pytest.raises(ValueError, match="latent width mismatch, got D=25"):
        det.score(np.zeros(D + 1), "push")
    with pytest.raises(ValueError, match="got 4 latent samples"):
        det.score(np.zeros((4, D)), "push")
    with pytest.raises(KeyError, match="task 'stack' has no calibration bank"):
        det.update(np.zeros(D), "stack")


@pytest.mark.filterwarnings("ignore:.*rank-deficient")
def test_too_few_episodes_are_errors():
    rng = np.random.default_rng(14)
    _, eps = make_data(rng, tasks=("push",), n=5)
    with pytest.raises(ValueError, match="5 successful episodes split 4 fit / 1 calibration"):
        fit_bank(eps, POLICY, D, K, progress=False)
    _, eps = make_data(rng, tasks=("push",), n=6, lengths=(3, 4))
    with pytest.raises(ValueError, match="6 calibration queries, need >= 20"):
        fit_bank(eps, POLICY, D, K, progress=False)
    _, eps = make_data(rng, tasks=("push",), n=10)
    with pytest.raises(ValueError, match=r"tau_quantile must be in \(0, 1\]"):
        fit_bank(eps, POLICY, D, K, config=dataclasses.replace(CoReConfig(), tau_quantile=1.5), progress=False)
    top = fit_bank(eps, POLICY, D, K, config=dataclasses.replace(CoReConfig(), tau_quantile=1.0), progress=False)
    assert top.tasks["push"].tau == top.tasks["push"].cal_scores.max()
    _, eps = make_data(rng, tasks=("push",), n=6)
    with pytest.raises(ValueError, match="duplicate episode seeds"):
        fit_bank(eps, POLICY, D, K, seeds_by_task={"push": [1, 1, 2, 3, 4, 5]}, progress=False)


def test_rank_deficient_fit_warns_but_scores_stay_finite():
    rng = np.random.default_rng(15)
    d = 64
    params = task_params(rng, d)
    eps = {"push": [episode(rng, params, 10) for _ in range(6)]}  # 40 fit queries < 64 dims
    with pytest.warns(UserWarning, match="rank-deficient"):
        bank = fit_bank(eps, POLICY, d, K, progress=False)
    s = Detector(bank).score(episode(rng, params, 1)[0], "push")
    assert np.isfinite(s) and s > 0


# ---- evaluation helpers --------------------------------------------------------------------
def test_auroc_matches_pairwise_count():
    rng = np.random.default_rng(16)
    pos, neg = rng.integers(0, 6, 40), rng.integers(0, 5, 55)  # many ties
    pairs = (pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean()
    assert auroc(pos, neg) == pytest.approx(pairs, rel=1e-12)
    assert auroc([3, 4], [1, 2]) == 1.0 and auroc([1, 2], [3, 4]) == 0.0


def test_plot_writes_png(world, tmp_path):
    params, _, _, bank = world
    rng = np.random.default_rng(17)
    h = episode(rng, params["push"], 30)
    h[15:] += 2.0 * bank.tasks["push"].model.sigma
    ep = LabelledEpisode(h, ("push",) * 30, 15, "shifted")
    traces = [run_episode(Detector(bank, threshold=k), ep) for k in ("quantile", "conformal")]
    path = plot_scores(traces, tmp_path / "scores.png", title="synthetic switch")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    img = matplotlib.image.imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 600


def test_detection_benchmark_script_on_recorded_latents(tmp_path, load_benchmark):
    """benchmarks/bench_detection.py on an eval folder in the --record-latents layout:
    unswitched episodes drawn like the bank's never trigger; switched episodes whose
    latents leave the distribution at the switch trigger with a small delay."""
    import json

    import numpy as np

    from corevla.config import CoReConfig
    from corevla.detect import fit_bank

    bd = load_benchmark("bench_detection")

    rng = np.random.default_rng(0)
    d, k = 16, 8
    bank_eps = {t: [rng.normal(0, 1, (30, d)) for _ in range(40)] for t in ("pick", "push")}
    bank = fit_bank(bank_eps, "toy@0", d, k, CoReConfig(), seeds_by_task={t: list(range(40)) for t in bank_eps},
                    progress=False)
    bank.save(tmp_path / "bank.npz")
    run = tmp_path / "run"
    (run / "latents").mkdir(parents=True)
    recs = []
    for i in range(6):
        switched = i >= 3
        lat = rng.normal(0, 1, (30, k, d)).astype(np.float32) / np.sqrt(k)  # K-mean has unit variance
        sq = 10 if switched else -1
        if switched:
            lat[sq:] += 3.0  # out of distribution after the switch
        tasks = ["pick"] * 30 if not switched else ["pick"] * sq + ["push"] * (30 - sq)
        name = f"ep{i}.npz"
        np.savez(run / "latents" / name, latents=lat, tasks=np.array(tasks), switch_query=np.int64(sq),
                 episode_id=np.array(f"ep{i}"))
        recs.append(dict(valid=True, latents_file=name, switch_tick=80 if switched else None,
                         task="pick-push" if switched else "pick", timing="mid" if switched else None,
                         seed=i, family="re-skilling" if switched else "no-switch"))
    (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert bd.main(["--bank", str(tmp_path / "bank.npz"), "--runs", str(run), "--out", str(tmp_path / "out")]) == 0
    res = json.loads((tmp_path / "out" / "detection.json").read_text())
    q = res["overall"]["quantile"]
    assert q["n_unswitched"] == 3 and q["n_switched"] == 3
    assert q["false_trigger_episodes"] == 0 and q["trigger_rate_after_switch"] == 1.0
    assert q["delay_median"] == 2.0  # n_consec = 3 queries above tau: fires on the third
    assert q["auroc_score"] > 0.99
    assert res["overall"]["conformal"]["false_trigger_episodes"] == 0  # both thresholds compared
    assert (tmp_path / "out" / "scores.png").stat().st_size > 10_000
    assert "pick-push | mid | 3 |" in (tmp_path / "out" / "detection.md").read_text()
    assert [r["quantile"] for r in res["quantile_sweep"]] == [0.95, 0.97, 0.98, 0.99, 0.995, 1.0]
    assert res["quantile_sweep"][0]["false_trigger_episodes"] == q["false_trigger_episodes"]
    assert (tmp_path / "out" / "tradeoff.png").stat().st_size > 5_000
