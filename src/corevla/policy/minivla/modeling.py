"""minivla network: a vision-language prefix and a flow-matching action expert (pi0-style).

Prefix (runs once per query). Frozen EfficientNet-Lite0 grid tokens of every camera,
frozen all-MiniLM-L6-v2 instruction tokens and the normalised 7-D state are projected to
``prefix_width``; the vision tokens are FiLM-modulated by the pooled instruction (RT-1's
language-conditioned vision, so the colour words select which cube's tokens stand out);
all get learned position embeddings. With keypoints on, each camera's raw colour image
also yields instruction-conditioned soft-argmax keypoint tokens (:class:`Keypoints`).
All are fused by a small bidirectional transformer.
Each action-expert layer projects the final prefix tokens to its own keys and values
once per query (pi0's prefix KV cache); the K samples and all Euler steps of a
query share them.

Action expert (the suffix). A noisy normalised chunk ``x_tau`` [H, A] and the flow time
``tau`` are embedded as in pi0 (action embedding concatenated with a sinusoidal time
embedding, then an MLP), plus a learned position per chunk step. Every expert layer's
queries attend jointly over [prefix keys; chunk keys] (pi0's blockwise-causal mask:
the prefix never sees the suffix). After a final LayerNorm, the hidden state ``h`` [H, D]
is the suffix latent of CoRe Sec. "Online Suffix OOD Detection"; ``out_proj`` maps it to
the velocity ``v_theta(x_tau, tau | o, l)``.

Flow matching (pi0 convention): ``x_tau = tau * eps + (1 - tau) * a``, target velocity
``u = eps - a``, training time ``tau = 0.999 * Beta(alpha, 1) + 0.001``; sampling
integrates ``x <- x + dt * v`` with ``dt = -1 / euler_steps`` from ``tau = 1`` (noise) to
``tau = 0`` (actions).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from corevla.policy.minivla.configuration import MiniVLAConfig

TEXT_DIM = 384  # all-MiniLM-L6-v2


class _MLP(nn.Module):
    def __init__(self, width: int, ratio: int):
        super().__init__()
        self.fc1 = nn.Linear(width, width * ratio)
        self.fc2 = nn.Linear(width * ratio, width)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class PrefixBlock(nn.Module):
    """Pre-norm bidirectional transformer block over the prefix tokens."""

    def __init__(self, cfg: MiniVLAConfig):
        super().__init__()
        w, a = cfg.prefix_width, cfg.attn_dim
        self.h, self.d = cfg.heads, cfg.head_dim
        self.ln1 = nn.LayerNorm(w)
        self.qkv = nn.Linear(w, 3 * a)
        self.o = nn.Linear(a, w)
        self.ln2 = nn.LayerNorm(w)
        self.mlp = _MLP(w, cfg.mlp_ratio)

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        b, p, _ = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, p, 3, self.h, self.d).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # bias [B,1,1,P]: -inf on padding
        y = y.transpose(1, 2).reshape(b, p, self.h * self.d)
        x = x + self.o(y)
        return x + self.mlp(self.ln2(x))


class ExpertBlock(nn.Module):
    """Action-expert block: joint attention over [prefix KV; chunk KV], then an MLP.

    The K samples of one prefix are a batch of K chunks; each chunk's tokens attend to
    the shared prefix KV (computed once per query) and to their own chunk only."""

    def __init__(self, cfg: MiniVLAConfig):
        super().__init__()
        w, a = cfg.expert_width, cfg.attn_dim
        self.h, self.d = cfg.heads, cfg.head_dim
        self.ln1 = nn.LayerNorm(w)
        self.qkv = nn.Linear(w, 3 * a)
        self.prefix_kv = nn.Linear(cfg.prefix_width, 2 * a)  # applied once per query
        self.o = nn.Linear(a, w)
        self.ln2 = nn.LayerNorm(w)
        self.mlp = _MLP(w, cfg.mlp_ratio)

    def cache(self, prefix: torch.Tensor, samples: int, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Final prefix tokens [B,P,Wp] -> joint key and value buffers [B*K,h,P+chunk,d] (pi0's
        KV cache): the prefix part, repeated for the K samples of each prefix (sample-major
        within a prefix), is filled once per query; :meth:`forward` writes each pass's chunk
        keys and values into the last ``chunk`` slots, so the prefix is never copied again."""
        b, p, _ = prefix.shape
        k, v = self.prefix_kv(prefix).view(b, p, 2, self.h, self.d).permute(2, 0, 3, 1, 4)
        bufs = []
        for t in (k, v):
            buf = t.new_empty(b, samples, self.h, p + chunk, self.d)
            buf[:, :, :, :p] = t[:, None]
            bufs.append(buf.view(b * samples, self.h, p + chunk, self.d))
        return bufs[0], bufs[1]

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], mask: torch.Tensor | None) -> torch.Tensor:
        """x [B*K,H,W] chunk tokens; kv from :meth:`cache` (its chunk slots are overwritten);
        mask [B*K,1,1,P+H] additive or None."""
        n, hl, _ = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(n, hl, 3, self.h, self.d).permute(2, 0, 3, 1, 4)
        keys, values = kv
        if keys.shape[2] < hl:
            raise ValueError(f"key/value buffer holds {keys.shape[2]} tokens, fewer than the chunk's {hl}")
        keys[:, :, -hl:] = k
        values[:, :, -hl:] = v
        y = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask)
        x = x + self.o(y.transpose(1, 2).reshape(n, hl, self.h * self.d))
        return x + self.mlp(self.ln2(x))


