"""Runner pieces without the simulator (the real runs are in test_runner_sim.py / test_kill_sim.py)."""

from dataclasses import dataclass

import numpy as np
import pytest

from corevla.bench.runner import _PrefixController, json_safe, make_pool


def test_records_become_plain_json_or_fail_in_the_worker():
    @dataclass
    class Rec:
        anchor: int
        d_arm: list

    rec = {"n": np.int64(3), "q": np.zeros(2, np.float32), "recoveries": [Rec(4, [np.float64(0.25)])], "t": (1, 2)}
    assert json_safe(rec) == {"n": 3, "q": [0.0, 0.0], "recoveries": [{"anchor": 4, "d_arm": [0.25]}], "t": [1, 2]}
    with pytest.raises(TypeError, match="no JSON form"):
        json_safe({"bad": object()})


class _Counting:
    """A stand-in controller that counts how often it is asked for an action."""

    name = "counting"

    def start(self, env, instruction, seed):
        self.calls = 0

    def switch(self, instruction):
        raise AssertionError("the prefix controller must not pass the switch on")

    def act(self):
        self.calls += 1
        return np.full(7, self.calls, np.float32)


def test_prefix_controller_stops_asking_after_the_switch():
    inner = _Counting()
    c = _PrefixController(inner)
    c.start(None, None, 0)
    a = [c.act() for _ in range(3)]
    c.switch("new")
    b = c.act()
    assert inner.calls == 3 and np.array_equal(b, a[-1])


def test_bad_pool_arguments_say_what_is_wrong():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        make_pool("local", 0)
    with pytest.raises(ValueError, match="unknown backend"):
        make_pool("slurm", 1)
    with pytest.raises(ValueError, match="--address is for --backend ray"):
        make_pool("local", 1, address="auto")


def test_recovery_methods_take_the_bank_beside_the_policy_or_stop_before_any_episode(tmp_path):
    from corevla.bench.controllers import default_bank
    from corevla.bench.evaluate import EvalCell, evaluate
    from corevla.bench.manifest import ManifestError
    from corevla.policy.minivla.weights import STAND_IN

    assert default_bank(str(STAND_IN)) == STAND_IN / "bank.npz"  # committed with the stand-in
    assert default_bank(str(STAND_IN / "model.safetensors")) == STAND_IN / "bank.npz"
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes(b"")  # a checkpoint in form; nothing loads it before the bank check
    assert default_bank(str(ckpt)) is None  # a checkpoint folder without a bank
    with pytest.raises(ManifestError, match="need a detection bank and none ships beside policy"):
        evaluate(str(ckpt), [EvalCell("pick", None)], 1, 0, tmp_path / "out", method="bare,core", workers=1)
    assert not (tmp_path / "out" / "manifest.jsonl").exists()  # stopped before the manifest and any episode
    (ckpt / "bank.npz").write_bytes(b"")
    assert default_bank(str(ckpt)) == ckpt / "bank.npz"


def test_methods_are_checked_before_the_manifest_and_conformal_is_a_suffix(tmp_path):
    from corevla.bench.controllers import parse_method
    from corevla.bench.evaluate import EvalCell, evaluate
    from corevla.bench.manifest import ManifestError
    from corevla.bench.tables import method_label

    assert parse_method("bare") == ("bare", "quantile", False, "joint")
    assert parse_method("core") == ("core", "quantile", False, "joint")
    assert parse_method("core-no-subset+conformal") == ("core-no-subset", "conformal", False, "joint")
    assert parse_method("core+oracle") == ("core", "quantile", True, "joint")
    assert parse_method("core+oracle+conformal") == parse_method("core+conformal+oracle") == ("core", "conformal", True, "joint")
    assert parse_method("core+tcp") == ("core", "quantile", False, "tcp")
    assert parse_method("core+oracle+tcp") == ("core", "quantile", True, "tcp")
    with pytest.raises(ValueError, match=r"default since session 49: drop '\+joint'"):
        parse_method("core+joint")  # retired: the joint-space anchor is the default now
    for bad in ("bare+conformal", "bare+oracle", "cor", "core+band", "+conformal", "core+oracle+oracle"):
        with pytest.raises(ValueError, match="unknown method"):
            parse_method(bad)
    assert method_label("core+conformal") == "CoRe (conformal)"
    assert method_label("core+oracle") == "CoRe (oracle trigger)"
    assert method_label("core+conformal+oracle") == "CoRe (conformal, oracle trigger)"
    assert method_label("core+tcp") == "CoRe (TCP-space anchor)"
    with pytest.raises(ManifestError, match="unknown method 'coer'"):
        evaluate("expert", [EvalCell("pick", None)], 1, 0, tmp_path / "a", method="bare,coer", workers=1)
    with pytest.raises(ManifestError, match="expert runs bare only"):
        evaluate("expert", [EvalCell("pick", None)], 1, 0, tmp_path / "b", method="core", workers=1)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_conformal_method_builds_a_controller_whose_detector_uses_the_band():
    from corevla.bench.controllers import make_controller
    from corevla.policy.minivla.weights import STAND_IN

    q = make_controller(str(STAND_IN), "core", str(STAND_IN / "bank.npz"))
    c = make_controller(str(STAND_IN), "anchor-rollback+conformal", str(STAND_IN / "bank.npz"))
    assert (q.detector.kind, q.variant) == ("quantile", "core")
    assert (c.detector.kind, c.variant) == ("conformal", "anchor-rollback")
    assert c.detector.threshold("pick", 0) != c.detector.threshold("pick", 10)  # tau_k(t) varies with t
    assert q.detector.threshold("pick", 0) == q.detector.threshold("pick", 10)
    t = make_controller(str(STAND_IN), "core+tcp", str(STAND_IN / "bank.npz"))
    assert (q.config.anchor_space, t.config.anchor_space) == ("joint", "tcp")
    assert q.config.digest() == "240afddd9b0d"  # the default config's digest did not move
    assert t.config.digest() != q.config.digest()
