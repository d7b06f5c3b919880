"""Speed of observation synthesis per imagined tick (both views), on one core.

Targets (issue 6): both views at 128x128 in <= 20 ms, at 224x224 in <= 40 ms.
Builds the analytic toy tabletop (corevla.synth.toyscene; or, with --scene langswitch,
LangSwitch frames rendered by SAPIEN), captures frames from several arm poses, sets an
anchor, then times ``Synthesizer.synthesize`` over a sequence of imagined states (arm
moving, one object displaced, one object held every other tick). Prints the median and
90th percentile per resolution (CPU time of this process and wall time) and a per-stage
breakdown. The anchor includes the wrist frame, as in the CoRe loop. ``--anchor-layer``
times the default synthesizer (``off``), one with the wrist view's optional anchor layer
(``on``, ``corevla.synth.ego.AnchorLayer``), or both side by side (``both``, the default).
``--raster both`` times the arm's compiled rasteriser and the numpy reference it replaced
on the same synthesizer, alternating tick by tick, and prints their ratio (this host's
speed drifts by a third between runs, so only a paired ratio compares them).

    taskset -c 1 .venv/bin/python benchmarks/bench_synth.py [--ticks 40] [--res 128 224] [--scene toy|langswitch]
        [--anchor-layer on|off|both] [--raster numba|numpy|both]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402

from corevla.synth import EgoCamera, HeldObject, Synthesizer  # noqa: E402
from corevla.synth.arm import MANISKILL_HAND_CAMERA, ArmModel, ArmRenderer  # noqa: E402
from corevla.synth.toyscene import ToyScene, look_at, pinhole  # noqa: E402


def build(res: int, arm: ArmModel, seed: int = 0, layer: bool = False):
    scene = ToyScene(ArmRenderer(arm), {"cube": (0.05, 0.05, 0.05), "block": (0.08, 0.04, 0.04)}, seed=seed)
    poses = {"cube": scene.resting_pose("cube", 0.45, 0.1, 0.3), "block": scene.resting_pose("block", 0.4, -0.15, -0.2)}
    kx, cx = pinhole(res, res, np.deg2rad(60)), look_at([1.1, 0.5, 0.65], [0.35, 0.0, 0.05])
    kw = pinhole(res, res, np.pi / 2)
    syn = Synthesizer(["cube", "block"], ["base"], {"hand": EgoCamera(MANISKILL_HAND_CAMERA, kw, res, res)}, arm=arm,
                      ego_anchor_layer=layer)
    lab = scene.labels()
    rng = np.random.default_rng(seed)
    q0 = np.array([0, 0.22, -1.23, 0, 1.01, 0, 0.0])
    for q in [q0] + [q0 + np.r_[rng.normal(0, 0.25, 6), 0] for _ in range(8)]:
        fr = {
            "base": scene.render(q, poses, kx, cx, res, res),
            "hand": scene.render(q, poses, kw, arm.camera_pose(q, MANISKILL_HAND_CAMERA), res, res),
        }
        syn.capture(fr, {"base": lab, "hand": lab}, poses)
    syn.flush()
    anchor = {"base": scene.render(q0, poses, kx, cx, res, res),
              "hand": scene.render(q0, poses, kw, arm.camera_pose(q0, MANISKILL_HAND_CAMERA), res, res)}
    syn.set_anchor(anchor, {"base": lab, "hand": lab}, q0, poses)
    return syn, scene, poses, q0


def build_langswitch(res: int, arm_unused=None, seed: int = 0, layer: bool = False):
    """The same protocol on LangSwitch frames (SAPIEN renders), when the simulator is set up."""

    import torch

    from corevla.envs.langswitch import layout as L
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.synth import SegLabels
    from corevla.types import SceneState

    env = LangSwitchEnv(camera_size=res)
    env.reset(seed=seed)
    base = np.eye(4)
    base[0, 3] = L.ROBOT_BASE_X
    arm = ArmModel(base_pose=base)
    st0 = env.scene_state()
    colors = list(st0.objects)
    lab = SegLabels.from_seg_ids(env.segmentation_ids(), arm.link_names, colors)

    def frames():  # render_frames already gives OpenCV intrinsics (pixel centres on integers)
        return env.render_frames()

    kw = pinhole(res, res, np.pi / 2)  # ManiSkill hand camera: fov pi/2, rendered at any size
    syn = Synthesizer(colors, ["base"], {"wrist": EgoCamera(MANISKILL_HAND_CAMERA, kw, res, res)}, arm=arm,
                      ego_anchor_layer=layer)
    rng = np.random.default_rng(seed)
    poses = {n: p.matrix() for n, p in st0.objects.items()}
    for _ in range(10):
        q = st0.qpos.copy()
        q[:6] += rng.normal(0.0, 0.25, 6)
        q[6:] = arm.full_qpos(np.r_[q[:6], 0.0])[6:]
        env.set_scene_state(SceneState(q, st0.objects))
        syn.capture(frames(), {"base": lab, "wrist": lab}, poses)
    env.set_scene_state(st0)
    anchor = frames()
    syn.capture(anchor, {"base": lab, "wrist": lab}, poses)
    syn.flush()
    syn.set_anchor(anchor, {"base": lab, "wrist": lab}, st0.qpos, poses)
    env.close()
    del torch
    return syn, arm, poses, np.r_[st0.qpos[:6], 0.0], colors


def _bg_depth(syn, ec, wc, res) -> np.ndarray:
    """The background store's depth at the wrist pose (inf where empty), as synthesize_ego uses it."""
    bg = syn.background.render(ec.intrinsic, wc, res, res)
    return np.where(bg.mask, bg.depth, np.float32(np.inf))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=40)
    ap.add_argument("--res", type=int, nargs="+", default=[128, 224])
    ap.add_argument(
        "--scene",
        choices=["toy", "langswitch"],
        default="toy",
        help="toy: analytic tabletop (no simulator); langswitch: SAPIEN frames of LangSwitch",
    )
    ap.add_argument("--anchor-layer", choices=["on", "off", "both"], default="both",
                    help="the wrist view's optional anchor layer: with it, without (the default synthesizer), or both")
    ap.add_argument("--raster", choices=["numba", "numpy", "both"], default="numba",
                    help="the arm rasteriser: compiled (default), the numpy reference, or both alternating tick by tick")
    args = ap.parse_args()
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    print(
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; CPU time = this process's time on its one core"
    )
    arm = ArmModel()
    targets = {128: 20.0, 224: 40.0}
    layers = {"on": [True], "off": [False], "both": [False, True]}[args.anchor_layer]
    for res, layer in [(r, lay) for r in args.res for lay in layers]:
        if args.scene == "toy":
            syn, scene, poses, q0 = build(res, arm, layer=layer)
            held_name, moved = "cube", "block"
        else:
            syn, arm, poses, q0, colors = build_langswitch(res, layer=layer)
            held_name, moved = colors[0], colors[1]
        tcp0 = arm.tcp_pose(q0)
        grasp = poses[held_name].copy()
        grasp[:3, 3] = tcp0[:3, 3]
        held = HeldObject(held_name, np.linalg.inv(tcp0) @ grasp)
        states = []
        for t in range(args.ticks):
            a = t / max(args.ticks - 1, 1)
            q = q0 + np.array([0.4 * a, 0.2 * a, -0.2 * a, 0.1 * a, 0.3 * a, 0.5 * a, 0.4 * a])
            p = dict(poses)
            m = poses[moved].copy()
            c, s_ = np.cos(a), np.sin(a)
            m[:3, :3] = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]) @ m[:3, :3]
            m[:2, 3] += [0.1 * a, -0.05 * a]
            p[moved] = m
            states.append((q, p, held if t % 2 else None))
        rasters = ["numba", "numpy"] if args.raster == "both" else [args.raster]
        for r in rasters:
            syn.arm.rasterizer = r
            syn.synthesize(*states[0])  # build caches (and load the compiled kernel)
        wall, cpu = {r: [] for r in rasters}, {r: [] for r in rasters}
        for i, (q, p, h) in enumerate(states):
            for r in rasters if i % 2 == 0 else rasters[::-1]:  # alternate which goes first
                syn.arm.rasterizer = r
                if len(rasters) == 2:
                    syn.background._cache.clear()  # both pay the tick's (pose-keyed) background render
                t0, c0 = time.perf_counter(), time.process_time()
                syn.synthesize(q, p, h)
                wall[r].append((time.perf_counter() - t0) * 1e3)
                cpu[r].append((time.process_time() - c0) * 1e3)
        tgt = targets.get(res)
        for r in rasters:
            w, c = np.array(wall[r]), np.array(cpu[r])
            verdict = "" if tgt is None else f"target <= {tgt:.0f} ms (CPU median): {'met' if np.median(c) <= tgt else 'NOT met'}"
            print(
                f"res {res}x{res} anchor layer {'on ' if layer else 'off'} raster {r:5s}  both views per imagined tick "
                f"({len(w)} ticks): CPU median {np.median(c):.1f} ms p90 {np.percentile(c, 90):.1f} ms | "
                f"wall median {np.median(w):.1f} ms p90 {np.percentile(w, 90):.1f} ms min {w.min():.1f} ms  {verdict}"
            )
        if len(rasters) == 2:
            ratio = np.array(cpu["numpy"]) / np.array(cpu["numba"])
            print(f"    numpy / numba raster, paired per tick: CPU median ratio {np.median(ratio):.2f} "
                  f"(medians {np.median(cpu['numpy']):.1f} / {np.median(cpu['numba']):.1f} ms)")
        syn.arm.rasterizer = rasters[0]
        # stage breakdown on the last state
        q, p, h = states[-1]
        qf = arm.full_qpos(q)
        kx, c2w = syn._anchor["base"].frame.intrinsic, syn._anchor["base"].frame.cam2world
        ec = next(iter(syn.ego_cameras.values()))
        wc = arm.camera_pose(qf, ec.mount)

        def tm(f, n=10):
            f()
            ts = []
            for _ in range(n):
                t0 = time.process_time()
                f()
                ts.append(time.process_time() - t0)
            return np.median(ts) * 1e3

        lay = syn._ego_layers.get(next(iter(syn.ego_cameras)))
        if lay is not None:
            bgd = _bg_depth(syn, ec, wc, res)
            layer_stage = f"anchor layer lookup {tm(lambda: lay.lookup(np.asarray(ec.intrinsic, np.float64), wc, bgd)):.1f} ms; "
        else:
            layer_stage = ""
        print(
            f"    CPU per stage: arm render exo {tm(lambda: syn.arm.render(qf, kx, c2w, res, res)):.1f} ms, "
            f"ego {tm(lambda: syn.arm.render(qf, ec.intrinsic, wc, res, res)):.1f} ms; "
            f"background ego (uncached) {tm(lambda: syn.background._render(np.asarray(ec.intrinsic), wc, res, res)):.1f} ms; "
            f"{layer_stage}background points {len(syn.stores.background)}"
        )
        syn.close()


if __name__ == "__main__":
    main()
