"""Which part of a synthesized observation makes imagined rollouts diverge (issue 6 diagnosis).

At anchors of the rollout-fidelity benchmark (``benchmarks/bench_rollout_fidelity.py``: the
same seeds, pairs, timings and captures; anchors in contact skipped), the policy is rolled out once on ground-truth
renders (``gt``, the benchmark's ``gt_a`` noise seed) and then, with the *same* noise seed,
on observations that mix synthesized and ground-truth parts. The endpoint TCP divergence of
each mix from ``gt`` says how much that part of the synthesis moves the policy:

- ``synth``: everything synthesized (the benchmark's ``synth_paired``);
- ``wristGT`` / ``baseGT``: one camera's image from the simulator, the rest synthesized;
- ``stateGT``: synthesized images, the simulator's proprioception;
- ``reg_arm`` / ``reg_bg`` / ``reg_obj``: the simulator's images and state, except one
  region of the wrist view (by the synthesizer's owner map: arm, background, objects)
  taken from the synthesized view;
- ``reg_bg_both`` / ``reg_mismatch``: as ``reg_bg``, but the wrist region is split by the
  simulator's segmentation too: the table where both the synthesized and the GT view show
  background (its texture), or the pixels whose owner (arm, object, background) the two
  views disagree on (silhouette errors: a held cube drawn off its place, say);
- ``reg_fixture`` / ``reg_table``: ``reg_bg_both`` split once more by the simulator's
  segmentation: the bins and target markers (kinematic fixtures, part of the background
  store), or everything else there (the table and the floor);
- ``reg_warp``: as ``reg_bg``, but the background region is the anchor's real wrist frame
  forward-warped by its own depth to the imagined camera pose (its arm and object pixels
  dropped), the synthesized background only where the warp leaves a hole;
- ``synth_warp``: everything synthesized, with the wrist background replaced by that warp
  where it has a pixel (what a synthesizer that prefers the latest wrist view would give);
- ``holesGT``: everything synthesized, except the pixels of either view that no store
  covered (the inpainted ones, ``SynthesisStats.holes``), taken from the simulator: what a
  perfect inpainter would give;
- ``gt_noise`` / ``gt_shift``: the simulator's observations with a perturbation no one would
  call a synthesis error: Gaussian pixel noise of sigma 2 of 255 (``gt_noise:S`` for sigma
  S; a generator seeded by the anchor's seed), or both images shifted by one pixel to the
  right (the first column repeated). How far these move the rollout is the policy's own
  sensitivity to its input (docs/results.md, session 53);
- ``gt``: the ground-truth rollout again (must give 0: the rollouts are deterministic).

With ``--flow-noise other`` every variant is rolled out with the benchmark's ``synth``
noise seed instead, against the same ``gt_a`` reference: ``gt`` is then the benchmark's
GT-vs-GT floor and ``synth`` its synth-vs-GT divergence, so that ``gt_noise`` / floor is
the ratio a synthesizer whose only error is imperceptible pixel noise would score.

One JSONL line per anchor: per variant ``div_cm``, ``steps``, ``stop`` and ``wrist_holes``
(the mean fraction of the imagined wrist view that was inpainted), or the SynthesisError
that ended its rollout. ``--summarize`` prints the paired summary of a file again, and
``--plot`` draws divergence against the ``gt_noise:S`` variants' sigma.

    .venv/bin/python tools/fidelity_attribution.py --policy CKPT --seeds 5,8,13,22 \\
        --variants synth,wristGT,baseGT,reg_bg --out attribution.jsonl
    .venv/bin/python tools/fidelity_attribution.py --policy CKPT --seeds 0,1,2 \\
        --variants gt,synth,gt_noise --flow-noise other --out ratio.jsonl
    .venv/bin/python tools/fidelity_attribution.py --policy CKPT --seeds 0,1,2 \\
        --variants synth,gt_noise:0.5,gt_noise:2,gt_noise:8 --out sigma.jsonl
    .venv/bin/python tools/fidelity_attribution.py --summarize --out sigma.jsonl --plot sigma.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

VARIANTS = ("synth", "wristGT", "baseGT", "stateGT", "reg_arm", "reg_bg", "reg_obj", "reg_bg_both", "reg_mismatch",
            "reg_fixture", "reg_table", "reg_warp", "synth_warp", "holesGT", "gt_noise", "gt_shift", "gt")


def warp_background(frame, labels, synth, q) -> tuple[np.ndarray, np.ndarray]:
    """The background pixels (not arm, not a movable object) of a real wrist frame,
    forward-warped by their depth to the wrist camera at imagined joints ``q``: rgb [H,W,3]
    and coverage mask [H,W] (z-buffered splat, one pass of gap filling)."""
    from corevla.synth.ego import background_pixels
    from corevla.synth.splat import fill_gaps, project_points
    from corevla.synth.voxels import unproject

    pts, _, _ = unproject(frame)
    keep = background_pixels(frame, labels).reshape(-1)
    c2w = np.asarray(frame.cam2world, np.float64)
    world = pts[keep] @ c2w[:3, :3].T + c2w[:3, 3]
    size = 2.0 * pts[keep, 2] / float(frame.intrinsic[0, 0])  # two source pixels: no grid of holes when the view closes in
    ec = synth.ego_cameras["wrist"]
    target = synth.arm_model.camera_pose(synth.arm_model.full_qpos(q), ec.mount)
    lay = project_points(world, frame.rgb.reshape(-1, 3)[keep], ec.intrinsic, target, ec.height, ec.width, size)
    lay = fill_gaps(lay)
    return lay.rgb, lay.mask


def noise_sigma(variant: str) -> float | None:
    """The pixel-noise sigma of a ``gt_noise[:S]`` variant (None for any other variant)."""
    if variant == "gt_noise":
        return 2.0
    if not variant.startswith("gt_noise:"):
        return None
    try:
        sigma = float(variant.split(":", 1)[1])
    except ValueError:
        sigma = float("nan")
    if not sigma > 0 or not np.isfinite(sigma):
        raise ValueError(f"{variant}: the sigma after 'gt_noise:' must be a positive number of 8-bit levels")
    return sigma


def owner_map(frame, labels, objects: list[str]) -> np.ndarray:
    """[H,W] int16 owner of each pixel of a simulator frame, in the synthesizer's convention
    (``SynthesisStats.owner``): the index into ``objects``, OWNER_ARM or OWNER_NONE."""
    from corevla.synth.exo import OWNER_ARM, OWNER_NONE

    seg = np.asarray(frame.segmentation)
    owner = np.full(seg.shape, OWNER_NONE, np.int16)
    owner[np.isin(seg, np.fromiter(labels.arm_ids, np.int64))] = OWNER_ARM
    for i, name in enumerate(objects):
        owner[seg == labels.object_ids[name]] = i
    return owner


def _mix(synth_fn, gt_fn, synth, variant: str, anchor_wrist=None, seed: int = 0, fixture_ids=()):
    """The SynthFn of one variant (see the module docstring); ``anchor_wrist``: (CameraFrame,
    SegLabels) of the anchor's wrist camera, for the warp and segmentation variants;
    ``fixture_ids``: the segmentation ids of the bins and markers."""
    from corevla.synth.exo import OWNER_ARM, OWNER_NONE
    from corevla.types import Observation

    if variant == "synth":
        return synth_fn
    if variant == "gt":
        return gt_fn
    sigma = noise_sigma(variant)
    if sigma is not None or variant == "gt_shift":
        rng = np.random.default_rng(seed)

        def perturbed(q, objects, held):
            g = gt_fn(q, objects, held)
            images = {}
            for cam, img in g.images.items():
                if sigma is not None:
                    img = np.clip(np.rint(img + rng.normal(0.0, sigma, img.shape)), 0, 255).astype(np.uint8)
                else:
                    img = np.concatenate([img[:, :1], img[:, :-1]], axis=1)
                images[cam] = img
            return Observation(images=images, state=g.state)

        return perturbed
    if variant in ("reg_warp", "synth_warp"):

        def warped(q, objects, held):
            s = synth_fn(q, objects, held)
            bg = synth.last_stats.owner["wrist"] == OWNER_NONE
            rgb, cover = warp_background(*anchor_wrist, synth, q)
            if variant == "synth_warp":
                wrist = s.images["wrist"].copy()
            else:
                g = gt_fn(q, objects, held)
                wrist = g.images["wrist"].copy()
                wrist[bg] = s.images["wrist"][bg]
            use = bg & cover
            wrist[use] = rgb[use]
            base = s if variant == "synth_warp" else g
            return Observation(images={**base.images, "wrist": wrist}, state=base.state)

        return warped

    def fn(q, objects, held):
        s, g = synth_fn(q, objects, held), gt_fn(q, objects, held)
        if variant in ("wristGT", "baseGT"):
            cam = variant[:-2]
            return Observation(images={k: g.images[k] if k == cam else s.images[k] for k in s.images}, state=s.state)
        if variant == "stateGT":
            return Observation(images=s.images, state=g.state)
        if variant == "holesGT":
            images = {}
            for cam, img in s.images.items():
                img = img.copy()
                hole = synth.last_stats.holes[cam]
                img[hole] = g.images[cam][hole]
                images[cam] = img
            return Observation(images=images, state=s.state)
        owner = synth.last_stats.owner["wrist"]
        if variant in ("reg_bg_both", "reg_mismatch", "reg_fixture", "reg_table"):
            gt_owner = owner_map(g.frames["wrist"], anchor_wrist[1], synth.objects)
            region = (owner == OWNER_NONE) & (gt_owner == OWNER_NONE) if variant != "reg_mismatch" else owner != gt_owner
            if variant in ("reg_fixture", "reg_table"):
                fixture = np.isin(g.frames["wrist"].segmentation, fixture_ids)
                region &= fixture if variant == "reg_fixture" else ~fixture
        else:
            region = {"reg_arm": owner == OWNER_ARM, "reg_bg": owner == OWNER_NONE, "reg_obj": owner >= 0}[variant]
        wrist = g.images["wrist"].copy()
        wrist[region] = s.images["wrist"][region]
        return Observation(images={**g.images, "wrist": wrist}, state=g.state)

    return fn


def common_anchors(recs: list[dict]) -> tuple[list[str], list[dict]]:
    """The variants of the records (the first record's) and the records in which every one
    of them rolled out (a SynthesisError drops an anchor)."""
    variants = list(recs[0]["variants"]) if recs else []
    return variants, [r for r in recs if all(isinstance(r["variants"].get(v), dict) for v in variants)]


def summarize(recs: list[dict]) -> str:
    """Per variant, the median / mean / p90 divergence over every anchor it rolled out; then,
    over the anchors every variant rolled out (a SynthesisError drops an anchor), the same
    split by whether a cube is held, each variant against the first one paired (smaller,
    larger, Wilcoxon signed-rank), and with ``gt`` under ``--flow-noise other``, each
    variant's median over that floor's median."""
    if not recs:
        return "no records"
    variants, common = common_anchors(recs)
    noise = {r.get("flow_noise", "same") for r in recs}
    lines = [f"{len(recs)} anchors; endpoint divergence from the GT rollout (cm), flow-noise seed: {'/'.join(sorted(noise))}"]
    for v in variants:
        d = np.array([r["variants"][v]["div_cm"] for r in recs if isinstance(r["variants"].get(v), dict)])
        if len(d):
            lines.append(f"  {v:12s} n={len(d):3d} median {np.median(d):6.2f} mean {d.mean():6.2f} "
                         f"p90 {np.percentile(d, 90):6.2f}")
    if not common:
        return "\n".join(lines)
    lines.append(f"over the {len(common)} anchors every variant rolled out:")
    for tag, sub in (("all", common), ("cube held", [r for r in common if r["held"]]),
                     ("none held", [r for r in common if not r["held"]])):
        if sub:
            med = "  ".join(f"{v} {np.median([r['variants'][v]['div_cm'] for r in sub]):.2f}" for v in variants)
            lines.append(f"  {tag:9s} n={len(sub):3d} medians: {med}")
    first = np.array([r["variants"][variants[0]]["div_cm"] for r in common])
    for v in variants[1:]:
        d = np.array([r["variants"][v]["div_cm"] for r in common])
        line = f"  {v} against {variants[0]}: smaller in {int((d < first).sum())}, larger in {int((d > first).sum())}"
        if len(d) >= 6 and np.any(d != first):
            from scipy.stats import wilcoxon

            line += f", Wilcoxon p = {wilcoxon(first, d).pvalue:.3f}"
        lines.append(line)
    if "gt" in variants and noise == {"other"}:
        floor = np.median([r["variants"]["gt"]["div_cm"] for r in common])
        ratios = "  ".join(f"{v} {np.median([r['variants'][v]['div_cm'] for r in common]) / floor:.2f}"
                           for v in variants if v != "gt")
        lines.append(f"  median / the GT-vs-GT floor ({floor:.2f} cm): {ratios}")
    return "\n".join(lines)


def plot_sensitivity(recs: list[dict], path: Path) -> Path:
    """Median divergence of the ``gt_noise[:S]`` variants against sigma S, over the anchors
    every variant rolled out, each other variant's median as a horizontal line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants, common = common_anchors(recs)
    noisy = sorted((noise_sigma(v), v) for v in variants if noise_sigma(v) is not None)
    if not noisy:
        raise ValueError("--plot needs records with gt_noise or gt_noise:S variants")
    if not common:
        raise ValueError("no anchor has a rollout of every variant: nothing to plot")

    def med(v):
        return float(np.median([r["variants"][v]["div_cm"] for r in common]))

    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    ax.plot([s for s, _ in noisy], [med(v) for _, v in noisy], "o-", color="tab:blue",
            label="GT renders + Gaussian pixel noise")
    for i, v in enumerate(v for v in variants if noise_sigma(v) is None):
        ax.axhline(med(v), color=f"C{i + 1}", ls="--", lw=1.2, label=f"{v}: {med(v):.2f} cm")
    ax.set_xscale("log", base=2)
    ax.set_xticks([s for s, _ in noisy], [f"{s:g}" for s, _ in noisy])
    ax.set_xlabel("pixel-noise sigma (8-bit levels)")
    ax.set_ylabel("median endpoint divergence (cm)")
    ax.set_ylim(0, None)
    ax.set_title(f"{len(common)} anchors, flow noise {common[0].get('flow_noise', 'same')} as the GT rollout's", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", help="minivla checkpoint folder or registered name")
    ap.add_argument("--seeds", help="comma-separated benchmark seeds")
    ap.add_argument("--variants", default="synth,wristGT,baseGT,stateGT,reg_arm,reg_bg,reg_obj",
                    help=f"comma-separated, of {', '.join(VARIANTS)}, or gt_noise:S (sigma S)")
    ap.add_argument("--out", type=Path, required=True, help="JSONL to append one line per anchor to")
    ap.add_argument("--flow-noise", choices=("same", "other"), default="same",
                    help="the variants' flow-noise seed: the reference's (default) or the benchmark's synth seed")
    ap.add_argument("--summarize", action="store_true", help="only print the summary of the records in --out")
    ap.add_argument("--plot", type=Path, default=None,
                    help="with --summarize: a PNG of divergence against the gt_noise:S variants' sigma")
    args = ap.parse_args(argv)
    if args.summarize:
        if not args.out.is_file():
            ap.error(f"--summarize reads --out, and {args.out} is not a file")
        recs = [json.loads(line) for line in args.out.read_text().splitlines() if line.strip()]
        print(summarize(recs))
        if args.plot:
            try:
                print(f"wrote {plot_sensitivity(recs, args.plot)}")
            except ValueError as e:
                ap.error(str(e))
        return
    if not args.policy or not args.seeds:
        ap.error("--policy and --seeds are required (unless --summarize)")
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS and not v.startswith("gt_noise:")]
    if bad:
        ap.error(f"unknown variants {bad}; choose from {', '.join(VARIANTS)}, or gt_noise:S for pixel noise of sigma S")
    for v in variants:
        try:
            noise_sigma(v)
        except ValueError as e:
            ap.error(str(e))
    seeds = [int(s) for s in args.seeds.split(",") if s]
    if not seeds:
        ap.error("--seeds names no seed")

    import cv2
    import torch
    from tqdm import tqdm

    import bench_rollout_fidelity as rf
    import bench_synth_fidelity as sf
    from corevla.config import CoReConfig
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.imagine import imagine
    from corevla.synth import SynthesisError

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    policy = rf.load_any_policy(args.policy)
    config = dataclasses.replace(CoReConfig(), rollout_wall_s=float("inf"))
    env = LangSwitchEnv(camera_size=policy.metadata.image_size[0])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    recs: list[dict] = []
    try:
        for seed in tqdm(seeds, desc="anchors", unit="seed", file=sys.stderr):
            _, spec, a, _ = next(iter(sf.iter_anchors(env, seed, set(), capture_every=policy.metadata.executed_steps)))
            if isinstance(a, str):
                print(f"seed {seed}: no valid anchor ({a})")
                continue
            near, dist = rf.anchor_contact(a)
            if dist < config.d_prox:  # skipped as the benchmark skips it: imagination would stop at once
                a.synth.close()
                print(f"seed {seed}: anchor in contact (TCP {dist * 100:.1f} cm from {near})")
                continue
            t0 = time.perf_counter()
            emb, objects = a.emb, dict(a.scene.objects)
            gt_fn = rf.gt_observation_fn(env, emb.arm_model, a.q, objects)
            synth_fn = lambda q, o, held: a.synth.observation(q, o, held)  # noqa: E731
            fixture_ids = np.array([i for n, i in a.obs.seg_ids.items() if n.startswith(("bin_", "marker_"))], np.int64)
            seeds_of = rf.noise_seeds(spec.seed)
            noise = seeds_of["gt_a" if args.flow_noise == "same" else "synth"]

            def roll(fn, noise=noise):
                return imagine(policy, fn, emb.tcp_of, a.q, objects, spec.new.text, emb.half_extents(), config,
                               torch.Generator().manual_seed(noise), held=a.held)

            try:
                ref = roll(gt_fn, seeds_of["gt_a"])
                res = {}
                for v in variants:
                    mixed, holes = _mix(synth_fn, gt_fn, a.synth, v, (a.obs.frames["wrist"], a.labels["wrist"]), spec.seed,
                                         fixture_ids), []

                    def observe(q, o, held, mixed=mixed, holes=holes):
                        obs = mixed(q, o, held)
                        holes.append(a.synth.last_stats.hole_fraction.get("wrist", 0.0))
                        return obs

                    try:
                        r = roll(observe)
                    except SynthesisError as e:
                        res[v] = f"{type(e).__name__}: {e}"
                        continue
                    d = rf.endpoint_divergence(r, ref, emb.tcp_of)
                    res[v] = dict(div_cm=round(d * 100, 2), steps=len(r.q) - 1, stop=r.stop,
                                  wrist_holes=round(float(np.mean(holes)), 4) if not v.startswith("gt") else None)
            finally:
                a.synth.close()
            rec = dict(seed=seed, pair=spec.task, timing=spec.timing, held=a.held, flow_noise=args.flow_noise,
                       gt_steps=len(ref.q) - 1, gt_stop=ref.stop, variants=res, wall_s=round(time.perf_counter() - t0, 1),
                       policy=policy.metadata.name)
            recs.append(rec)
            print(json.dumps(rec), flush=True)
            with args.out.open("a") as f:
                f.write(json.dumps(rec) + "\n")
    finally:
        env.close()
    print(summarize(recs))


if __name__ == "__main__":
    main()
