"""Configuration of minivla, the bundled small VLA (issue 3).

Two frozen dataclasses, LeRobot style: :class:`MiniVLAConfig` fixes the model (it is
stored inside every checkpoint, so a checkpoint rebuilds exactly the network it was
trained with) and :class:`TrainConfig` fixes one training run. Every field is plain
JSON data.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import asdict, dataclass, field, fields


@dataclass(frozen=True)
class MiniVLAConfig:
    """The minivla network and its input/output contract."""

    # ---- inputs / outputs (the Policy contract)
    image_keys: tuple[str, ...] = ("base", "wrist")  # Observation.images keys, in token order
    image_size: tuple[int, int] = (128, 128)  # (height, width) of every image
    state_dim: int = 7  # 6 xArm6 joints + gripper
    action_dim: int = 7  # 6 absolute joint targets + gripper target (pd_joint_pos)
    chunk_length: int = 16  # H, actions predicted per query
    executed_steps: int = 8  # N < H, executed open loop before the next query
    # Arm dimensions whose chunk target is modelled relative to the current state
    # (a_{t+j} - q_t); the gripper stays absolute. Outputs are always absolute targets.
    relative_dims: int = 6

    # ---- frozen vision encoder: EfficientNet-Lite0 (ImageNet), registry weights
    # MBConv block outputs used: block 4 (40 ch, stride 8) keeps the colours of small cubes,
    # block 10 (112 ch, stride 16, natively 8x8 at 128 px) their shape and context.
    vision_blocks: tuple[int, ...] = (4, 10)
    vision_grid: int = 8  # every used feature map is resized to grid x grid tokens
    # Raw colour channels per vision token: the token's image patch average-pooled to
    # colour_cells x colour_cells RGB cells (4 px at 128 px, grid 8), 0 = off. ImageNet
    # features keep little of a 5-pixel cube's hue; these keep it exactly.
    colour_cells: int = 4
    # ---- frozen text encoder: all-MiniLM-L6-v2 token states (384-d)
    text_max_tokens: int = 32  # incl. [CLS]/[SEP]; longer instructions are rejected

    # ---- trainable vision-language prefix (runs once per query)
    prefix_width: int = 192
    prefix_layers: int = 2
    # FiLM (RT-1): the pooled instruction scales and shifts every vision token's channels,
    # then a residual MLP, before the prefix transformer; language selects what to look at.
    text_film: bool = True
    # Training-only auxiliary subgoal head: from the final state token, regress the
    # (z-scored) change of the state this many frames ahead. It gives the prefix a dense,
    # unimodal signal for *where* the instructed object is from the first frame on.
    subgoal_horizons: tuple[int, ...] = (32, 64, 128)
    subgoal_weight: float = 0.5
    # Instruction-conditioned keypoints (spatial soft-argmax, Levine et al. 2016, over the
    # raw colour image that the colour cells tile): per camera, ``keypoint_heads`` queries
    # pooled from the instruction tokens and ``keypoint_static`` learned queries each give
    # one prefix token carrying where their heatmap peaks. 0 = off (needs colour_cells).
    # The colour word decides which cube to reach: these tokens make that a lookup.
    keypoint_heads: int = 4
    keypoint_static: int = 4
    keypoint_width: int = 32
    # The final prefix state token, projected, is added to every chunk token of the expert
    # (besides the joint attention): a short path from the keypoints/subgoal to the actions.
    state_token_to_expert: bool = True
    # ---- trainable flow-matching action expert (runs K x euler_steps times per query)
    expert_width: int = 128  # D, also the suffix-latent dimension
    expert_layers: int = 4  # each attends jointly over [final prefix tokens; chunk tokens]
    heads: int = 4
    head_dim: int = 32
    mlp_ratio: int = 2
    euler_steps: int = 5  # Euler integration steps from tau=1 (noise) to tau=0 (actions)
    # Inference-time flow-noise temperature: x(tau=1) = noise_scale * eps, eps ~ N(0, I).
    # 1 samples the trained distribution; < 1 draws chunks nearer its high-density path.
    noise_scale: float = 1.0
    # Flow-matching time distribution (pi0): tau = 0.999 * Beta(a, 1) + 0.001
    time_beta_alpha: float = 1.5
    # Suffix latent h_t: mean over the chunk of the expert's last hidden state (the input
    # of the output projection), averaged over "all" Euler steps or taken at the "last" one.
    latent_pool: str = "all"

    def __post_init__(self):
        def bad(msg: str):
            raise ValueError(f"invalid MiniVLAConfig: {msg}")

        if not self.image_keys:
            bad("image_keys is empty; give at least one camera name")
        if len(self.image_size) != 2 or min(self.image_size) < 32:
            bad(f"image_size must be (height, width) >= 32, got {self.image_size}")
        if not 0 < self.executed_steps <= self.chunk_length:
            bad(f"need 0 < executed_steps <= chunk_length, got {self.executed_steps}, {self.chunk_length}")
        if not 0 <= self.relative_dims <= min(self.state_dim, self.action_dim):
            bad(f"relative_dims={self.relative_dims} exceeds the state/action dimension")
        if min(self.prefix_layers, self.expert_layers, self.heads, self.head_dim) < 1:
            bad("prefix_layers, expert_layers, heads and head_dim must be >= 1")
        if self.euler_steps < 1:
            bad("euler_steps must be >= 1")
        if not 0.0 <= self.noise_scale <= 10.0:
            bad(f"noise_scale must be in [0, 10], got {self.noise_scale}")
        if self.latent_pool not in ("all", "last"):
            bad(f"latent_pool must be 'all' or 'last', got {self.latent_pool!r}")
        if (self.keypoint_heads or self.keypoint_static) and not self.colour_cells:
            bad("keypoints are computed on the colour cells; set colour_cells > 0")
        if not set(self.vision_blocks) <= set(range(16)):
            bad(f"vision_blocks must index EfficientNet-Lite0's 16 MBConv blocks, got {self.vision_blocks}")

    @property
    def attn_dim(self) -> int:
        return self.heads * self.head_dim

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MiniVLAConfig":
        known = {f.name: f for f in fields(cls)}
        unknown = set(d) - set(known)
        if unknown:
            raise ValueError(f"unknown MiniVLAConfig fields {sorted(unknown)}: checkpoint from a newer corevla?")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        kw.setdefault("text_film", False)  # checkpoints from before FiLM have none
        kw.setdefault("subgoal_horizons", ())  # ... nor a subgoal head
        kw.setdefault("colour_cells", 0)  # ... nor raw colour channels
        kw.setdefault("keypoint_heads", 0)  # ... nor keypoints
        kw.setdefault("keypoint_static", 0)
        kw.setdefault("state_token_to_expert", False)
        return cls(**kw)

    def digest(self) -> str:
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]


def parse_drop(spec: str) -> tuple[int, "re.Pattern[str]"]:
    """``"SOURCE=REGEX"`` (TrainConfig.drop_episodes) as (source index, compiled pattern)."""
    src, sep, rx = str(spec).partition("=")
    if not sep or not src.strip().isdigit() or not rx:
        raise ValueError(f"invalid TrainConfig: drop_episodes entry {spec!r} is not SOURCE=REGEX "
                         "(SOURCE = 0-based --data index, e.g. '0=^(stack|build) ')")
    try:
        return int(src), re.compile(rx)
    except re.error as e:
        raise ValueError(f"invalid TrainConfig: drop_episodes entry {spec!r}: bad regex ({e})") from e


def parse_weight(spec: str) -> tuple[int, float]:
    """``"SOURCE=W"`` (TrainConfig.source_weights) as (source index, weight > 0)."""
    src, sep, w = str(spec).partition("=")
    try:
        weight = float(w)
    except ValueError:
        weight = float("nan")
    if not sep or not src.strip().isdigit() or not (weight > 0 and math.isfinite(weight)):
        raise ValueError(f"invalid TrainConfig: source_weights entry {spec!r} is not SOURCE=W with W > 0 "
                         "(SOURCE = 0-based --data index, e.g. '0=2')")
    return int(src), weight


@dataclass(frozen=True)
class TrainConfig:
    """One training run (CPU). Same config + data + seed => same weights."""

    steps: int = 20_000
    batch_size: int = 64
    lr: float = 3e-4
    min_lr_frac: float = 0.1  # cosine decay from lr to min_lr_frac * lr
    warmup_steps: int = 500
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    ckpt_every: int = 1000  # periodic checkpoint (also written at the end)
    log_every: int = 50
    feature_batch: int = 32  # frames per frozen-encoder batch when caching features
    threads: int = 1  # torch threads
    keypoint_mask_weight: float = 0.1  # weight of the object-mask keypoint loss (with --object-masks)
    # slot 0 of live masks: "handled" = the cube the expert handles at that frame (a pyramid's
    # base first); "named" = only the instruction's named cube (labels of a base cube dropped)
    keypoint_slot0: str = "handled"
    # episodes left out of the batches: "SOURCE=REGEX" drops every episode of data source
    # SOURCE (0-based, in --data order) whose instruction matches REGEX (re.search), e.g.
    # "0=^(stack|build) " after the expert's rule for a skill has changed
    drop_episodes: tuple[str, ...] = ()
    # first frames of every fork snippet (demos.py) left out of the batches: the expert's
    # re-planned trajectory starts from rest, so their targets barely lead the arm (median
    # 0.007 rad over frames 0-3 against 0.05-0.07 over 4-11) and would teach a pause at
    # every query. A snippet keeps at least one frame.
    snippet_skip: int = 0
    # batch weights of the data sources: "SOURCE=W" draws each kept frame of SOURCE (0-based,
    # in --data order) W times as often as a frame of an unweighted source (W = 1), as if the
    # source were repeated W times; e.g. "0=2" keeps the other skills' clean demos from being
    # crowded out by many stack recordings. Empty: uniform over the kept frames.
    source_weights: tuple[str, ...] = ()
    model: MiniVLAConfig = field(default_factory=MiniVLAConfig)

    def __post_init__(self):
        for name in ("steps", "batch_size", "ckpt_every", "log_every", "feature_batch", "threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"invalid TrainConfig: {name} must be >= 1, got {getattr(self, name)}")
        if int(self.snippet_skip) < 0:
            raise ValueError(f"invalid TrainConfig: snippet_skip must be >= 0, got {self.snippet_skip}")
        if self.lr <= 0:
            raise ValueError(f"invalid TrainConfig: lr must be > 0, got {self.lr}")
        if self.keypoint_slot0 not in ("handled", "named"):
            raise ValueError(f"invalid TrainConfig: keypoint_slot0 must be 'handled' or 'named', got {self.keypoint_slot0!r}")
        object.__setattr__(self, "drop_episodes", tuple(str(s) for s in self.drop_episodes))
        for spec in self.drop_episodes:
            parse_drop(spec)
        object.__setattr__(self, "source_weights", tuple(str(s) for s in self.source_weights))
        seen = [parse_weight(spec)[0] for spec in self.source_weights]
        if len(set(seen)) != len(seen):
            raise ValueError(f"invalid TrainConfig: source_weights {list(self.source_weights)} weights a source twice")

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "model"}
        d["drop_episodes"] = list(self.drop_episodes)
        d["source_weights"] = list(self.source_weights)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        model = MiniVLAConfig.from_dict(d.pop("model"))
        return cls(model=model, **d)
