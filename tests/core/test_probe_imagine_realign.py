import numpy as np
import pytest
import torch

from corevla.config import CoReConfig
from corevla.imagine import imagine
from corevla.probe import arm_divergence, candidate_subsets, displaced_set, forced_set, select_subset
from corevla.realign import blockers, footprints_overlap, realign, restoration_order
from corevla.synth.errors import SynthesisError
from corevla.types import ObjectPose, Observation
from tests.core.helpers import ScriptedPolicy, cube

CFG = CoReConfig()


# ------------------------------------------------------------------ probe (Eq. 7)
def test_displaced_set_uses_the_paper_tolerances():
    rejoin = {n: cube(n, 0.0, 0.0) for n in ("a", "b", "c", "d", "e")}
    live = {
        "a": cube("a", 0.029, 0.0),  # below 3 cm in xy
        "b": cube("b", 0.031, 0.0),  # above
        "c": cube("c", 0.0, 0.0, 0.026),  # 6 mm up: above the 5 mm z tolerance
        "d": ObjectPose("d", np.array([0, 0, 0.02]), np.array([np.cos(0.2), 0, 0, np.sin(0.2)])),  # 0.4 rad
        "e": ObjectPose("e", np.array([0, 0, 0.02]), np.array([np.cos(0.1), 0, 0, np.sin(0.1)])),  # 0.2 rad
    }
    assert displaced_set(live, rejoin, CFG) == ["b", "c", "d"]


def test_forced_set_referenced_near_entity_and_goal_region():
    rejoin = {"t": cube("t", 0.0, 0.0), "near": cube("near", 0.3, 0.0), "goal": cube("goal", 0.5, 0.5), "far": cube("far", -0.3, 0.3)}
    live = {"t": cube("t", 0.1, 0.0), "near": cube("near", 0.05, 0.0), "goal": cube("goal", 0.21, -0.2), "far": cube("far", -0.2, 0.3)}
    displaced = ["t", "near", "goal", "far"]
    F = forced_set(displaced, ("t",), live, rejoin, [], [np.array([0.2, -0.2])], CFG)
    # t: referenced; near: 5 cm from t's rejoin position (< r_veto 8 cm); goal: inside the goal region
    assert F == {"t", "near", "goal"}


def test_candidates_in_increasing_size_from_the_forced_set():
    subsets = list(candidate_subsets(["a", "b", "c"], {"a"}))
    assert subsets[0] == {"a"} and [len(s) for s in subsets] == [1, 2, 2, 3]


def test_arm_divergence_mean_over_comparable_frames():
    ref = np.zeros((5, 7))
    s = np.zeros((3, 7))
    s[1:, 0] = 0.1
    assert arm_divergence(s, ref) == pytest.approx(0.1)  # L = 2 comparable frames after t=0
    # a probe that stopped at its seed (or a reference that did) has no comparable frame:
    # it certifies nothing, unless neither rollout left the seed
    far = np.full((1, 7), 5.0)
    assert arm_divergence(far, ref) == np.inf and arm_divergence(ref, far) == np.inf
    assert arm_divergence(far, np.zeros((1, 7))) == 0.0
    ch = select_subset(["a", "b"], {"a"}, ref, lambda S: far, CFG)
    assert ch.restore == ["a", "b"] and ch.reason == "all-displaced: no subset passed"


def test_select_subset_accepts_the_smallest_equivalent_subset():
    ref = np.zeros((6, 7))

    def probe(S):
        q = np.zeros((6, 7))
        if "b" not in S:  # leaving b displaced changes the continuation
            q[:, 0] = 0.2
        return q

    ch = select_subset(["a", "b", "c"], set(), ref, probe, CFG)
    assert ch.restore == ["b"] and ch.reason == "probe"
    assert [p["subset"] for p in ch.probes] == [[], ["a"], ["b"]]


def test_select_subset_falls_back_to_all_when_probes_fail():
    ref = np.zeros((4, 7))

    def bad(S):
        raise SynthesisError("hole too large")

    ch = select_subset(["a", "b"], set(), ref, bad, CFG)
    assert ch.restore == ["a", "b"] and "synthesis failed" in ch.reason
    ch = select_subset(["a", "b"], set(), ref, lambda S: np.ones((4, 7)), CFG)
    assert ch.restore == ["a", "b"] and "no subset passed" in ch.reason
    assert select_subset([], set(), ref, bad, CFG).restore == []
    ch = select_subset(["a", "b"], {"a", "b"}, ref, bad, CFG)  # nothing left to probe
    assert ch.restore == ["a", "b"] and ch.probes == [] and ch.reason == "all-displaced: every displaced object is forced"


