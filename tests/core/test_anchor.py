import dataclasses

import numpy as np
import pytest

from corevla.anchor import find_anchor, integrate_chunk, refine_h_star, step_divergence
from tests.core.helpers import N, ScriptedPolicy, cube, make_trace

HALF = {"red": np.full(3, 0.02), "blue": np.full(3, 0.02)}
SIGMA = np.full(7, 0.01)


def test_step_divergence_is_std_normalised_l2():
    a = np.zeros((3, 2))
    b = np.array([[0.1, 0.0], [0.0, 0.2], [0.3, 0.4]])
    d = step_divergence(a, b, np.array([0.1, 0.2]))
    assert np.allclose(d, [1.0, 1.0, np.sqrt(9 + 4)])


def test_refine_h_star_is_first_running_mean_crossing():
    d = np.array([0.0, 0.05, 0.3, 0.3])
    # running means: 0, 0.025, 0.1167, 0.1625 -> first > 0.09 at h = 2
    assert refine_h_star(d, 0.09, executed=4) == 2
    assert refine_h_star(np.zeros(4), 0.09, executed=4) == 4  # no crossing: the whole prefix


def test_integrate_chunk_takes_the_h_th_absolute_target():
    q0 = np.zeros(7)
    chunk = np.arange(8)[:, None] * np.ones((8, 7))
    assert np.array_equal(integrate_chunk(q0, chunk, 0), q0)
    assert np.array_equal(integrate_chunk(q0, chunk, 3), chunk[2])


def test_onset_and_refinement_on_a_hand_made_trace():
    # frames at q = 0, .04, .08, .12, ...; the new prompt reverses once q >= 0.1
    pol = ScriptedPolicy(step=0.01, onset_q=0.1)
    tr = make_trace(n=6)
    a = find_anchor(tr, pol, "old", "new", SIGMA, HALF, delta=0.09, noise_seed=0)
    assert a.kind == "onset"
    assert a.index == 2  # the last frame before the first one whose first action diverges (frame 3)
    # inside frame 2's chunk the new prompt reverses after q reaches 0.1: step j = 2
    assert a.h_star == refine_h_star(
        step_divergence(pol.infer(tr[2].obs, "old").actions[0], pol.infer(tr[2].obs, "new").actions[0], SIGMA), 0.09, N
    )
    assert 0 < a.h_star < N
    assert np.allclose(a.q, tr[2].chunk[a.h_star - 1])
    assert set(a.divergence) == {0, 1, 2, 3}


def test_divergence_from_the_start_anchors_at_the_first_admissible_frame():
    pol = ScriptedPolicy(step=0.01, onset_q=-1.0)  # the new prompt disagrees everywhere
    a = find_anchor(make_trace(n=4), pol, "old", "new", SIGMA, HALF, delta=0.09, noise_seed=0)
    assert (a.kind, a.index, a.h_star) == ("start", 0, 0)


def test_gates_skip_holding_and_contact_frames_and_fallback_without_onset():
    pol = ScriptedPolicy(step=0.01)  # never diverges
    held = lambda i: "red" if i in (0, 1) else None  # noqa: E731
    tr = make_trace(n=5, held=held)
    a = find_anchor(tr, pol, "old", "new", SIGMA, HALF, delta=0.09, noise_seed=0)
    assert a.kind == "fallback" and a.index == 4
    assert 0 not in a.divergence and 1 not in a.divergence  # gated out: gripper holding
    # a clean-rollout check can reject recent frames
    a2 = find_anchor(tr, pol, "old", "new", SIGMA, HALF, 0.09, 0, clean_under_new=lambda f: f.step <= 8)
    assert a2.index == 2
    # TCP touching an object: no admissible frame at all is still answered (scan start)
    tr_close = make_trace(n=3, tcp=(0.0, 0.0, 0.05))
    a3 = find_anchor(tr_close, pol, "old", "new", SIGMA, HALF, 0.09, 0)
    assert a3.kind == "fallback" and a3.divergence == {}


def test_scan_starts_at_the_last_recovery_endpoint_and_unsettled_frames_are_skipped():
    pol = ScriptedPolicy(step=0.01, onset_q=-1.0)
    tr = make_trace(n=5)
    tr.truncate(4)
    tr.start = 2
    a = find_anchor(tr, pol, "old", "new", SIGMA, HALF, 0.09, 0)
    assert a.index == 2
    moving = make_trace(n=4)
    objs = dict(moving[1].scene.objects)
    objs["red"] = cube("red", 0.05, 0.0)  # moved 5 cm since frame 0: not settled
    moving.frames[1] = moving[1].__class__(**{**moving[1].__dict__, "scene": moving[1].scene.__class__(moving[1].scene.qpos, objs)})
    a = find_anchor(moving, pol, "old", "new", SIGMA, HALF, 0.09, 0)
    assert a.index == 0 and 1 not in a.divergence


def test_unchanged_instruction_needs_a_clean_reference():
    with pytest.raises(ValueError, match="clean_path"):
        find_anchor(make_trace(n=3), ScriptedPolicy(), "old", "old", SIGMA, HALF, 0.09, 0)


