"""Image fidelity of observation synthesis against the simulator's render of the same imagined state.

Issue 6, "Must show": masked L1 / PSNR per view and IoU of each object's silhouette, over
>= 50 imagined states on LangSwitch (paper: "Synthesized Counterfactual Continuation",
Eq. 6, and App. "Observation Synthesis Details").

Protocol (one anchor per switch episode, ``--anchors`` valid anchors, seeds scanned upward):
1. A LangSwitch pair episode (pair and timing cycle with the seed, see ``anchor_spec``) is
   driven by the scripted expert up to its switch tick, with a capture at every policy
   query (every 8 control steps) exactly as ``CoReController._query`` feeds the
   synthesizer; the frame at the switch tick is captured too and becomes the anchor
   (``set_anchor`` as in ``CoReController._imagine``).
2. The expert then continues under the new instruction (an oracle) for 15 policy ticks,
   physics only; its configurations give realistic imagined arm poses. Imagined states,
   ``--states`` per anchor at ticks spread over the 15:
   - ``arm``: the arm moved, objects at their anchor poses (static in imagination);
   - ``held``: as ``arm`` when a cube is in the gripper at the anchor: it follows the
     imagined TCP (``held=name``);
   - ``moved``: the arm moved and the objects at the poses the continuation put them in;
     when it moved none, one free cube is moved on the table (3-8 cm, up to 0.5 rad).
   A state whose arm moved the TCP less than 2 cm gets joint noise N(0, 0.15 rad).
3. Ground truth: ``set_scene_state`` of exactly that state (the held cube's pose from
   ``Synthesizer.imagined_poses``) and ``render_frames`` (SAPIEN). Synthesis never sees it.

Masks: ``all`` (every pixel) and ``changed``: pixels where the ground-truth render of the
imagined state differs from the ground-truth anchor frame of the same camera (instance
segmentation differs, or some RGB channel by more than 8/255). The wrist camera moves with
the arm, so its ``changed`` mask is almost the whole image. L1 is the mean absolute error
in 0-255 levels over the mask's pixels and channels, PSNR = 10 log10(255^2 / MSE) (capped
at 100 dB). Silhouette IoU per object and view: the synthesizer's owner map
(``Synthesizer.last_stats.owner``: which z-buffered layer each pixel shows) against the
ground-truth instance segmentation, for objects whose union has >= 10 pixels; ``moved``
objects are those displaced from the anchor (held included), ``static`` the rest.

Outputs in ``--out``: ``anchors.jsonl`` (one line per scanned seed, valid or not),
``states.jsonl`` (one line per imagined state), ``summary.json``, ``examples/*.png`` and
``synth_vs_gt.png`` (synthesized vs ground-truth frames, both views). Re-running resumes:
seeds already in ``anchors.jsonl`` are skipped (``--fresh`` starts over).

    taskset -c 1 .venv/bin/python benchmarks/bench_synth_fidelity.py --out runs/synth_fidelity \
        [--anchors 27] [--states 4] [--stop-after N] [--figure docs/img/synth_vs_gt.png]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from datetime import date
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402

CAPTURE_EVERY = 8  # control steps between policy queries (minivla's executed_steps N)
FUTURE_TICKS = 15  # the rollout cap of CoReConfig, in policy ticks
RGB_CHANGE = 8  # levels: a pixel whose RGB moved more than this counts as changed
MIN_UNION_PX = 10
PSNR_CAP = 100.0
TIMING_NAMES = ("shallow", "mid", "deep")


# ------------------------------------------------------------------ anchors
def anchor_spec(seed: int, m_a: dict[str, int]):
    """The switch episode of ``seed``: pair ``PAIRS[seed % 9]``, timing cycling every 9 seeds
    (seeds 0-26 cover the 9 pairs x 3 timings once)."""
    from corevla.envs.langswitch.pairs import PAIRS, make_spec

    pair = PAIRS[seed % len(PAIRS)].name
    timing = TIMING_NAMES[(seed // len(PAIRS)) % len(TIMING_NAMES)]
    return make_spec(seed, pair, timing, m_a)


@dataclass
class SwitchAnchor:
    """The state at the switch tick of an expert-driven pair episode, with the synthesizer
    fed as the CoRe loop feeds it."""

    spec: object  # EpisodeSpec
    emb: object  # LangSwitchEmbodiment
    synth: object  # Synthesizer, anchor set
    labels: dict
    obs: object  # Observation at the anchor (with frames)
    scene: object  # SceneState at the anchor
    q: np.ndarray  # [7] 6 joints + gripper opening
    held: str | None  # cube in the gripper at the anchor
    captures: int = 0
    drive_s: float = 0.0


def drive_to_switch(env, planner, spec, capture_every: int = CAPTURE_EVERY, on_capture=None) -> SwitchAnchor | str:
    """Drive ``spec``'s pre-switch instruction with the scripted expert to the switch tick.

    Captures at every policy query (control steps 0, N, 2N, ...) and at the switch tick,
    then sets the anchor. Returns the anchor or, for an invalid episode (paper's validity
    rules), the reason. ``on_capture(emb, obs, scene)``, if given, sees every capture too
    (a second synthesizer fed another way, ``tools/capture_resolution.py``).
    """
    from corevla.envs.langswitch.embodiment import LangSwitchEmbodiment
    from corevla.envs.langswitch.expert import ScriptedExpert
    from corevla.envs.langswitch.primitives import Primitives

    t0 = time.perf_counter()
    try:
        env.reset(spec.seed, spec.old)
    except Exception as e:  # noqa: BLE001 - invalid for every method alike
        return f"scene construction failed: {e}"
    emb = LangSwitchEmbodiment(env, Primitives(env, planner))
    expert = ScriptedExpert(env, spec.old, planner)
    state = {"synth": None, "labels": None, "n": 0}

    def capture():
        # as CoReController._query: observe with frames, make the synthesizer at the first
        # query, capture every query with the object poses at capture time
        obs = env.observe(with_frames=True)
        scene = env.scene_state()
        if state["synth"] is None:
            state["synth"] = emb.make_synthesizer(obs)
            state["labels"] = {cam: emb.seg_labels(obs.seg_ids) for cam in obs.frames}
        state["synth"].capture(obs.frames, state["labels"], {n: o for n, o in scene.objects.items()})
        state["n"] += 1
        if on_capture is not None:
            on_capture(emb, obs, scene)
        return obs, scene

    for step in range(spec.switch_tick):
        if step % capture_every == 0:
            capture()
        if env.step(next(expert)):
            _close(state["synth"])
            return "switch never fired: pre-switch task finished first"
    env.set_instruction(spec.new)
    if env.success_now:
        _close(state["synth"])
        return "post-switch goal already satisfied at switch time"
    obs, scene = capture()
    synth, labels = state["synth"], state["labels"]
    # as CoReController._imagine: flush the capture, anchor on the trace frame's frames
    synth.flush()
    synth.set_anchor(obs.frames, labels, scene.qpos, dict(scene.objects))
    q = np.concatenate([scene.qpos[:6], [env.gripper_opening()]])
    return SwitchAnchor(
        spec, emb, synth, labels, obs, scene, q, emb.prims.holding(), state["n"], time.perf_counter() - t0
    )


def _close(synth) -> None:
    if synth is not None:
        synth.close()


def anchor_info(a: SwitchAnchor) -> dict:
    s = a.spec
    return dict(
        seed=s.seed, pair=s.task, timing=s.timing, switch_tick=s.switch_tick, old=s.old.text, new=s.new.text,
        held=a.held, captures=a.captures, drive_s=round(a.drive_s, 2),
    )


# ------------------------------------------------------------------ poses / ground truth
def object_pose(name: str, m: np.ndarray):
    from transforms3d.quaternions import mat2quat

    from corevla.types import ObjectPose

    q = mat2quat(np.asarray(m[:3, :3], np.float64))
    return ObjectPose(name, np.asarray(m[:3, 3], np.float64).copy(), q / np.linalg.norm(q))


def set_and_render(env, arm_model, q: np.ndarray, poses: dict[str, np.ndarray]) -> dict:
    """Ground truth: write the imagined state (full qpos by the mimic law, object poses) and
    render both cameras with the simulator."""
    from corevla.types import SceneState

    env.set_scene_state(SceneState(arm_model.full_qpos(q), {n: object_pose(n, p) for n, p in poses.items()}))
    return env.render_frames()


def held_pose(arm_model, q: np.ndarray, q_anchor: np.ndarray, anchor_pose: np.ndarray) -> np.ndarray:
    """World pose of a cube held at the anchor when the imagined arm is at ``q`` (it keeps its
    anchor offset from the TCP, as ``Synthesizer.imagined_poses`` does)."""
    return arm_model.tcp_pose(q) @ np.linalg.inv(arm_model.tcp_pose(q_anchor)) @ anchor_pose


# ------------------------------------------------------------------ imagined states
def continuation(env, planner, spec, ticks: int = FUTURE_TICKS, every: int = CAPTURE_EVERY) -> list[dict]:
    """The oracle expert under the new instruction, physics only: (q, object poses) per tick."""
    from corevla.envs.langswitch.expert import ScriptedExpert

    expert = ScriptedExpert(env, spec.new, planner)
    out = []
    for _ in range(ticks):
        for _ in range(every):
            env.step(next(expert))
        st = env.scene_state()
        out.append(dict(q=np.concatenate([st.qpos[:6], [env.gripper_opening()]]),
                        objects={n: o.matrix() for n, o in st.objects.items()}))
    return out


def _moved(a: np.ndarray, b: np.ndarray, pos: float = 0.01, rot: float = 0.1) -> bool:
    r = a[:3, :3].T @ b[:3, :3]
    ang = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
    return bool(np.linalg.norm(a[:3, 3] - b[:3, 3]) > pos or ang > rot)


def _displace_one(poses: dict, skip: set, tcp: np.ndarray, rng: np.random.Generator) -> str | None:
    """Move one free cube on the table: 3-8 cm, yaw up to 0.5 rad, clear of cubes and the TCP."""
    from corevla.envs.langswitch import layout as L

    names = [n for n in poses if n not in skip and np.linalg.norm(poses[n][:3, 3] - tcp) > 0.06]
    if not names:
        return None
    for _ in range(100):
        n = names[int(rng.integers(len(names)))]
        m = poses[n].copy()
        ang, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.03, 0.08)
        xy = m[:2, 3] + r * np.array([np.cos(ang), np.sin(ang)])
        if not (-0.2 < xy[0] < 0.12 and abs(xy[1]) < 0.28):
            continue
        if any(np.linalg.norm(xy - poses[o][:2, 3]) < 0.06 for o in poses if o != n):
            continue
        if np.linalg.norm(np.r_[xy, L.CUBE_HALF] - tcp) < 0.06:
            continue
        yaw = rng.uniform(-0.5, 0.5)
        c, s = np.cos(yaw), np.sin(yaw)
        m[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ m[:3, :3]
        m[:2, 3], m[2, 3] = xy, L.CUBE_HALF
        poses[n] = m
        return n
    return None


def imagined_states(a: SwitchAnchor, future: list[dict], n_states: int, rng: np.random.Generator) -> list[dict]:
    """``n_states`` imagined states (see module docstring): dicts of kind, q, objects, held."""
    arm = a.emb.arm_model
    anchor_poses = {n: o.matrix() for n, o in a.scene.objects.items()}
    tcp0 = arm.tcp_pose(a.q)[:3, 3]
    ticks = np.unique(np.linspace(1, len(future), n_states).round().astype(int))
    states = []
    for k, t in enumerate(ticks):
        fut = future[t - 1]
        q = fut["q"].copy()
        if np.linalg.norm(arm.tcp_pose(q)[:3, 3] - tcp0) < 0.02:
            for _ in range(50):
                cand = q.copy()
                cand[:6] += rng.normal(0.0, 0.15, 6)
                p = arm.tcp_pose(cand)[:3, 3]
                if p[2] > 0.03 and np.linalg.norm(p - tcp0) >= 0.02:
                    q = cand
                    break
        if k % 2 == 0:
            kind, held, objects = ("held" if a.held else "arm"), a.held, {}
        else:
            kind, held = "moved", None
            objects = {n: m.copy() for n, m in fut["objects"].items()}
            if not any(_moved(objects[n], anchor_poses[n]) for n in objects):
                _displace_one(objects, {a.held} if a.held else set(), arm.tcp_pose(q)[:3, 3], rng)
        states.append(dict(kind=kind, tick=int(t), q=q, objects=objects, held=held))
    return states


# ------------------------------------------------------------------ metrics
def l1_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Mean absolute error (0-255 levels) and PSNR (dB) over the mask's pixels."""
    if not mask.any():
        return float("nan"), float("nan")
    d = a[mask].astype(np.float64) - b[mask].astype(np.float64)
    mse = float(np.mean(d * d))
    psnr = PSNR_CAP if mse <= 0 else min(PSNR_CAP, 10.0 * np.log10(255.0**2 / mse))
    return float(np.mean(np.abs(d))), float(psnr)