# ------------------------------------------------------------------ imagine (Eq. 6)
def test_imagined_rollout_stops_before_contact_and_keeps_the_remainder():
    pol = ScriptedPolicy(step=0.01)  # joint 0 grows by 1 cm per control step
    objects = {"red": cube("red", 0.2, 0.0, 0.0)}  # box surface at x = 0.18
    half = {"red": np.full(3, 0.02)}
    seen = []

    def synth(q, objs, held):
        seen.append(np.array(q))
        return Observation(images={}, state=np.asarray(q, np.float32))

    tcp_of = lambda q: np.array([q[0], 0.0, 0.0])  # noqa: E731  (toy FK: TCP x = joint 0)
    r = imagine(pol, synth, tcp_of, np.zeros(7), objects, "new", half, CFG, torch.Generator().manual_seed(0))
    assert r.stop == "contact" and r.contact == "red"
    x = r.rejoin_q[0]
    assert 0.18 - x >= CFG.d_prox - 1e-9 and 0.18 - (x + 0.01) < CFG.d_prox  # latest pre-contact step
    assert len(r.remainder) >= 1 and r.remainder[0][0] == pytest.approx(x + 0.01, abs=1e-6)
    assert len(seen) == r.ticks  # one synthesized observation per imagined tick
    r2 = imagine(pol, synth, tcp_of, np.zeros(7), {"red": cube("red", 5.0, 0, 0)}, "new", half, CFG, torch.Generator())
    assert r2.stop == "cap" and r2.ticks == CFG.rollout_cap_ticks


def test_synthesis_failure_propagates_from_imagine():
    def synth(q, o, h):
        raise SynthesisError("no anchor")

    with pytest.raises(SynthesisError):
        imagine(ScriptedPolicy(), synth, lambda q: q[:3], np.zeros(7), {}, "p", {}, CFG, torch.Generator())


# ------------------------------------------------------------------ realign
class FakePrims:
    """Records calls; each primitive is a generator of one action, like the real ones."""

    def __init__(self, held=None, live=None, fail=(), attempts=2):
        self.held, self.live, self.fail, self.calls = held, live or {}, set(fail), []
        self.attempts = attempts  # of a failed pick_and_place

    def holding(self):
        return self.held

    def object_poses(self):
        return self.live

    def _ok(self, ok=True, reason="", attempts=1):
        from corevla.envs.langswitch.primitives import PrimitiveResult

        return PrimitiveResult("x", ok, reason=reason, attempts=attempts)

    def put_down_pose(self):
        return None if self.held is None else cube(self.held, *self.live[self.held].position[:2])

    def put_down(self):
        self.calls.append(("put_down", self.held))
        self.held = None
        yield np.zeros(7)
        return self._ok()

    def pick_and_place(self, name, position, closing=None, eps_verify=0.03, retries=1):
        self.calls.append(("pick_and_place", name))
        yield np.zeros(7)
        failed = name in self.fail
        return self._ok(not failed, "grasp failed" if failed else "", self.attempts if failed else 1)

    def move_arm(self, q, gripper, ramp_steps=20):
        self.calls.append(("move_arm", ramp_steps))
        yield np.zeros(7)
        return self._ok()


def _run(gen):
    n = 0
    while True:
        try:
            next(gen)
            n += 1
        except StopIteration as s:
            return s.value, n


def test_realign_top_first_put_down_cap_and_interventions():
    live = {"low": cube("low", 0, 0, 0.02), "high": cube("high", 0, 0, 0.06), "bad": cube("bad", 0.1, 0, 0.02)}
    rejoin = {n: cube(n, 0.2, 0.0) for n in live}
    prims = FakePrims(held="other", live=live, fail={"bad"})
    counts = {}
    res, n = _run(realign(prims, ["low", "high", "bad"], rejoin, np.zeros(7), CFG, counts))
    assert restoration_order(["low", "high"], live) == ["high", "low"]
    assert prims.calls[0] == ("put_down", "other")  # the held object the probe deems irrelevant
    assert [c[1] for c in prims.calls if c[0] == "pick_and_place"] == ["high", "low", "bad"]
    assert prims.calls[-1] == ("move_arm", CFG.gripper_ramp_steps)
    assert res.restored == ["high", "low"] and res.put_down == ["other"] and res.arm_ok
    assert res.interventions[0]["object"] == "bad" and res.interventions[0]["kind"] == "restore"
    assert n == len(prims.calls)  # every physical step goes through the episode loop
    # restore cap: a second recovery in the same episode does not move those objects again
    res2, _ = _run(realign(FakePrims(live=live), ["low"], rejoin, np.zeros(7), CFG, counts))
    assert res2.restored == [] and res2.interventions[0]["kind"] == "restore_cap"