def _clean_path_stopping_at(q_stop):
    """A clean rollout moving joint 0 by +0.01 per control step until it rests at q_stop."""
    def path(frame):
        k = frame.step  # make_trace: control step of the query
        q = np.zeros((N, 7))
        q[:, 0] = np.minimum(0.01 * (k + np.arange(N)), q_stop)
        return q
    return path


@pytest.mark.parametrize("tcp_of, delta", [(None, 0.012), (lambda q: np.array([2.0 * q[0], 0.0, 0.0]), 0.024)])
def test_unchanged_instruction_anchors_where_the_trace_leaves_the_clean_rollout(tcp_of, delta):
    # the trace keeps moving joint 0 (0.04 per query); the clean rollout rests at 0.08 from
    # control step 8: frames 0-2 agree, frame 3 is 0.04 off (Eq. 4, second case)
    tr = make_trace(n=6)
    a = find_anchor(tr, ScriptedPolicy(), "old", "old", SIGMA, HALF, delta, noise_seed=0,
                    clean_path=_clean_path_stopping_at(0.08), tcp_of=tcp_of)
    assert (a.kind, a.index) == ("onset", 2)
    # inside frame 2's chunk the executed targets 0.09, 0.10, 0.11 leave the resting clean
    # arm by 0.01 j: running means 0, .005, .01, .015 first exceed 0.012 at j = 3 (Eq. 5)
    assert a.h_star == 3 and np.isclose(a.q[0], 0.11)
    assert a.divergence[2] == 0.0 and np.isclose(a.divergence[3], 0.04 * (2.0 if tcp_of else 1.0))


def test_unchanged_instruction_without_divergence_falls_back_to_the_latest_gated_frame():
    a = find_anchor(make_trace(n=4), ScriptedPolicy(), "old", "old", SIGMA, HALF, 0.012, noise_seed=0,
                    clean_path=_clean_path_stopping_at(np.inf))
    assert (a.kind, a.index) == ("fallback", 3)


def test_the_fallback_passes_over_frames_the_detector_scored_above_tau():
    tr = make_trace(n=5)
    for i, s in [(3, 12.0), (4, 13.0)]:  # the run that fired: s_t > tau_k = 10
        tr.frames[i] = dataclasses.replace(tr[i], score=s, threshold=10.0)
    tr.frames[2] = dataclasses.replace(tr[2], score=float("nan"), threshold=float("nan"))  # unscored
    assert [f.in_distribution for f in tr.frames] == [True, True, True, False, False]
    a = find_anchor(tr, ScriptedPolicy(), "old", "new", SIGMA, HALF, 0.09, noise_seed=0)
    assert (a.kind, a.index) == ("fallback", 2)


def test_the_refined_anchor_is_pulled_back_until_it_clears_every_object():
    pol = ScriptedPolicy(step=0.01, onset_q=0.1)
    tr = make_trace(n=6)
    free = find_anchor(tr, pol, "old", "new", SIGMA, HALF, delta=0.09, noise_seed=0)
    assert (free.index, free.h_star) == (2, 3)  # frame 2's chunk targets 0.09, 0.10, 0.11
    # FK that puts the TCP 1 cm above the red cube once joint 0 passes 0.095
    near = lambda q: np.array([0.0, 0.0, 0.05]) if q[0] > 0.095 else np.array([0.3, 0.0, 0.3])  # noqa: E731
    a = find_anchor(tr, pol, "old", "new", SIGMA, HALF, delta=0.09, noise_seed=0, tcp_at=near)
    assert (a.kind, a.index, a.h_star) == ("onset", 2, 1) and np.allclose(a.q, tr[2].chunk[0])
    always = find_anchor(tr, pol, "old", "new", SIGMA, HALF, 0.09, 0, tcp_at=lambda q: np.array([0.0, 0.0, 0.05]))
    assert always.h_star == 0 and np.allclose(always.q[:6], tr[2].scene.qpos[:6])


def test_the_first_frame_after_a_handoff_is_settled_only_where_the_anchor_scene_is_back():
    pol = ScriptedPolicy(step=0.01, onset_q=-1.0)  # diverges everywhere: the first admissible frame anchors
    tr = make_trace(n=3, held=lambda i: "red" if i == 1 else None)  # frame 1 (the anchor) is not admissible
    tr.truncate(1)
    after = make_trace(n=2)
    moved = dict(tr[1].scene.objects, red=cube("red", 0.2, 0.1))  # realignment left red off the anchor scene
    for f in after.frames:
        tr.append(dataclasses.replace(f, scene=dataclasses.replace(f.scene, objects=dict(moved))))
    a = find_anchor(tr, pol, "old", "new", SIGMA, HALF, 0.09, noise_seed=0)
    assert (a.kind, a.index) == ("start", 3)  # frame 2, the rejoin state, is compared with the anchor frame
    back = make_trace(n=3, held=lambda i: "red" if i == 1 else None)
    back.truncate(1)
    back.append(make_trace(n=1)[0])  # the anchor's scene restored: the rejoin state is admissible
    assert find_anchor(back, pol, "old", "new", SIGMA, HALF, 0.09, noise_seed=0).index == 2