def changed_mask(gt, anchor_gt) -> np.ndarray:
    """Pixels whose content changed between the anchor and the imagined state (ground truth)."""
    seg = np.asarray(gt.segmentation) != np.asarray(anchor_gt.segmentation)
    rgb = np.abs(gt.rgb.astype(np.int16) - anchor_gt.rgb.astype(np.int16)).max(axis=-1) > RGB_CHANGE
    return seg | rgb


def silhouette_ious(owner: np.ndarray, seg: np.ndarray, seg_ids: dict, objects: list[str], moved: set) -> list[dict]:
    out = []
    for i, n in enumerate(objects):
        g = np.asarray(seg) == seg_ids[n]
        s = owner == i
        union = int((g | s).sum())
        if union < MIN_UNION_PX:
            continue
        out.append(dict(object=n, moved=n in moved, iou=float((g & s).sum() / union), gt_px=int(g.sum()),
                        synth_px=int(s.sum())))
    return out


def evaluate_state(a: SwitchAnchor, env, st: dict) -> tuple[dict, dict]:
    """Synthesize one imagined state and compare with the simulator's render of it."""
    syn = a.synth
    t0 = time.perf_counter()
    images = syn.synthesize(st["q"], st["objects"], st["held"])
    synth_ms = (time.perf_counter() - t0) * 1e3
    stats = syn.last_stats
    poses = syn.imagined_poses(st["q"], st["objects"], st["held"])
    moved = set(syn.displaced(poses))
    gt = set_and_render(env, a.emb.arm_model, st["q"], poses)
    arm = a.emb.arm_model
    rec = dict(
        **{k: anchor_info(a)[k] for k in ("seed", "pair", "timing")},
        kind=st["kind"], tick=st["tick"], held=st["held"], moved=sorted(moved),
        tcp_shift_m=float(np.linalg.norm(arm.tcp_pose(st["q"])[:3, 3] - arm.tcp_pose(a.q)[:3, 3])),
        synth_ms=round(synth_ms, 2), views={},
    )
    for cam, img in images.items():
        g = gt[cam]
        chg = changed_mask(g, a.obs.frames[cam])
        l1a, pa = l1_psnr(img, g.rgb, np.ones(chg.shape, bool))
        l1c, pc = l1_psnr(img, g.rgb, chg)
        rec["views"][cam] = dict(
            l1_all=l1a, psnr_all=pa, l1_changed=l1c, psnr_changed=pc, changed_frac=float(chg.mean()),
            hole_frac=float(stats.hole_fraction[cam]),
            iou=silhouette_ious(stats.owner[cam], g.segmentation, a.obs.seg_ids, syn.objects, moved),
        )
    return rec, dict(synth=images, gt={c: f.rgb for c, f in gt.items()})


