"""The action expert's joint attention at K samples, four ways, on one CPU thread (issue 3).

minivla's expert (``ExpertBlock.forward``) runs PyTorch's fused
``scaled_dot_product_attention`` over a per-sample key/value buffer in which the shared
prefix keys are repeated K times. This times that against three rewrites that keep one
copy of the prefix keys for all K samples, at minivla's sizes (4 heads x 32, 16 chunk
tokens, P prefix tokens), checks that all four agree, and prints the thread time per
call (median of rounds). It is the measurement behind keeping the fused kernel.

    .venv/bin/python benchmarks/bench_expert_attention.py [--samples 8] [--prefix 177]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=8, help="K")
    ap.add_argument("--prefix", type=int, default=177, help="P: prefix tokens (2x64 vision + 16 keypoints + text + state)")
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    k, h, d, p, c = args.samples, 4, 32, args.prefix, 16
    g = torch.Generator().manual_seed(0)
    q = torch.randn(k, h, c, d, generator=g)
    kp, vp = torch.randn(1, h, p, d, generator=g), torch.randn(1, h, p, d, generator=g)
    kc, vc = torch.randn(k, h, c, d, generator=g), torch.randn(k, h, c, d, generator=g)
    keys = torch.cat([kp.expand(k, -1, -1, -1), kc], 2).contiguous()  # minivla's buffer layout
    vals = torch.cat([vp.expand(k, -1, -1, -1), vc], 2).contiguous()
    # One copy of the prefix: all K chunks as one sequence, a block-diagonal mask on the chunk part.
    qh = q.permute(1, 0, 2, 3).reshape(1, h, k * c, d).contiguous()
    kall = torch.cat([kp, kc.permute(1, 0, 2, 3).reshape(1, h, k * c, d)], 2).contiguous()
    vall = torch.cat([vp, vc.permute(1, 0, 2, 3).reshape(1, h, k * c, d)], 2).contiguous()
    own = torch.block_diag(*[torch.ones(c, c)] * k).bool()
    allowed = torch.cat([torch.ones(k * c, p, dtype=torch.bool), own], 1)
    mask = torch.zeros(k * c, p + k * c).masked_fill(~allowed, float("-inf"))
    s = d ** -0.5

    def fused_repeated():
        return F.scaled_dot_product_attention(q, keys, vals).permute(1, 0, 2, 3).reshape(1, h, k * c, d)

    def fused_masked():
        return F.scaled_dot_product_attention(qh, kall, vall, attn_mask=mask)

    def matmul_masked():
        return ((qh * s) @ kall.transpose(2, 3) + mask).softmax(-1) @ vall

    def split_prefix_chunk():
        sp = (qh * s) @ kp.transpose(2, 3)  # [1,h,KC,P], one GEMM for all K samples
        sc = ((q * s) @ kc.transpose(2, 3)).permute(1, 0, 2, 3).reshape(1, h, k * c, c)
        w = torch.cat([sp, sc], -1).softmax(-1)
        yc = w[..., p:].reshape(h, k, c, c).permute(1, 0, 2, 3) @ vc
        return w[..., :p] @ vp + yc.permute(1, 0, 2, 3).reshape(1, h, k * c, d)

    ways = [fused_repeated, fused_masked, matmul_masked, split_prefix_chunk]
    ref = fused_repeated()
    for f in ways[1:]:
        err = (f() - ref).abs().max().item()
        if err > 1e-5:
            raise SystemExit(f"{f.__name__} disagrees with the fused kernel by {err:.2e}")
    times = {f.__name__: [] for f in ways}
    for _ in range(args.rounds):  # interleaved, so drifting background load hits all alike
        for f in ways:
            for _ in range(20):
                f()
            t = time.thread_time()
            for _ in range(args.calls):
                f()
            times[f.__name__].append((time.thread_time() - t) / args.calls * 1e6)
    print(f"K={k}, P={p}, one thread; thread time per call (median of {args.rounds} rounds)")
    base = statistics.median(times["fused_repeated"])
    for name, ts in times.items():
        m = statistics.median(ts)
        print(f"  {name:20s} {m:7.1f} us  ({m / base:.2f} x fused_repeated)")


if __name__ == "__main__":
    main()