def test_realign_puts_down_a_capped_held_object_and_keeps_the_cap_for_refused_targets():
    live = {"red": cube("red", 0, 0, 0.1), "blue": cube("blue", 0.1, 0, 0.02)}
    rejoin = {n: cube(n, 0.2, 0.0) for n in live}
    # red is in S* and held, but its cap is used up: it is put down before the arm moves
    prims = FakePrims(held="red", live=live)
    res, _ = _run(realign(prims, ["red"], rejoin, np.zeros(7), CFG, {"red": 1}))
    assert res.interventions[0]["kind"] == "restore_cap" and res.put_down == ["red"]
    assert [c[0] for c in prims.calls] == ["put_down", "move_arm"] and prims.held is None
    # a target refused before any motion (attempts 0) does not use up the object's cap
    prims = FakePrims(live=live, fail={"blue"}, attempts=0)
    counts = {}
    res, _ = _run(realign(prims, ["blue"], rejoin, np.zeros(7), CFG, counts))
    assert res.interventions[0]["attempts"] == 0 and counts == {}
    res, _ = _run(realign(FakePrims(live=live, fail={"blue"}), ["blue"], rejoin, np.zeros(7), CFG, counts))
    assert counts == {"blue": 1} and res.interventions[0]["attempts"] == 2


HALF = {n: np.array([0.02, 0.02, 0.02]) for n in ("blue", "purple", "yellow", "red")}


def test_footprints_overlap_uses_yaw_and_heights():
    a = cube("a", 0.0, 0.0)
    assert footprints_overlap(a, HALF["blue"], cube("b", 0.035, 0.0), HALF["blue"])
    assert not footprints_overlap(a, HALF["blue"], cube("b", 0.045, 0.0), HALF["blue"])
    assert footprints_overlap(a, HALF["blue"], cube("b", 0.045, 0.0), HALF["blue"], margin=0.005)  # grown 5 mm each
    turned = ObjectPose("b", np.array([0.047, 0.0, 0.02]), np.array([np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)]))
    assert footprints_overlap(a, HALF["blue"], turned, HALF["blue"])  # a 45-degree cube reaches 2.83 cm
    assert not footprints_overlap(a, HALF["blue"], cube("b", 0.0, 0.0, 0.06), HALF["blue"])  # stacked: touching only
    assert footprints_overlap(a, HALF["blue"], cube("b", 0.0, 0.0, 0.06), HALF["blue"], heights=False)


def test_restoration_order_moves_the_occupant_of_a_rejoin_pose_first():
    """LangSwitch place-pull deep, seed 2014 (session 43): blue's rejoin pose was 1.9 cm from
    where purple stood; placed first, blue landed on purple (0.040 m off, twice)."""
    live = {"blue": cube("blue", -0.054, 0.159), "purple": cube("purple", -0.019, 0.123), "yellow": cube("yellow", -0.142, -0.127)}
    rejoin = {"blue": cube("blue", -0.012, 0.141), "purple": cube("purple", 0.029, 0.074), "yellow": cube("yellow", 0.005, -0.016)}
    subset = ["blue", "yellow", "purple"]
    assert restoration_order(subset, live) == subset  # heights alone: the given order
    order = restoration_order(subset, live, rejoin, HALF)
    assert order.index("purple") < order.index("blue")
    # a pyramid: the support's rejoin pose first, and a cube resting on another lifted off first
    live2 = {"blue": cube("blue", 0.2, 0.0), "red": cube("red", 0.3, 0.0), "purple": cube("purple", 0.3, 0.0, 0.06)}
    rejoin2 = {"blue": cube("blue", 0.0, 0.0), "red": cube("red", 0.1, 0.0), "purple": cube("purple", 0.0, 0.0, 0.06)}
    order2 = restoration_order(["purple", "blue", "red"], live2, rejoin2, HALF)
    assert order2.index("blue") < order2.index("purple") and order2.index("purple") < order2.index("red")


def test_realign_restores_a_displaced_object_outside_the_subset_that_blocks_a_rejoin_pose():
    live = {"blue": cube("blue", 0.2, 0.0), "purple": cube("purple", 0.005, 0.0), "yellow": cube("yellow", 0.3, 0.3)}
    rejoin = {"blue": cube("blue", 0.0, 0.0), "purple": cube("purple", 0.1, 0.1), "yellow": cube("yellow", 0.0, 0.3)}
    assert blockers(["blue"], live, rejoin, HALF) == ["purple"]  # yellow is displaced too, but in nobody's way
    prims = FakePrims(live=live)
    res, _ = _run(realign(prims, ["blue"], rejoin, np.zeros(7), CFG, {}, HALF))
    assert [c[1] for c in prims.calls if c[0] == "pick_and_place"] == ["purple", "blue"]
    assert res.cleared == ["purple"] and res.restored == ["purple", "blue"]
    # an undisplaced neighbour is never moved
    live["purple"] = rejoin["purple"]
    assert blockers(["blue"], live, rejoin, HALF) == []