# ------------------------------------------------------------------ summary
def _pct(v: list[float]) -> dict:
    v = np.asarray([x for x in v if np.isfinite(x)], np.float64)
    if not len(v):
        return dict(n=0, median=None, p10=None, p90=None)
    return dict(n=int(len(v)), median=float(np.median(v)), p10=float(np.percentile(v, 10)),
                p90=float(np.percentile(v, 90)))


METRICS = (
    ("l1_all", "L1 whole image (/255)"),
    ("psnr_all", "PSNR whole image (dB)"),
    ("l1_changed", "L1 changed region (/255)"),
    ("psnr_changed", "PSNR changed region (dB)"),
    ("iou_moved", "IoU moved objects"),
    ("iou_static", "IoU static objects"),
)


def summarize(records: list[dict]) -> dict:
    views = sorted({c for r in records for c in r["views"]})
    out = {}
    for cam in views:
        vs = [r["views"][cam] for r in records if cam in r["views"]]
        row = {k: _pct([v[k] for v in vs]) for k in ("l1_all", "psnr_all", "l1_changed", "psnr_changed")}
        row["iou_moved"] = _pct([i["iou"] for v in vs for i in v["iou"] if i["moved"]])
        row["iou_static"] = _pct([i["iou"] for v in vs for i in v["iou"] if not i["moved"]])
        row["changed_frac"] = _pct([v["changed_frac"] for v in vs])
        row["by_kind"] = {
            kind: dict(n=sum(1 for r in records if r["kind"] == kind),
                       psnr_changed=_pct([r["views"][cam]["psnr_changed"] for r in records if r["kind"] == kind])["median"],
                       iou_moved=_pct([i["iou"] for r in records if r["kind"] == kind
                                       for i in r["views"][cam]["iou"] if i["moved"]])["median"])
            for kind in ("arm", "held", "moved")
        }
        out[cam] = row
    return out


