"""tools/fidelity_attribution.py: same-noise rollouts on mixed observations, one JSON line per anchor."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[2]
TOOL = str(ROOT / "tools" / "fidelity_attribution.py")


VARIANTS = ["gt", "synth", "reg_bg", "reg_bg_both", "reg_mismatch", "reg_fixture", "reg_table", "synth_warp", "holesGT",
            "gt_noise", "gt_shift"]


def test_attribution_replays_gt_exactly_and_records_each_variant(tmp_path):
    out = tmp_path / "attr.jsonl"
    run = subprocess.run([sys.executable, TOOL, "--policy", "minivla-untrained", "--seeds", "1",
                          "--variants", ",".join(VARIANTS),
                          "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    rec = json.loads(out.read_text().splitlines()[0])
    variants = rec["variants"]
    assert rec["seed"] == 1 and set(variants) == set(VARIANTS)
    assert variants["gt"]["div_cm"] == 0.0  # the same noise seed on GT renders replays the reference
    for v in ("synth", "reg_bg", "reg_bg_both", "reg_mismatch", "reg_fixture", "reg_table", "synth_warp", "holesGT"):
        assert isinstance(variants[v], str) or (variants[v]["div_cm"] >= 0.0 and 0.0 <= variants[v]["wrist_holes"] <= 0.5)
    # perturbed GT renders: no synthesis, so no holes
    for v in ("gt_noise", "gt_shift"):
        assert variants[v]["wrist_holes"] is None and variants[v]["div_cm"] >= 0.0


def test_attribution_rejects_an_unknown_variant(tmp_path):
    run = subprocess.run([sys.executable, TOOL, "--policy", "minivla-untrained", "--seeds", "1",
                          "--variants", "synth,wrist", "--out", str(tmp_path / "a.jsonl")], capture_output=True, text=True)
    assert run.returncode != 0 and "unknown variants ['wrist']" in run.stderr
    run = subprocess.run([sys.executable, TOOL, "--policy", "minivla-untrained", "--seeds", "1", "--variants", "gt_noise:0",
                          "--out", str(tmp_path / "a.jsonl")], capture_output=True, text=True)
    assert run.returncode != 0 and "gt_noise:0: the sigma after 'gt_noise:' must be a positive number" in run.stderr
    assert not (tmp_path / "a.jsonl").exists()


def test_perturbed_gt_variants(load_tool):
    """gt_noise adds seeded sigma-2 noise (the same seed, the same bytes); gt_shift moves every
    image one pixel right, repeating the first column; the state is the simulator's."""
    from corevla.types import Observation

    tool = load_tool("fidelity_attribution")
    img = (np.arange(6 * 7 * 3).reshape(6, 7, 3) * 2).astype(np.uint8)
    state = np.arange(7.0)
    gt = lambda q, objects, held: Observation(images={"base": img, "wrist": img}, state=state)  # noqa: E731
    a, b, c = (tool._mix(None, gt, None, "gt_noise", seed=s)(None, {}, None) for s in (3, 3, 4))
    big = tool._mix(None, gt, None, "gt_noise:8", seed=3)(None, {}, None)
    for cam in ("base", "wrist"):
        d = np.abs(a.images[cam].astype(int) - img)
        assert 0.5 < d.mean() < 3.0 and d.max() <= 12
        assert a.images[cam].tobytes() == b.images[cam].tobytes() != c.images[cam].tobytes()
        assert 3 * d.mean() < np.abs(big.images[cam].astype(int) - img).mean() < 5 * d.mean()  # sigma 8 against 2
    assert a.images["base"].tobytes() != a.images["wrist"].tobytes()  # each image draws its own noise
    s = tool._mix(None, gt, None, "gt_shift")(None, {}, None)
    assert np.array_equal(s.images["wrist"][:, 1:], img[:, :-1]) and np.array_equal(s.images["wrist"][:, 0], img[:, 0])
    assert s.images["wrist"].shape == img.shape and np.array_equal(s.state, state)


def test_owner_map_follows_the_synthesizer_convention(load_tool):
    from corevla.synth.exo import OWNER_ARM, OWNER_NONE
    from corevla.synth.voxels import SegLabels
    from corevla.types import CameraFrame

    tool = load_tool("fidelity_attribution")
    seg = np.array([[0, 7, 8], [3, 4, 9]], np.int32)
    frame = CameraFrame(rgb=np.zeros((2, 3, 3), np.uint8), depth=np.ones((2, 3), np.float32), segmentation=seg,
                        intrinsic=np.eye(3), cam2world=np.eye(4))
    labels = SegLabels(frozenset({7, 8}), {"red": 4, "blue": 3})
    owner = tool.owner_map(frame, labels, ["red", "blue"])
    assert owner.dtype == np.int16
    assert owner.tolist() == [[OWNER_NONE, OWNER_ARM, OWNER_ARM], [1, 0, OWNER_NONE]]


