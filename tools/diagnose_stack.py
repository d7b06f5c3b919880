"""Where a policy's No-Switch stack episodes fail, stage by stage (issue 3 diagnosis).

The expert builds the pyramid "stack T on top of A and B" in two pick-and-places: base
B beside A (centres 3.8-5.5 cm apart, skills.STACK_BASE_SEP), then T onto their midpoint
(within 1.5 cm, at three half-sizes). For each episode this prints the sequence of cubes
grasped (by role: B, T, A or an unnamed cube x), the base separation wherever B was
released, the top cube's offset from the bases' midpoint at its last release, and the
stage reached: none grasped / wrong cube first / B grasped / B placed / T grasped / T on
the pair / success.

    .venv/bin/python tools/diagnose_stack.py --policy CKPT [--seeds 2000-2007] [--out F.jsonl]
"""

from __future__ import annotations

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402
from stack_cli import parse_args, write_jsonl  # noqa: E402


def main(argv=None) -> None:
    args, seeds = parse_args(__doc__, "checkpoint folder, or 'expert'", argv)

    import torch

    torch.set_num_threads(1)
    from tqdm import tqdm

    from corevla.bench.controllers import make_controller
    from corevla.bench.episode import run_episode
    from corevla.envs.langswitch import layout as L
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.envs.langswitch.skills import STACK_BASE_SEP

    env = LangSwitchEnv(camera_size=128)
    ctl = make_controller(args.policy)
    m_a = load_min_completion("expert")
    rows = []
    for seed in tqdm(seeds, desc="stack episodes"):
        spec = make_spec(seed, "stack", None, m_a)
        ins = spec.old
        trace: dict = dict(grasps=[], releases=[])
        held = [None]

        def on_step(env, step, trace=trace, held=held, ins=ins):
            v = env.view()
            t, a, b = v.idx(ins.color), v.idx(ins.base[0]), v.idx(ins.base[1])
            role = {t: "T", a: "A", b: "B"}
            g = [i for i in range(len(v.colors)) if v.grasped[i]]
            now = g[0] if g else None
            if now != held[0]:
                if held[0] is not None:  # released
                    mid = (v.cube_pos[a, :2] + v.cube_pos[b, :2]) / 2
                    trace["releases"].append(dict(
                        step=step, cube=role.get(held[0], "x"),
                        base_sep_cm=round(100 * float(np.linalg.norm(v.cube_pos[a, :2] - v.cube_pos[b, :2])), 2),
                        top_off_cm=round(100 * float(np.linalg.norm(v.cube_pos[t, :2] - mid)), 2),
                        top_z_half=round(float(v.cube_pos[t, 2] / L.CUBE_HALF), 2),
                    ))
                if now is not None:
                    trace["grasps"].append(dict(step=step, cube=role.get(now, "x")))
                held[0] = now

        rec = run_episode(env, ctl, spec, on_step=on_step)
        loose = maniskill_pyramid(env.view(), ins)
        seq = [g["cube"] for g in trace["grasps"]]
        rel_b = [r for r in trace["releases"] if r["cube"] == "B"]
        rel_t = [r for r in trace["releases"] if r["cube"] == "T"]
        lo, hi = (100 * s for s in STACK_BASE_SEP)
        if rec["success"]:
            stage = "success"
        elif rel_t and rel_t[-1]["top_z_half"] > 2.5:
            stage = "T on the pair"
        elif "T" in seq and rel_b:
            stage = "T grasped"
        elif rel_b and any(lo <= r["base_sep_cm"] <= hi for r in rel_b):
            stage = "B placed"
        elif "B" in seq:
            stage = "B grasped"
        elif seq:
            stage = "wrong cube first"
        else:
            stage = "none grasped"
        row = dict(seed=seed, instruction=ins.text, success=rec["success"], maniskill_pyramid=loose,
                   steps=rec["steps"], stage=stage, grasp_sequence="".join(seq), releases=trace["releases"])
        rows.append(row)
        tqdm.write(f"{seed} {stage:18s} grasps {row['grasp_sequence'] or '-':8s} "
                   + " ".join(f"{r['cube']}@{r['step']}:sep{r['base_sep_cm']}/top{r['top_off_cm']}" for r in trace["releases"][:6]))
    env.close()
    stages = ["none grasped", "wrong cube first", "B grasped", "B placed", "T grasped", "T on the pair", "success"]
    print("stage reached: " + ", ".join(f"{s} {sum(r['stage'] == s for r in rows)}" for s in stages))
    print(f"ManiSkill StackPyramid-v1's looser predicate at the end: {sum(r['maniskill_pyramid'] for r in rows)} of {len(rows)}")
    print("first grasp: " + ", ".join(f"{c} {sum(r['grasp_sequence'][:1] == c for r in rows)}" for c in "BTAx")
          + f", none {sum(not r['grasp_sequence'] for r in rows)}  (expected B)")
    write_jsonl(args.out, rows)


def maniskill_pyramid(v, ins) -> bool:
    """ManiSkill StackPyramid-v1's success test on the final scene (its ``evaluate``, less
    the static check): the bases' centres within |2 half-sizes| + 5 mm of each other in xy,
    the top cube within that of both and more than 2 cm above both, nothing held. Looser
    than LangSwitch's (skills.py: bases 3.8-5.5 cm apart, top within 1.5 cm of their
    midpoint); reported beside it, never counted as success."""
    from corevla.envs.langswitch import layout as L

    reach = float(np.hypot(2 * L.CUBE_HALF, 2 * L.CUBE_HALF)) + 0.005
    t, a, b = v.idx(ins.color), v.idx(ins.base[0]), v.idx(ins.base[1])
    p = v.cube_pos

    def near(i, j):
        return float(np.linalg.norm(p[i, :2] - p[j, :2])) <= reach

    return bool(not v.grasped[[t, a, b]].any() and near(a, b) and near(t, a) and near(t, b)
                and p[t, 2] - p[a, 2] > 0.02 and p[t, 2] - p[b, 2] > 0.02)


if __name__ == "__main__":
    main()
