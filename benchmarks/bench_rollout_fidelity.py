"""Rollout fidelity: endpoint TCP divergence of imagined rollouts, synthesized vs ground-truth renders.

The paper's ablation "Fidelity of Synthesized Counterfactual Rollouts" (App. "Fidelity of
Synthesized Rollouts"; metric "Endpoint TCP divergence" in "Evaluation Metrics"). At every
anchor, independent closed-loop rollouts of the frozen policy under the new instruction,
all through ``corevla.imagine.imagine`` (Eq. 6: FK integration of the chunk's executed
prefix, the same contact threshold d_prox and rollout cap):

- ``synth``: observations synthesized by the CoRe synthesizer (``Synthesizer.observation``);
- ``gt_a``, ``gt_b``: observations rendered by the simulator for the same imagined state
  (``set_scene_state`` + ``render_frames``, proprioception read back from the simulator);
- ``synth_paired`` (unless ``--no-paired``): synthesized, with ``gt_a``'s noise seed: the
  divergence due to the observations alone, without the policy's sampling variability.

Endpoint divergence of two rollouts: their per-control-step configurations are aligned up
to the shorter length and the distance is taken between the FK TCP positions at the last
aligned step. Reported: synth-vs-GT (``synth`` vs ``gt_a``), the GT-vs-GT floor
(``gt_a`` vs ``gt_b``, different noise seeds) over all anchors and over only the anchors
whose synthesized rollout exists (a synthesis error drops an anchor from synth-vs-GT
alone), and the ratios of the medians, the same-anchor one with a paired bootstrap 95 %
interval over anchors (``bootstrap_ratio_ci``), and both medians split by how the
synthesized and the first GT rollout stopped. The issue's goal: median below 2 cm and
within 1.5x of the floor on the same anchors.

Anchors: the state at the switch tick of LangSwitch pair episodes driven by the scripted
expert before the switch (pairs and timings cycle with the seed; expert M_A for the switch
tick), with the synthesizer fed a capture at every policy query as the CoRe loop does
(shared with ``bench_synth_fidelity.py``). An anchor whose TCP is already within d_prox of
a cube is skipped (imagination would stop at once; CoRe's own anchors
require gripper clearance). A cube in the gripper at the anchor is ``held``
in every rollout: it follows the imagined TCP and is not a contact target. The rollout
wall-clock cap is disabled (simulator renders are slower than synthesis; a wall cap would
truncate the GT rollouts only); everything else is ``CoReConfig()``.

Outputs in ``--out``: ``anchors.jsonl`` (one line per scanned seed, resumable),
``summary.json``. ``--policy`` takes a registered name (``minivla`` once its weights ship,
``minivla-untrained`` for a smoke test), a minivla checkpoint folder or ``.safetensors``
file, or anything ``corevla.policy.registry.load_policy`` accepts.

    taskset -c 1 .venv/bin/python benchmarks/bench_rollout_fidelity.py --policy minivla \
        --out runs/rollout_fidelity [--anchors 54] [--stop-after N]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from datetime import date
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402

import bench_synth_fidelity as sf  # noqa: E402

NOISE_OFFSET = 1_000_000  # as the CoRe loop: policy noise keyed by 10^6 + the episode seed
ROLLOUTS = ("synth", "gt_a", "gt_b")
BOOTSTRAP_DRAWS = 2000
BOOTSTRAP_SEED = 0


def bootstrap_ratio_ci(synth: np.ndarray, floor: np.ndarray, draws: int = BOOTSTRAP_DRAWS,
                       seed: int = BOOTSTRAP_SEED, level: float = 0.95) -> tuple[float, float] | None:
    """Percentile bootstrap interval of median(synth) / median(floor), resampling anchors.

    ``synth`` and ``floor`` are per-anchor divergences on the same anchors (paired): each
    draw takes one multiset of anchors for both, so the interval reflects which anchors a
    median over ~100 of them happens to see. None with fewer than 2 anchors.
    """
    synth, floor = np.asarray(synth, np.float64), np.asarray(floor, np.float64)
    if synth.shape != floor.shape or synth.ndim != 1:
        raise ValueError(f"bootstrap_ratio_ci needs paired 1-D arrays, got {synth.shape} and {floor.shape}")
    if len(synth) < 2:
        return None
    idx = np.random.default_rng(seed).integers(0, len(synth), size=(draws, len(synth)))
    num, den = np.median(synth[idx], axis=1), np.median(floor[idx], axis=1)
    r = num[den > 0] / den[den > 0]
    a = (1.0 - level) / 2
    return float(np.quantile(r, a)), float(np.quantile(r, 1 - a))


def noise_seeds(seed: int) -> dict[str, int]:
    """The flow-noise seed of each rollout at the anchor of episode ``seed``."""
    base = (NOISE_OFFSET + int(seed)) * 4
    return {"synth": base, "gt_a": base + 1, "gt_b": base + 2, "synth_paired": base + 1}


def anchor_contact(a: sf.SwitchAnchor) -> tuple[str | None, float]:
    """The object nearest the TCP at the anchor and its surface distance (m); an anchor
    closer than d_prox is skipped, since imagination would stop at once."""
    from corevla.imagine import nearest_object

    return nearest_object(a.emb.tcp_of(a.q), dict(a.scene.objects), a.emb.half_extents(), a.held)


def load_any_policy(name_or_ckpt: str, seed: int = 0):
    """A registered policy name, a minivla checkpoint (folder or .safetensors), or a registry spec."""
    from corevla.policy.registry import load_policy

    p = Path(name_or_ckpt)
    if p.exists() and (p.suffix == ".safetensors" or (p / "model.safetensors").is_file()):
        return load_policy("minivla", ckpt=p, seed=seed)
    return load_policy(name_or_ckpt)


def untrained_minivla(arm_std: float = 0.05, seed: int = 0):
    """Smoke-test policy: minivla with random weights whose outputs are scaled to small joint
    offsets (arm target std ``arm_std`` rad, gripper 0.4 +- 0.2), so that a rollout stays in
    the part of the scene the captures observed. Not a fidelity figure: its actions barely
    depend on the images. Use as ``--policy benchmarks/bench_rollout_fidelity.py:untrained_minivla``."""
    from corevla.policy.minivla.normalization import Normalizer
    from corevla.policy.minivla.policy import MiniVLAPolicy

    base = MiniVLAPolicy.untrained(seed=int(seed))
    n, r = base.normalizer, base.normalizer.relative_dims
    mean, std = n.target_mean.clone(), n.target_std.clone()
    std[:r], mean[r:], std[r:] = float(arm_std), 0.4, 0.2
    stats = {k: getattr(n, k) for k in ("state_mean", "state_std", "action_mean", "action_std")}
    norm = Normalizer(r, target_mean=mean, target_std=std, **stats)
    return MiniVLAPolicy(base.cfg, base.model, norm, name=f"minivla@untrained-scaled{arm_std:g}", seed=int(seed))


def gt_observation_fn(env, arm_model, q_anchor: np.ndarray, anchor_objects: dict):
    """SynthFn of the ground-truth rollouts: the simulator renders the imagined state (a cube
    held at the anchor keeps its anchor offset from the TCP, as in synthesis)."""
    from corevla.types import Observation

    anchor_m = {n: o.matrix() for n, o in anchor_objects.items()}

    def fn(q, objects, held):
        poses = {n: o.matrix() for n, o in objects.items()}
        if held is not None:
            poses[held] = sf.held_pose(arm_model, q, q_anchor, anchor_m[held])
        frames = sf.set_and_render(env, arm_model, q, poses)
        return Observation(images={k: f.rgb for k, f in frames.items()}, state=env.proprio(), frames=frames)

    return fn


def endpoint_divergence(ra, rb, tcp_of) -> float:
    """Paper, "Endpoint TCP divergence": TCP distance at the last step both rollouts reach."""
    n = min(len(ra.q), len(rb.q))
    return float(np.linalg.norm(tcp_of(ra.q[n - 1]) - tcp_of(rb.q[n - 1])))


def _rollout_rec(r) -> dict:
    return dict(steps=len(r.q) - 1, ticks=r.ticks, stop=r.stop, contact=r.contact,
                synth_s=round(r.synth_s, 3), policy_s=round(r.policy_s, 3))


def run_anchor(a: sf.SwitchAnchor, env, policy, config, paired: bool = True) -> dict:
    """The three (four) rollouts from one anchor and their endpoint divergences."""
    import torch

    from corevla.imagine import imagine
    from corevla.synth import SynthesisError

    emb, prompt = a.emb, a.spec.new.text
    objects, half = dict(a.scene.objects), emb.half_extents()
    noise = noise_seeds(a.spec.seed)
    fns = {
        "synth": lambda q, objs, held: a.synth.observation(q, objs, held),  # as CoReController._synth_fn
        "gt": gt_observation_fn(env, emb.arm_model, a.q, objects),
    }
    rec = dict(sf.anchor_info(a), valid=True, prompt=prompt, noise=noise, rollouts={}, errors={})
    out = {}
    for name in ROLLOUTS + (("synth_paired",) if paired else ()):
        fn = fns["gt" if name.startswith("gt") else "synth"]
        gen = torch.Generator().manual_seed(noise[name])
        t0 = time.perf_counter()
        try:
            r = imagine(policy, fn, emb.tcp_of, a.q, objects, prompt, half, config, gen, held=a.held)
        except SynthesisError as e:  # a synthesis failure aborts that rollout (paper, Failure handling)
            rec["errors"][name] = f"{type(e).__name__}: {e}"
            continue
        out[name] = r
        rec["rollouts"][name] = dict(_rollout_rec(r), wall_s=round(time.perf_counter() - t0, 2))
    tcp = emb.tcp_of
    div = {}
    if "synth" in out and "gt_a" in out:
        div["synth_vs_gt"] = endpoint_divergence(out["synth"], out["gt_a"], tcp)
    if "synth" in out and "gt_b" in out:
        div["synth_vs_gt_b"] = endpoint_divergence(out["synth"], out["gt_b"], tcp)
    if "gt_a" in out and "gt_b" in out:
        div["gt_vs_gt"] = endpoint_divergence(out["gt_a"], out["gt_b"], tcp)
    if "synth_paired" in out and "gt_a" in out:
        div["synth_vs_gt_same_noise"] = endpoint_divergence(out["synth_paired"], out["gt_a"], tcp)
    rec["divergence_m"] = div
    return rec


def summarize(records: list[dict]) -> dict:
    valid = [r for r in records if r["valid"]]

    def stat(key, recs=valid):
        v = np.array([r["divergence_m"][key] for r in recs if key in r["divergence_m"]], np.float64)
        if not len(v):
            return dict(n=0, median_cm=None, p90_cm=None, mean_cm=None)
        return dict(n=int(len(v)), median_cm=float(np.median(v) * 100), p90_cm=float(np.percentile(v, 90) * 100),
                    mean_cm=float(v.mean() * 100))

    keys = ("synth_vs_gt", "gt_vs_gt", "synth_vs_gt_b", "synth_vs_gt_same_noise")
    s = {k: stat(k) for k in keys}
    # the floor over only the anchors whose synthesized rollout exists (a synthesis error
    # drops an anchor from synth-vs-GT but not from GT-vs-GT)
    synthesized = [r for r in valid if "synth_vs_gt" in r["divergence_m"]]
    s["gt_vs_gt_synth_anchors"] = stat("gt_vs_gt", synthesized)
    med_s, med_f = s["synth_vs_gt"]["median_cm"], s["gt_vs_gt"]["median_cm"]
    ratio = None if med_s is None or not med_f else med_s / med_f
    med_fp = s["gt_vs_gt_synth_anchors"]["median_cm"]
    ratio_paired = None if med_s is None or not med_fp else med_s / med_fp
    ci = bootstrap_ratio_ci(np.array([r["divergence_m"]["synth_vs_gt"] for r in synthesized]),
                            np.array([r["divergence_m"]["gt_vs_gt"] for r in synthesized]))
    stops = {}
    for r in valid:
        for name, ro in r["rollouts"].items():
            stops.setdefault(name, {}).setdefault(ro["stop"], 0)
            stops[name][ro["stop"]] += 1
    steps = {name: float(np.median([r["rollouts"][name]["steps"] for r in valid if name in r["rollouts"]]))
             for name in stops}
    by_stop: dict[str, list[dict]] = {}
    for r in synthesized:
        ro = r["rollouts"]
        by_stop.setdefault(f"synth {ro['synth']['stop']}, GT {ro['gt_a']['stop']}", []).append(r)
    stop_pairs = {k: dict(anchors=len(v), held=sum(1 for r in v if r.get("held")),
                          synth_median_cm=stat("synth_vs_gt", v)["median_cm"],
                          floor_median_cm=stat("gt_vs_gt", v)["median_cm"])
                  for k, v in sorted(by_stop.items())}
    # a cube held at the anchor (session 53: the synthesized wrist table moves these rollouts most)
    by_held = {}
    for tag, recs in (("cube held", [r for r in synthesized if r.get("held")]),
                      ("none held", [r for r in synthesized if not r.get("held")])):
        med_sh, med_fh = stat("synth_vs_gt", recs)["median_cm"], stat("gt_vs_gt", recs)["median_cm"]
        by_held[tag] = dict(anchors=len(recs), synth_median_cm=med_sh, floor_median_cm=med_fh,
                            ratio=None if med_sh is None or not med_fh else med_sh / med_fh)
    errors = sum(1 for r in valid if r["errors"])
    goal = None if med_s is None or ratio_paired is None else bool(med_s < 2.0 and ratio_paired <= 1.5)
    return dict(anchors=len(valid), divergence=s, median_ratio_synth_to_floor=ratio,
                median_ratio_synth_to_floor_same_anchors=ratio_paired,
                median_ratio_same_anchors_ci95=None if ci is None else list(ci), stops=stops,
                by_stop=stop_pairs, by_held=by_held,
                median_steps=steps, anchors_with_synthesis_errors=errors, goal_met=goal)


def format_summary(s: dict, policy_name: str) -> str:
    lines = [f"policy {policy_name}: endpoint TCP divergence over {s['anchors']} anchors", ""]
    lines.append(f"{'pair':34s}{'n':>5s}{'median cm':>12s}{'p90 cm':>10s}")
    names = {"synth_vs_gt": "synth vs GT", "gt_vs_gt": "GT vs GT (floor)", "synth_vs_gt_b": "synth vs GT (2nd GT)",
             "synth_vs_gt_same_noise": "synth vs GT, same noise seed",
             "gt_vs_gt_synth_anchors": "GT vs GT on synth's anchors"}
    for k, label in names.items():
        d = s["divergence"][k]
        if d["n"]:
            lines.append(f"{label:34s}{d['n']:5d}{d['median_cm']:12.2f}{d['p90_cm']:10.2f}")
        else:
            lines.append(f"{label:34s}{0:5d}{'n/a':>12s}{'n/a':>10s}  (no anchor with both rollouts)")
    r = s["median_ratio_synth_to_floor"]
    rp = s["median_ratio_synth_to_floor_same_anchors"]
    lines.append(f"median ratio synth/floor: {'n/a' if r is None else f'{r:.2f}'}  "
                 f"(goal: median < 2 cm and ratio <= 1.5: {s['goal_met']}); "
                 f"on the same anchors: {'n/a' if rp is None else f'{rp:.2f}'}")
    ci = s.get("median_ratio_same_anchors_ci95")
    if ci:
        lines.append(f"same-anchor ratio, 95 % bootstrap interval over anchors ({BOOTSTRAP_DRAWS} draws, "
                     f"seed {BOOTSTRAP_SEED}): {ci[0]:.2f} to {ci[1]:.2f}")
    if s.get("by_stop"):
        lines.append("by how the synthesized and the first GT rollout stopped (anchors, of them with a cube held): "
                     "synth-vs-GT median / floor median, cm")
        for k, d in s["by_stop"].items():
            lines.append(f"  {k:28s}{d['anchors']:5d} ({d['held']} held)  {d['synth_median_cm']:.2f} / "
                         f"{d['floor_median_cm']:.2f}")
    for k, d in (s.get("by_held") or {}).items():
        if d["anchors"] and d["ratio"] is not None:
            lines.append(f"{k} at the anchor: {d['anchors']} anchors, synth-vs-GT median {d['synth_median_cm']:.2f} cm, "
                         f"floor {d['floor_median_cm']:.2f} cm, ratio {d['ratio']:.2f}")
    lines.append(f"stops: {s['stops']}; median control steps: {s['median_steps']}; "
                 f"anchors with a synthesis error: {s['anchors_with_synthesis_errors']}")
    return "\n".join(lines)


def run(out: Path, policy_name: str, anchors: int, seed_start: int = 0, stop_after: int | None = None,
        paired: bool = True, fresh: bool = False, quiet: bool = False, max_hole_fraction: float | None = None) -> dict:
    import cv2
    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from corevla.config import CoReConfig
    from corevla.envs.langswitch.env import LangSwitchEnv

    if anchors < 1:
        raise ValueError(f"need at least one anchor, got --anchors {anchors}")
    policy = load_any_policy(policy_name)
    meta = policy.metadata
    if tuple(meta.image_keys) != ("base", "wrist") and set(meta.image_keys) != {"base", "wrist"}:
        raise ValueError(f"policy {meta.name} wants cameras {meta.image_keys}; LangSwitch has base and wrist")
    h, w = meta.image_size
    if h != w:
        raise ValueError(f"policy {meta.name} wants {h}x{w} images; LangSwitch renders square cameras")
    config = dataclasses.replace(CoReConfig(), rollout_wall_s=float("inf"))
    out.mkdir(parents=True, exist_ok=True)
    a_path = out / "anchors.jsonl"
    if fresh:
        a_path.unlink(missing_ok=True)
    done = sf._read_jsonl(a_path)
    if done and done[0].get("policy") not in (None, meta.name):
        raise ValueError(f"{a_path} holds results of policy {done[0].get('policy')}, not {meta.name}: "
                         "use another --out or --fresh")
    seen = {r["seed"] for r in done}
    valid = sum(1 for r in done if r["valid"])
    env = LangSwitchEnv(camera_size=h)
    new = 0
    bar = tqdm(total=anchors, initial=min(valid, anchors), desc="anchors", unit="anchor", disable=quiet)
    try:
        todo = sf.iter_anchors(env, seed_start, seen, capture_every=meta.executed_steps) if valid < anchors else ()
        for seed, spec, a, _ in todo:
            if isinstance(a, str):
                sf._append(a_path, dict(seed=seed, pair=spec.task, timing=spec.timing, valid=False, reason=a,
                                        policy=meta.name))
                continue
            near, dist = anchor_contact(a)
            if dist < config.d_prox:  # imagination would stop at once: nothing to compare
                a.synth.close()
                sf._append(a_path, dict(sf.anchor_info(a), valid=False, policy=meta.name,
                                        reason=f"anchor in contact: TCP {dist * 100:.1f} cm from {near} (< d_prox)"))
                continue
            if max_hole_fraction is not None:
                a.synth.max_hole_fraction = max_hole_fraction
            try:
                rec = run_anchor(a, env, policy, config, paired)
            finally:
                a.synth.close()
            rec["policy"] = meta.name
            sf._append(a_path, rec)
            valid, new = valid + 1, new + 1
            bar.update(1)
            if valid >= anchors or (stop_after is not None and new >= stop_after):
                break
    finally:
        bar.close()
        env.close()
    records = sf._read_jsonl(a_path)
    s = summarize(records)
    s.update(policy=meta.name, complete=s["anchors"] >= anchors, invalid=[r for r in records if not r["valid"]],
             config=config.to_dict() | {"rollout_wall_s": "inf"},
             max_hole_fraction=max_hole_fraction, date=str(date.today()),
             machine=f"{platform.node()} {platform.machine()} {os.cpu_count()} cores")
    (out / "summary.json").write_text(json.dumps(s, indent=1))
    return s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="NAME_OR_CKPT: minivla, minivla-untrained, a checkpoint, ...")
    ap.add_argument("--out", type=Path, required=True, help="output folder; resumed if it exists")
    ap.add_argument("--anchors", type=int, default=54, help="valid anchors (default 54: 9 pairs x 3 timings x 2)")
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--stop-after", type=int, default=None, help="stop after this many new anchors (chunked runs)")
    ap.add_argument("--no-paired", action="store_true", help="skip the same-noise synthesized rollout")
    ap.add_argument("--fresh", action="store_true", help="discard earlier results in --out")
    ap.add_argument("--max-hole-fraction", type=float, default=None,
                    help="the synthesizer's SynthesisError threshold on unobserved area (default: its own, 0.5); "
                         "a diagnostic: how rollouts fare when more inpainting is allowed")
    args = ap.parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        ap.error(f"--out {args.out} exists and is not a folder")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    t0 = time.perf_counter()
    s = run(args.out, args.policy, args.anchors, args.seed_start, args.stop_after, not args.no_paired, args.fresh,
            max_hole_fraction=args.max_hole_fraction)
    if "untrained" in s["policy"]:
        print("NOTE: untrained policy (random weights): a smoke test of the pipeline, not a fidelity figure")
    print(format_summary(s, s["policy"]))
    print(f"{len(s['invalid'])} invalid seeds skipped; wall {time.perf_counter() - t0:.0f} s this run; "
          f"{'complete' if s['complete'] else 'INCOMPLETE: rerun to resume'}; JSON in {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