def test_region_variants_take_the_synthesized_pixels_they_name(load_tool):
    """Each region variant shows the synthesized wrist view exactly on its region and GT elsewhere."""
    from types import SimpleNamespace

    from corevla.synth.exo import OWNER_ARM, OWNER_NONE
    from corevla.synth.voxels import SegLabels
    from corevla.types import CameraFrame, Observation

    tool = load_tool("fidelity_attribution")
    # pixel:       0 table  1 table  2 marker  3 cube   4 arm   5 table (synth drew the cube there)
    seg = np.array([[1, 1, 50, 4, 7, 1]], np.int32)
    synth_owner = np.array([[OWNER_NONE, OWNER_NONE, OWNER_NONE, 0, OWNER_ARM, 0]], np.int16)
    labels = SegLabels(frozenset({7}), {"red": 4})
    frame = CameraFrame(rgb=np.zeros((1, 6, 3), np.uint8), depth=np.ones((1, 6), np.float32), segmentation=seg,
                        intrinsic=np.eye(3), cam2world=np.eye(4))
    synth = SimpleNamespace(objects=["red"], last_stats=SimpleNamespace(owner={"wrist": synth_owner}))
    full = lambda v: {"base": np.full((1, 6, 3), v, np.uint8), "wrist": np.full((1, 6, 3), v, np.uint8)}  # noqa: E731
    synth_fn = lambda q, o, h: Observation(images=full(100), state=np.ones(7))  # noqa: E731
    gt_fn = lambda q, o, h: Observation(images=full(0), state=np.zeros(7), frames={"wrist": frame})  # noqa: E731
    expect = {"reg_bg": [0, 1, 2], "reg_obj": [3, 5], "reg_arm": [4], "reg_bg_both": [0, 1, 2], "reg_mismatch": [5],
              "reg_fixture": [2], "reg_table": [0, 1]}
    for variant, cols in expect.items():
        obs = tool._mix(synth_fn, gt_fn, synth, variant, (frame, labels), fixture_ids=np.array([50]))(None, {}, None)
        assert np.flatnonzero(obs.images["wrist"][0, :, 0]).tolist() == cols, variant
        assert not obs.images["base"].any() and not obs.state.any()  # GT base view and proprioception


def test_warp_of_the_anchor_wrist_frame(load_benchmark, load_tool):
    """At the anchor's own joints the warp gives back the frame's background pixels; at other
    joints it covers less (what the view newly sees is left to the synthesizer)."""
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.synth.ego import background_pixels

    sf = load_benchmark("bench_synth_fidelity")
    tool = load_tool("fidelity_attribution")
    env = LangSwitchEnv(camera_size=128)
    try:
        _, _, a, _ = next(iter(sf.iter_anchors(env, 1, set(), capture_every=8)))
        frame, labels = a.obs.frames["wrist"], a.labels["wrist"]
        bg = background_pixels(frame, labels)
        rgb, cover = tool.warp_background(frame, labels, a.synth, a.q)
        assert cover[bg].all() and not cover[~bg].all()
        assert np.abs(rgb[bg].astype(int) - frame.rgb[bg].astype(int)).mean() < 8  # 2-pixel splats shift by <= 1 px
        q = a.q.copy()
        q[4] += 0.15
        _, moved = tool.warp_background(frame, labels, a.synth, q)
        assert 0.3 < moved.mean() < cover.mean()
        a.synth.close()
    finally:
        env.close()


def test_summary_pairs_the_variants_and_divides_by_the_floor(tmp_path):
    """--summarize: anchors every variant rolled out are paired against the first variant, and
    under --flow-noise other each median is divided by the gt (GT-vs-GT) median."""
    def rec(seed, held, synth, noise, gt):
        return {"seed": seed, "held": held, "flow_noise": "other",
                "variants": {"synth": synth if isinstance(synth, str) else {"div_cm": synth},
                             "gt_noise": {"div_cm": noise}, "gt": {"div_cm": gt}}}

    recs = [rec(0, None, 2.0, 1.0, 1.0), rec(1, "red", 4.0, 3.0, 2.0), rec(2, None, 1.0, 2.0, 0.5),
            rec(3, None, "SynthesisError: too many holes", 9.0, 9.0)]
    out = tmp_path / "r.jsonl"
    out.write_text("".join(json.dumps(r) + "\n" for r in recs))
    png = tmp_path / "sigma.png"
    run = subprocess.run([sys.executable, TOOL, "--summarize", "--out", str(out), "--plot", str(png)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    text = run.stdout
    assert "4 anchors" in text and "synth        n=  3 median   2.00" in text and "gt_noise     n=  4 median   2.50" in text
    assert "over the 3 anchors every variant rolled out" in text
    assert "cube held n=  1 medians: synth 4.00  gt_noise 3.00  gt 2.00" in text
    assert "gt_noise against synth: smaller in 2, larger in 1" in text
    assert "median / the GT-vs-GT floor (1.00 cm): synth 2.00  gt_noise 2.00" in text
    run = subprocess.run([sys.executable, TOOL, "--summarize", "--out", str(tmp_path / "none.jsonl")],
                         capture_output=True, text=True)
    assert run.returncode != 0 and "is not a file" in run.stderr
    no_noise = tmp_path / "no_noise.jsonl"
    no_noise.write_text(json.dumps({"seed": 0, "held": None, "variants": {"synth": {"div_cm": 1.0}}}) + "\n")
    run = subprocess.run([sys.executable, TOOL, "--summarize", "--out", str(no_noise), "--plot", str(tmp_path / "x.png")],
                         capture_output=True, text=True)
    assert run.returncode != 0 and "--plot needs records with gt_noise" in run.stderr