def format_table(summary: dict, n_states: int, n_anchors: int) -> str:
    lines = [f"{n_states} imagined states from {n_anchors} anchors (median / p10 / p90)", ""]
    head = f"{'metric':28s}" + "".join(f"{cam:>30s}" for cam in summary)
    lines += [head, "-" * len(head)]
    for key, label in METRICS:
        cells = []
        for cam in summary:
            s = summary[cam][key]
            cells.append("n/a" if s["median"] is None else f"{s['median']:.3g} / {s['p10']:.3g} / {s['p90']:.3g} (n={s['n']})")
        lines.append(f"{label:28s}" + "".join(f"{c:>30s}" for c in cells))
    chg = " ".join(f"{cam} {summary[cam]['changed_frac']['median']:.2f}" for cam in summary)
    lines.append(f"changed-region fraction (median): {chg}")
    for cam in summary:
        bk = summary[cam]["by_kind"]
        parts = [f"{k}: n={v['n']} PSNR-changed {v['psnr_changed'] if v['psnr_changed'] is None else round(v['psnr_changed'], 1)}"
                 f" IoU-moved {v['iou_moved'] if v['iou_moved'] is None else round(v['iou_moved'], 3)}"
                 for k, v in bk.items() if v["n"]]
        lines.append(f"{cam} by kind (medians): " + "; ".join(parts))
    return "\n".join(lines)