def suffix_mask(prefix_bias: torch.Tensor | None, samples: int, chunk: int) -> torch.Tensor | None:
    """Additive mask [B*K,1,1,P+H] of the expert's joint attention: -inf on prefix padding
    (``prefix_bias`` [B,1,1,P]), 0 on the chunk's own tokens; None when nothing is masked."""
    if prefix_bias is None:
        return None
    b, p = prefix_bias.shape[0], prefix_bias.shape[-1]
    pre = prefix_bias.reshape(b, 1, 1, 1, p).expand(b, samples, 1, 1, p).reshape(b * samples, 1, 1, p)
    return torch.cat([pre, torch.zeros(b * samples, 1, 1, chunk, dtype=pre.dtype)], dim=-1)


def sinusoidal_time(tau: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """pi0's sine-cosine embedding of the flow time tau [...] -> [..., dim]."""
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** frac
    ang = tau[..., None] * (2 * math.pi / period)
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


def colour_image(cells: torch.Tensor, grid: int, r: int) -> torch.Tensor:
    """Colour channels of the vision tokens [B, grid*grid, 3*r*r] (token-major, then cell
    row, cell column, RGB; see FrozenVisionEncoder.colour_cells_u8) -> the image they tile,
    [B, 3, grid*r, grid*r]."""
    b = cells.shape[0]
    x = cells.reshape(b, grid, grid, r, r, 3).permute(0, 5, 1, 3, 2, 4)  # [B, 3, g, r, g, r]
    return x.reshape(b, 3, grid * r, grid * r)


def spatial_soft_argmax(logits: torch.Tensor) -> torch.Tensor:
    """Heatmap logits [B, Q, S, S] -> per query (x, y, std x, std y, peak) [B, Q, 5]:
    the softmax-expected image coordinates in [-1, 1] (x right, y down), their spread and
    the log-sum-exp above a flat map (large where one place matches; Levine et al. 2016)."""
    b, q, s, _ = logits.shape
    flat = logits.reshape(b, q, s * s)
    p = flat.softmax(dim=-1).reshape(b, q, s, s)
    axis = torch.linspace(-1.0, 1.0, s, dtype=logits.dtype)
    px, py = p.sum(dim=2), p.sum(dim=3)  # marginals over columns (x) and rows (y)
    ex, ey = (px * axis).sum(-1), (py * axis).sum(-1)
    sx = ((px * (axis - ex[..., None]) ** 2).sum(-1) + 1e-6).sqrt()
    sy = ((py * (axis - ey[..., None]) ** 2).sum(-1) + 1e-6).sqrt()
    peak = torch.logsumexp(flat, dim=-1) - math.log(s * s) - flat.mean(dim=-1)
    return torch.stack([ex, ey, sx, sy, peak], dim=-1)


KEYPOINT_SCALE = 10.0  # initial logit scale of the keypoint heatmaps (cosine similarity x scale)


class Keypoints(nn.Module):
    """Instruction-conditioned spatial soft-argmax over every camera's colour image.

    A small conv net maps the raw colour image to per-pixel features; each query (per
    camera: ``keypoint_heads`` pooled from the instruction tokens by learned attention, so
    one can follow "the {c} cube" and another "the {a} cube", plus ``keypoint_static``
    learned ones) scores every pixel, and :func:`spatial_soft_argmax` turns the heatmap
    into one prefix token [x, y, spread, peak] (+ a learned embedding per camera and query)."""

    def __init__(self, cfg: MiniVLAConfig):
        super().__init__()
        w, n_cam = cfg.keypoint_width, len(cfg.image_keys)
        self.grid, self.r = cfg.vision_grid, cfg.colour_cells
        self.n_text, self.n_static = cfg.keypoint_heads, cfg.keypoint_static
        self.pixels = nn.Sequential(
            nn.Conv2d(3, w, 1), nn.GELU(), nn.Conv2d(w, w // 2, 3, padding=1), nn.GELU(), nn.Conv2d(w // 2, w, 1)
        )
        if self.n_text:
            self.text_queries = nn.Parameter(torch.zeros(self.n_text, TEXT_DIM))  # attention pooling
            self.text_to_query = nn.Linear(TEXT_DIM, w)
        if self.n_static:
            self.static_queries = nn.Parameter(torch.zeros(n_cam, self.n_static, w))
        # Heatmap logits are scaled cosine similarities (CLIP's learned logit scale): a
        # near-flat softmax of small dot products would give the queries no gradient.
        self.log_scale = nn.Parameter(torch.tensor(math.log(KEYPOINT_SCALE)))
        self.embed = nn.Linear(5, cfg.prefix_width)
        self.pos = nn.Parameter(torch.zeros(n_cam * (self.n_text + self.n_static), cfg.prefix_width))

    def reset(self, g: torch.Generator) -> None:
        """Fan-in scaled normal weights (the model-wide 0.02 init would flatten every heatmap)."""
        with torch.no_grad():
            for m in self.pixels:
                if isinstance(m, nn.Conv2d):
                    m.weight.normal_(0.0, 1.0 / math.sqrt(m.weight[0].numel()), generator=g)
            for name in ("text_queries", "static_queries"):
                if hasattr(self, name):
                    getattr(self, name).normal_(0.0, 1.0, generator=g)
            if self.n_text:
                self.text_to_query.weight.normal_(0.0, 1.0 / math.sqrt(TEXT_DIM), generator=g)
            self.log_scale.fill_(math.log(KEYPOINT_SCALE))

    def forward(self, colour: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """colour [B, n_cam, G, 3r^2] channels, text [B, L, 384], mask [B, L] -> prefix tokens
        [B, n_cam*Q, Wp], the keypoints [B, n_cam, Q, 5] they embed and the heatmap logits."""
        logits = self.heatmaps(colour, text, text_mask)
        kp = spatial_soft_argmax(logits.flatten(0, 1)).reshape(*logits.shape[:3], 5)
        return self.embed(kp.flatten(1, 2)) + self.pos, kp, logits

    def heatmaps(self, colour: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
        """Heatmap logits [B, n_cam, Q, S, S] (text queries first, then the static ones)."""
        b, n_cam = colour.shape[:2]
        img = colour_image(colour.reshape(b * n_cam, *colour.shape[2:]), self.grid, self.r)
        f = self.pixels(img)  # [B*n_cam, w, S, S]
        w = f.shape[1]
        queries = []
        if self.n_text:
            att = torch.einsum("bld,qd->bql", text, self.text_queries) / math.sqrt(TEXT_DIM)
            att = att.masked_fill(~text_mask[:, None, :], float("-inf")).softmax(dim=-1)
            q = self.text_to_query(torch.einsum("bql,bld->bqd", att, text))  # [B, n_text, w]
            queries.append(q[:, None].expand(b, n_cam, self.n_text, w))
        if self.n_static:
            queries.append(self.static_queries[None].expand(b, n_cam, self.n_static, w))
        q = torch.cat(queries, dim=2).reshape(b * n_cam, -1, w)
        q, f = F.normalize(q, dim=-1), F.normalize(f, dim=1)
        logits = torch.einsum("nqw,nwhv->nqhv", q, f) * self.log_scale.exp()
        return logits.reshape(b, n_cam, *logits.shape[1:])


POS_SCALE = 0.3  # ~ std of a freshly initialised projection of a LayerNorm'd feature


def sincos_1d(n: int, dim: int) -> torch.Tensor:
    """[n, dim] sine-cosine position table (Transformer), unit-variance columns."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    freq = 1.0 / (10000.0 ** (torch.arange(dim // 2, dtype=torch.float64) / max(1, dim // 2)))
    ang = pos * freq[None]
    out = torch.zeros(n, dim, dtype=torch.float64)
    out[:, 0 : 2 * (dim // 2) : 2] = torch.sin(ang)
    out[:, 1 : 2 * (dim // 2) : 2] = torch.cos(ang)
    return (out * math.sqrt(2.0)).float()


def sincos_2d(g: int, dim: int) -> torch.Tensor:
    """[g*g, dim] 2-D table: first half of the channels encodes the row, second the column."""
    half = dim // 2
    rows = sincos_1d(g, half)[:, None, :].expand(g, g, half)
    cols = sincos_1d(g, dim - half)[None, :, :].expand(g, g, dim - half)
    return torch.cat([rows, cols], dim=-1).reshape(g * g, dim)


class MiniVLA(nn.Module):
    """The trainable part of minivla (frozen encoders live outside, see encoders.py)."""

    def __init__(self, cfg: MiniVLAConfig, vision_dim: int, seed: int = 0):
        super().__init__()
        self.cfg = cfg
        wp, we = cfg.prefix_width, cfg.expert_width
        n_cam, n_grid = len(cfg.image_keys), cfg.vision_grid**2
        # prefix
        self.vision_norm = nn.LayerNorm(vision_dim)
        self.vision_proj = nn.Linear(vision_dim, wp)
        self.vision_pos = nn.Parameter(torch.zeros(n_cam, n_grid, wp))
        if cfg.text_film:
            self.film = nn.Linear(TEXT_DIM, 2 * wp)  # pooled text -> (gamma, beta), zero-initialised
            self.film_norm = nn.LayerNorm(wp)
            self.film_mlp = _MLP(wp, cfg.mlp_ratio)
        self.text_proj = nn.Linear(TEXT_DIM, wp)
        self.text_pos = nn.Parameter(torch.zeros(cfg.text_max_tokens, wp))
        self.state_proj = nn.Linear(cfg.state_dim, wp)
        if cfg.keypoint_heads or cfg.keypoint_static:
            self.keypoints = Keypoints(cfg)
        self.prefix_blocks = nn.ModuleList(PrefixBlock(cfg) for _ in range(cfg.prefix_layers))
        self.prefix_norm = nn.LayerNorm(wp)
        if cfg.subgoal_horizons:  # training-only auxiliary heads (see MiniVLAConfig)
            n_sg = cfg.state_dim * len(cfg.subgoal_horizons)
            self.subgoal_head = nn.Linear(wp, n_sg)
            if cfg.keypoint_heads:  # the same subgoal from the instruction keypoints alone
                n_kp = len(cfg.image_keys) * cfg.keypoint_heads * 5
                self.keypoint_subgoal_head = nn.Sequential(
                    nn.Linear(n_kp + cfg.state_dim, 2 * wp), nn.GELU(), nn.Linear(2 * wp, n_sg))
        # action expert
        self.action_in_proj = nn.Linear(cfg.action_dim, we)
        self.action_time_mlp_in = nn.Linear(2 * we, we)
        self.action_time_mlp_out = nn.Linear(we, we)
        self.chunk_pos = nn.Parameter(torch.zeros(cfg.chunk_length, we))
        if cfg.state_token_to_expert:  # zero-initialised: a warm start begins unchanged
            self.expert_cond = nn.Linear(wp, we)
        self.expert_blocks = nn.ModuleList(ExpertBlock(cfg) for _ in range(cfg.expert_layers))
        self.expert_norm = nn.LayerNorm(we)
        self.action_out_proj = nn.Linear(we, cfg.action_dim)
        self._init_weights(seed)

    def _init_weights(self, seed: int) -> None:
        g = torch.Generator().manual_seed(int(seed))
        for name, p in self.named_parameters():
            if name.endswith("bias"):
                nn.init.zeros_(p)
            elif p.ndim == 1:  # LayerNorm weight
                nn.init.ones_(p)
            else:
                nn.init.trunc_normal_(p, std=0.02, a=-0.04, b=0.04, generator=g)
        if self.cfg.text_film:  # FiLM starts as the identity
            nn.init.zeros_(self.film.weight)
        if hasattr(self, "keypoints"):
            self.keypoints.reset(g)
        if hasattr(self, "expert_cond"):
            nn.init.zeros_(self.expert_cond.weight)
        # Learned position embeddings start from sine-cosine tables at the scale of the
        # projected tokens, so where a token lies is visible from the first step.
        with torch.no_grad():
            cfg = self.cfg
            grid = sincos_2d(cfg.vision_grid, cfg.prefix_width) * POS_SCALE
            self.vision_pos.add_(grid[None])
            self.text_pos.add_(sincos_1d(cfg.text_max_tokens, cfg.prefix_width) * POS_SCALE)
            self.chunk_pos.add_(sincos_1d(cfg.chunk_length, cfg.expert_width) * POS_SCALE)

    # ------------------------------------------------------------------ prefix
    def embed_prefix(
        self, vision: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor, state: torch.Tensor,
        with_aux: bool = False,
    ):
        """vision [B,n_cam,G,C], text [B,L,384], text_mask [B,L] bool, normalised state [B,S]
        -> final prefix tokens [B,P,Wp] and the padding bias [B,1,1,P] (None without padding),
        and with ``with_aux`` a dict of the keypoints [B,n_cam,Q,5] and their heatmap logits
        [B,n_cam,Q,S,S] (empty without keypoints), for the training losses."""
        b = vision.shape[0]
        lt = text.shape[1]
        if lt > self.cfg.text_max_tokens:
            raise ValueError(f"{lt} text tokens exceed text_max_tokens={self.cfg.text_max_tokens}")
        v = self.vision_proj(self.vision_norm(vision))  # [B,n_cam,G,Wp]
        if self.cfg.text_film:
            m = text_mask[..., None].to(text.dtype)
            pooled = (text * m).sum(1) / m.sum(1).clamp_min(1.0)  # MiniLM's sentence embedding
            gamma, beta = self.film(pooled)[:, None, None, :].chunk(2, dim=-1)
            v = v * (1 + gamma) + beta
            v = v + self.film_mlp(self.film_norm(v))
        v = v + self.vision_pos
        t = self.text_proj(text) + self.text_pos[:lt]
        s = self.state_proj(state)[:, None]
        parts = [v.reshape(b, -1, v.shape[-1]), t]
        aux = {}
        if hasattr(self, "keypoints"):
            tokens, aux["keypoints"], aux["heatmaps"] = self.keypoints(
                vision[..., -3 * self.cfg.colour_cells**2 :], text, text_mask)
            parts.append(tokens)
        x = torch.cat([*parts, s], dim=1)  # the state token stays last (subgoal head)
        n_pre = parts[0].shape[1]
        valid = torch.cat(
            [torch.ones(b, n_pre, dtype=torch.bool), text_mask,
             torch.ones(b, x.shape[1] - n_pre - lt, dtype=torch.bool)],
            dim=1,
        )
        bias = None
        if not bool(valid.all()):
            bias = torch.zeros(valid.shape, dtype=x.dtype).masked_fill(~valid, float("-inf"))[:, None, None, :]
        for blk in self.prefix_blocks:
            x = blk(x, bias)
        if with_aux:
            return self.prefix_norm(x), bias, aux
        return self.prefix_norm(x), bias

    def subgoal(self, prefix: torch.Tensor) -> torch.Tensor:
        """Auxiliary prediction from the final state token: [B, n_horizons * state_dim]."""
        return self.subgoal_head(prefix[:, -1])

    def keypoint_subgoal(self, kp: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The same prediction from the instruction keypoints [B,n_cam,Q,5] and the
        normalised state only: a short gradient path that teaches the text queries to
        find the named cube (where the arm goes next is where that cube is)."""
        text_kp = kp[:, :, : self.cfg.keypoint_heads].flatten(1)
        return self.keypoint_subgoal_head(torch.cat([text_kp, state], dim=-1))

    def prefix_cache(self, prefix: torch.Tensor, samples: int, chunk: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-expert-layer joint key/value buffers [B*K,h,P+chunk,d], the prefix part
        computed once per query (:meth:`ExpertBlock.cache`)."""
        return [blk.cache(prefix, samples, chunk) for blk in self.expert_blocks]

    def expert_condition(self, prefix: torch.Tensor, samples: int) -> torch.Tensor | None:
        """The final state token projected to the expert width [B*K, D] (``state_token_to_expert``):
        added to every chunk token, a direct path from what the prefix found (the keypoints,
        the subgoal) to the actions; None when off."""
        if not hasattr(self, "expert_cond"):
            return None
        return self.expert_cond(prefix[:, -1]).repeat_interleave(samples, dim=0)

    # ------------------------------------------------------------------ suffix
    def velocity(
        self, x: torch.Tensor, tau: torch.Tensor, kv: list, mask: torch.Tensor | None,
        cond: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x_tau [N,H,A] (N = B*K chunks), tau [N], kv from :meth:`prefix_cache`, mask from
        :func:`suffix_mask`, cond from :meth:`expert_condition` -> velocity [N,H,A] and
        suffix hidden h [N,H,D]."""
        a = self.action_in_proj(x)
        t = sinusoidal_time(tau, self.cfg.expert_width)[:, None, :].expand_as(a)
        z = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(torch.cat([a, t], dim=-1))))
        z = z + self.chunk_pos
        if cond is not None:
            z = z + cond[:, None, :]
        for blk, layer_kv in zip(self.expert_blocks, kv):
            z = blk(z, layer_kv, mask)
        h = self.expert_norm(z)
        return self.action_out_proj(h), h

    @torch.no_grad()
    def sample(
        self, prefix: torch.Tensor, bias: torch.Tensor | None, noise: torch.Tensor, per_step: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Euler integration from noise [B,K,H,A] (tau=1) to normalised actions (tau=0).

        The prefix [B,P,Wp] is projected to keys/values once and shared by the K samples and
        all Euler steps. Returns the actions [B,K,H,A] and the suffix latent [B,K,D]: the
        expert's last hidden state (input of ``action_out_proj``), mean over the chunk,
        averaged over the Euler steps (latent_pool="all") or taken at the last one ("last").
        With ``per_step`` the latent is [B,K,S,D] instead, one chunk mean per Euler step
        (diagnostics: ``tools/latent_language_sensitivity.py``)."""
        steps = self.cfg.euler_steps
        dt = -1.0 / steps
        b, n, hl, ad = noise.shape
        kv = self.prefix_cache(prefix, n, hl)
        cond = self.expert_condition(prefix, n)
        mask = suffix_mask(bias, n, hl)
        x = noise.reshape(b * n, hl, ad)
        latent = torch.zeros(b * n, self.cfg.expert_width)
        every = []
        for i in range(steps):
            tau = torch.full((b * n,), 1.0 + i * dt)
            v, h = self.velocity(x, tau, kv, mask, cond)
            x = x + dt * v
            hm = h.mean(dim=1)
            latent = (latent + hm) if self.cfg.latent_pool == "all" else hm
            if per_step:
                every.append(hm)
        if per_step:
            return x.view(b, n, hl, ad), torch.stack(every, dim=1).view(b, n, steps, -1)
        if self.cfg.latent_pool == "all":
            latent = latent / steps
        return x.view(b, n, hl, ad), latent.view(b, n, -1)

    def pool_steps(self, latent: np.ndarray, axis: int = -2) -> np.ndarray:
        """Pool per-Euler-step latents (``sample(per_step=True)`` as numpy, steps on ``axis``)
        as :meth:`sample` pools them: the mean (latent_pool="all") or the last step ("last")."""
        if self.cfg.latent_pool == "all":
            return latent.mean(axis=axis)
        return np.take(latent, -1, axis=axis)

    def flow_matching_loss(
        self, prefix: torch.Tensor, bias: torch.Tensor | None, target: torch.Tensor, noise: torch.Tensor,
        tau: torch.Tensor,
    ) -> torch.Tensor:
        """Conditional flow-matching loss || v_theta(x_tau, tau) - (eps - a) ||^2 (pi0).

        prefix from :meth:`embed_prefix`; target a and noise eps [B,H,A]; tau [B]."""
        x_tau = tau[:, None, None] * noise + (1 - tau[:, None, None]) * target
        kv = self.prefix_cache(prefix, 1, target.shape[1])
        cond = self.expert_condition(prefix, 1)
        v, _ = self.velocity(x_tau, tau, kv, suffix_mask(bias, 1, target.shape[1]), cond)
        return F.mse_loss(v, noise - target)


def sample_flow_time(batch: int, alpha: float, generator: torch.Generator) -> torch.Tensor:
    """pi0's training time: 0.999 * Beta(alpha, 1) + 0.001; Beta(alpha, 1) = U^(1/alpha)."""
    u = torch.rand(batch, generator=generator)
    return 0.999 * u.pow(1.0 / alpha) + 0.001
