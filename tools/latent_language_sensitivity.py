"""How strongly does minivla's suffix latent depend on the instruction? (issue 5 diagnosis)

Detection (Eq. 2) can only see a switch the latent h_t reflects. This tool runs bare
switch episodes of the bundled policy (the eval's seeds, switch ticks and policy noise)
and, at every ``--every``-th query after the switch, computes the K-sample latent under
the **new** and under the **old** instruction with identical flow noise, once per Euler
step (``MiniVLA.sample(per_step=True)``) and pooled over the steps as the policy pools it.

Per pair it prints the *sensitivity* ``mean_q ||h_new - h_old|| / mean_q ||h_new - mean_q h_new||``:
how far the instruction moves the latent, in units of how far the latent moves over the
episode. With ``--bank`` it also scores both latents with Eq. 2 (the pooled h_t the detector sees)
under the new and the old instruction's task and reports the mean s_t / tau_k of each:
how much more out-of-distribution the same state looks once the instruction has changed,
before the policy has acted on it.

    .venv/bin/python tools/latent_language_sensitivity.py --policy checkpoints/minivla_s33_robotface250 \\
        --pairs pick-pick,place-place,pick-push --seeds 2000,2001,2002 --out sensitivity.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from corevla.runtime import pin_cpu_isa  # noqa: E402

pin_cpu_isa()  # before numpy's import: the kernels the eval workers run (runtime.pin_cpu_isa)
import numpy as np  # noqa: E402


def _per_step(policy, obs, prompt: str, noise) -> np.ndarray:
    """Latents [K, S, D] of one query: the chunk mean per sample and Euler step."""
    import torch

    with torch.inference_mode():
        prefix, bias = policy.embed_prefix(obs, prompt)
        _, lat = policy.model.sample(prefix, bias, noise, per_step=True)  # [1, K, S, D]
    return lat[0].numpy().astype(np.float64)


def sensitivity(new: np.ndarray, old: np.ndarray) -> float:
    """mean ||new - old|| / mean ||new - mean(new)|| over queries (rows)."""
    if len(new) < 2:
        raise ValueError(f"need at least 2 post-switch queries, got {len(new)}")
    spread = np.linalg.norm(new - new.mean(axis=0), axis=-1).mean()
    return float(np.linalg.norm(new - old, axis=-1).mean() / max(spread, 1e-12))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="minivla checkpoint folder or registered name")
    ap.add_argument("--pairs", default="pick-pick,place-place,pick-push", help="comma-separated switch pairs")
    ap.add_argument("--timing", default="mid", choices=("shallow", "mid", "deep"))
    ap.add_argument("--seeds", default="2000,2001,2002", help="comma-separated environment seeds")
    ap.add_argument("--every", type=int, default=3, help="probe every n-th query after the switch (default 3)")
    ap.add_argument("--samples", type=int, default=8, help="K (default 8, the detector's)")
    ap.add_argument("--max-steps", type=int, default=400, help="control steps per episode (default 400)")
    ap.add_argument("--m-a-policy", default=None,
                    help="whose minimum completion times place the switch tick (default: --policy; "
                         "'expert' for an untrained network)")
    ap.add_argument("--bank", default=None, help="the policy's detection bank: also report s_t / tau_k")
    ap.add_argument("--out", type=Path, required=True, help="JSON file to write")
    args = ap.parse_args(argv)
    if args.every < 1 or args.samples < 1 or args.max_steps < 1:
        ap.error("--every, --samples and --max-steps must be positive")
    seeds = [int(s) for s in args.seeds.split(",") if s]
    pairs = [p for p in args.pairs.split(",") if p]

    import torch
    from tqdm import tqdm

    from corevla.runtime import prepare_simulator

    prepare_simulator()
    from corevla.bench.controllers import PolicyController
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import PAIR_BY_NAME, load_min_completion, make_spec
    from corevla.policy.registry import load_policy

    bad = [p for p in pairs if p not in PAIR_BY_NAME]
    if bad:
        ap.error(f"unknown pairs {bad}; choose from {', '.join(PAIR_BY_NAME)}")
    policy = load_policy(args.policy)
    if not hasattr(policy, "model") or not hasattr(policy.model, "sample"):
        ap.error(f"{args.policy} is not a minivla policy (the tool reads the action expert's Euler steps)")
    m_a = load_min_completion(args.m_a_policy or args.policy)
    det = None
    if args.bank:
        from corevla.detect import Detector, load_bank

        det = Detector(load_bank(args.bank, policy_name=policy.metadata.name,
                                 latent_dim=policy.metadata.latent_dim, samples=args.samples))
    cfg = policy.cfg
    pool = policy.model.pool_steps  # over the Euler-step axis, as the policy's latent is pooled
    env = LangSwitchEnv(camera_size=cfg.image_size[0])
    result = dict(policy=args.policy, timing=args.timing, seeds=seeds, every=args.every, samples=args.samples,
                  euler_steps=cfg.euler_steps, pairs={})
    bar = tqdm(total=len(pairs) * len(seeds), desc="episodes", unit="ep")
    for pair in pairs:
        new_l, old_l, margin = [], [], {"new": [], "old": []}
        for seed in seeds:
            spec = make_spec(seed, pair, args.timing, m_a)
            env.reset(spec.seed, spec.old)
            ctl = PolicyController(policy, samples=1)
            ctl.start(env, spec.old, seed)
            gen = torch.Generator().manual_seed(seed)
            queries_after = 0
            for step in range(min(args.max_steps, spec.cap)):
                if step == spec.switch_tick:
                    env.set_instruction(spec.new)
                    ctl.switch(spec.new)
                if not ctl.queue and step >= spec.switch_tick:  # the policy is queried at this step
                    if queries_after % args.every == 0:
                        obs = env.observe()
                        noise = torch.randn(1, args.samples, cfg.chunk_length, cfg.action_dim, generator=gen)
                        hn, ho = _per_step(policy, obs, spec.new.text, noise), _per_step(policy, obs, spec.old.text, noise)
                        new_l.append(hn.mean(axis=0))
                        old_l.append(ho.mean(axis=0))
                        if det is not None:  # Eq. 2 on the step-pooled [K, D], as the detector sees it
                            for key, h, ins in (("new", hn, spec.new), ("old", ho, spec.old)):
                                margin[key].append(det.score(pool(h), ins.skill) / det.threshold(ins.skill))
                    queries_after += 1
                if env.step(ctl.act()):
                    break
            bar.update(1)
        new, old = np.stack(new_l), np.stack(old_l)  # [Q, S, D]
        result["pairs"][pair] = dict(
            family=PAIR_BY_NAME[pair].family,
            queries=len(new),
            per_step=[sensitivity(new[:, i], old[:, i]) for i in range(new.shape[1])],
            pooled=sensitivity(pool(new), pool(old)),
        )
        if det is not None:
            result["pairs"][pair].update(margin_new=float(np.mean(margin["new"])), margin_old=float(np.mean(margin["old"])))
    bar.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    extra = "  s/tau new  s/tau old" if det is not None else ""
    print(f"{'pair':<12} {'family':<13} {'queries':>7}  pooled{extra}  per Euler step")
    for pair, r in result["pairs"].items():
        steps = " ".join(f"{v:.2f}" for v in r["per_step"])
        m = f"  {r['margin_new']:9.2f}  {r['margin_old']:9.2f}" if det is not None else ""
        print(f"{pair:<12} {r['family']:<13} {r['queries']:>7}  {r['pooled']:6.2f}{m}  {steps}")
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