# ------------------------------------------------------------------ pictures
def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    bar = np.full((14, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def example_strip(images: dict, title: str, cams=("base", "wrist")) -> np.ndarray:
    """One row: synthesized | ground truth, for each camera, with a caption."""
    tiles = []
    for cam in cams:
        tiles += [_label(images["synth"][cam], f"{cam}: synthesized"), _label(images["gt"][cam], f"{cam}: simulator")]
    gap = np.full((tiles[0].shape[0], 3, 3), 255, np.uint8)
    row = np.concatenate(sum(([t, gap] for t in tiles), [])[:-1], axis=1)
    return _label(row, title)


def figure(strips: list[np.ndarray]) -> np.ndarray:
    w = max(s.shape[1] for s in strips)
    rows = [np.pad(s, ((0, 4), (0, w - s.shape[1]), (0, 0)), constant_values=255) for s in strips]
    return np.concatenate(rows, axis=0)


def pick_examples(paths: list[Path], n: int) -> list[Path]:
    """Up to ``n`` example strips, taking the kinds in turn (moved, held, arm), lowest seeds first."""
    by_kind = {k: [p for p in paths if p.stem.endswith("_" + k)] for k in ("moved", "held", "arm")}
    out: list[Path] = []
    while len(out) < n and any(by_kind.values()):
        for k in ("moved", "held", "arm"):
            if by_kind[k] and len(out) < n:
                out.append(by_kind[k].pop(0))
    return sorted(out)


def write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write {path}")


# ------------------------------------------------------------------ driver
def _read_jsonl(p: Path) -> list[dict]:
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []


def _append(p: Path, rec: dict) -> None:
    with p.open("a") as f:
        f.write(json.dumps(rec) + "\n")


def iter_anchors(env, seed_start: int, seen: set[int], capture_every: int = CAPTURE_EVERY, on_capture=None):
    """Walk seeds from ``seed_start``, skipping ``seen``: yields (seed, spec, anchor, planner),
    the anchor a :class:`SwitchAnchor` at the switch or the reason string it is invalid.
    The caller closes each anchor's synthesizer; the planner is built on the first reset."""
    from corevla.envs.langswitch.pairs import load_min_completion
    from corevla.envs.langswitch.planner import Planner

    m_a = load_min_completion("expert")
    planner, seed = None, seed_start
    while True:
        if seed not in seen:
            spec = anchor_spec(seed, m_a)
            if planner is None:
                env.reset(spec.seed, spec.old)
                planner = Planner(env)
            yield seed, spec, drive_to_switch(env, planner, spec, capture_every, on_capture), planner
        seed += 1


def run(out: Path, anchors: int, n_states: int, seed_start: int = 0, stop_after: int | None = None,
        figure_states: int = 4, fresh: bool = False, camera_size: int = 128, quiet: bool = False) -> dict:
    """Run (or resume) the benchmark into ``out``; returns the summary dict."""
    import cv2
    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from corevla.envs.langswitch.env import LangSwitchEnv

    if anchors < 1 or n_states < 1:
        raise ValueError(f"need at least one anchor and one state per anchor, got {anchors} and {n_states}")
    out.mkdir(parents=True, exist_ok=True)
    a_path, s_path = out / "anchors.jsonl", out / "states.jsonl"
    if fresh:
        for p in (a_path, s_path):
            p.unlink(missing_ok=True)
        for p in (out / "examples").glob("*.png"):
            p.unlink()
    done = _read_jsonl(a_path)
    seen = {r["seed"] for r in done}
    valid = sum(1 for r in done if r["valid"])
    env = LangSwitchEnv(camera_size=camera_size)
    new = 0
    bar = tqdm(total=anchors, initial=min(valid, anchors), desc="anchors", unit="anchor", disable=quiet)
    try:
        todo = iter_anchors(env, seed_start, seen) if valid < anchors else ()
        for seed, spec, a, planner in todo:
            if isinstance(a, str):
                _append(a_path, dict(seed=seed, pair=spec.task, timing=spec.timing, valid=False, reason=a))
                continue
            rng = np.random.default_rng([seed, 0x5F1D])
            try:
                states = imagined_states(a, continuation(env, planner, spec), n_states, rng)
                recs = []
                for k, st in enumerate(states):
                    rec, imgs = evaluate_state(a, env, st)
                    recs.append(rec)
                    if k in (0, 1):  # the first state of each kind per anchor, for the picture
                        title = f"seed {seed} {spec.task}/{spec.timing}: {rec['kind']}, tick {rec['tick']}, " \
                                f"moved {','.join(rec['moved']) or '-'}"
                        write_png(out / "examples" / f"seed{seed:04d}_state{k}_{rec['kind']}.png",
                                  example_strip(imgs, title))
            finally:
                a.synth.close()
            for rec in recs:
                _append(s_path, rec)
            _append(a_path, dict(anchor_info(a), valid=True, states=len(recs)))
            valid, new = valid + 1, new + 1
            bar.update(1)
            if valid >= anchors or (stop_after is not None and new >= stop_after):
                break
    finally:
        bar.close()
        env.close()
    records = _read_jsonl(s_path)
    n_anchors = sum(1 for r in _read_jsonl(a_path) if r["valid"])
    summary = dict(
        states=len(records), anchors=n_anchors, complete=n_anchors >= anchors,
        invalid=[r for r in _read_jsonl(a_path) if not r["valid"]],
        views=summarize(records) if records else {},
        date=str(date.today()), machine=f"{platform.node()} {platform.machine()} {os.cpu_count()} cores",
        camera_size=camera_size,
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    strips = pick_examples(sorted((out / "examples").glob("*.png")), figure_states)
    if strips:
        fig = figure([cv2.imread(str(p))[..., ::-1] for p in strips])
        write_png(out / "synth_vs_gt.png", fig)
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder (JSON, PNG); resumed if it exists")
    ap.add_argument("--anchors", type=int, default=27, help="valid switch-episode anchors (default 27)")
    ap.add_argument("--states", type=int, default=4, help="imagined states per anchor (default 4)")
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--stop-after", type=int, default=None, help="stop after this many new anchors (chunked runs)")
    ap.add_argument("--figure-states", type=int, default=4, help="rows of the side-by-side picture")
    ap.add_argument("--figure", type=Path, default=None, help="also copy the picture here (e.g. docs/img/synth_vs_gt.png)")
    ap.add_argument("--fresh", action="store_true", help="discard earlier results in --out")
    args = ap.parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        ap.error(f"--out {args.out} exists and is not a folder")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    t0 = time.perf_counter()
    s = run(args.out, args.anchors, args.states, args.seed_start, args.stop_after, args.figure_states, args.fresh)
    if not s["views"]:
        print("no states evaluated yet")
        return 1
    print(format_table(s["views"], s["states"], s["anchors"]))
    print(f"{len(s['invalid'])} invalid seeds skipped; wall {time.perf_counter() - t0:.0f} s this run; "
          f"{'complete' if s['complete'] else 'INCOMPLETE: rerun to resume'}; JSON in {args.out / 'summary.json'}")
    if args.figure is not None and (args.out / "synth_vs_gt.png").exists():
        import shutil

        args.figure.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.out / "synth_vs_gt.png", args.figure)
        print(f"picture: {args.out / 'synth_vs_gt.png'} -> {args.figure} ({args.figure.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
