"""Open-loop error of a policy on the scripted expert's own states, by stage (issue 3 diagnosis).

The expert runs the episode. Every N control steps (the policy's executed prefix) the
policy is queried on the expert's observation with K noise samples, and its chunk is
compared with the actions the expert then took, through forward kinematics: the tool-
centre-point distance at chunk step j between the policy's samples and the expert.

* ``bias_cm``: distance of the samples' mean TCP from the expert's (what the policy
  gets wrong on average, on states it was trained to imitate);
* ``spread_cm``: mean distance of a sample's TCP from the samples' mean (flow noise);
* ``grip_err``: fraction of samples whose gripper command (open/closed at 0.4) differs.

Stages are labelled by the cube the expert holds (by role for stack: B, T, A; for the
other skills C, the named cube) and, when it holds none, by how many grasps came before
("reach 0", "reach 1"). If the bias on the expert's own states is small where the
policy's episodes fail, the failures are compounding error (more takeover data); if it is
large there, the policy has not learnt that stage (a model or label problem).

    .venv/bin/python tools/openloop_error.py --policy CKPT --skill stack [--seeds 2000-2007] [--out F.jsonl]
"""

from __future__ import annotations

from collections import defaultdict

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402
from stack_cli import parse_args, write_jsonl  # noqa: E402


def _options(ap) -> None:
    ap.add_argument("--skill", default="stack", choices=["pick", "push", "pull", "place", "stack"])
    ap.add_argument("--samples", type=int, default=8, help="K noise samples per query")
    ap.add_argument("--steps", default="7,15", help="chunk steps j to compare (0-based, comma-separated)")


def main(argv=None) -> None:
    args, seeds = parse_args(__doc__, "checkpoint folder", argv, add=_options)
    try:
        js = [int(j) for j in args.steps.split(",")]
    except ValueError:
        raise SystemExit(f"--steps takes comma-separated chunk steps, e.g. 7,15, got {args.steps!r}") from None

    import torch

    torch.set_num_threads(1)
    from tqdm import tqdm

    from corevla.bench.controllers import ExpertController
    from corevla.envs.langswitch.embodiment import LangSwitchEmbodiment
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.registry import load_policy

    policy = load_policy(args.policy)
    n_exec, horizon = policy.metadata.executed_steps, policy.metadata.chunk_length
    if any(not 0 <= j < horizon for j in js):
        raise SystemExit(f"--steps {args.steps!r}: chunk steps must be in 0..{horizon - 1}")
    env = LangSwitchEnv(camera_size=128)
    emb = LangSwitchEmbodiment(env)
    m_a = load_min_completion("expert")
    rows = []
    for seed in tqdm(seeds, desc=f"{args.skill} expert episodes"):
        spec = make_spec(seed, args.skill, None, m_a)
        ins = spec.old
        env.reset(seed, ins)
        expert = ExpertController()
        expert.start(env, ins, seed)
        gen = torch.Generator().manual_seed(1_000_000 + seed)
        v = env.view()
        if args.skill == "stack":
            role = {v.idx(ins.color): "T", v.idx(ins.base[0]): "A", v.idx(ins.base[1]): "B"}
        else:
            role = {v.idx(ins.color): "C"}
        acts, queries, ok = [], [], False
        grasps = 0
        held = None
        for step in range(spec.cap):
            if step % n_exec == 0:
                out = policy.infer(env.observe(), ins.text, samples=args.samples, noise=gen)
                stage = f"hold {role.get(held, 'x')}" if held is not None else f"reach {grasps}"
                queries.append((step, np.asarray(out.actions), stage))
            a = expert.act()
            acts.append(np.asarray(a, dtype=np.float64))
            ok = env.step(a)
            v = env.view()
            g = [i for i in range(len(v.colors)) if v.grasped[i]]
            now = g[0] if g else None
            if now is not None and now != held:
                grasps += 1
            held = now
            if ok:
                break
        acts = np.stack(acts)
        for step, pred, stage in queries:
            rec = dict(seed=seed, step=step, stage=stage, expert_success=bool(ok))
            for j in js:
                if step + j >= len(acts):
                    continue
                tcp_e = emb.tcp_of(acts[step + j])
                tcp_p = np.stack([emb.tcp_of(pred[k, j]) for k in range(pred.shape[0])])
                mean = tcp_p.mean(0)
                rec[f"bias_cm_{j}"] = float(100 * np.linalg.norm(mean - tcp_e))
                rec[f"spread_cm_{j}"] = float(100 * np.linalg.norm(tcp_p - mean, axis=1).mean())
                rec[f"grip_err_{j}"] = float(np.mean((pred[:, j, 6] > 0.4) != (acts[step + j, 6] > 0.4)))
            rows.append(rec)
    write_jsonl(args.out, rows)
    by = defaultdict(list)
    for r in rows:
        by[r["stage"]].append(r)
    print(f"{args.policy} on the expert's {args.skill} states, seeds {args.seeds}, K={args.samples}")
    head = "stage      n  " + "  ".join(f"bias@{j} spread@{j} grip@{j}" for j in js)
    print(head)
    for stage in sorted(by):
        rs = by[stage]
        cols = []
        for j in js:
            b = [r[f"bias_cm_{j}"] for r in rs if f"bias_cm_{j}" in r]
            s = [r[f"spread_cm_{j}"] for r in rs if f"spread_cm_{j}" in r]
            g = [r[f"grip_err_{j}"] for r in rs if f"grip_err_{j}" in r]
            cols.append(f"{np.median(b):7.2f} {np.median(s):9.2f} {np.mean(g):7.2f}")
        print(f"{stage:9s} {len(rs):3d}  " + "  ".join(cols))


if __name__ == "__main__":
    main()
