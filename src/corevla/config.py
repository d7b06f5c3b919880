"""CoRe hyperparameters: the paper's Table "CoRe hyperparameters" (LangSwitch column).

One frozen dataclass; the paper's symbol is in each comment. Change a value with
``dataclasses.replace(CoReConfig(), delta=0.14)``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass


# fields added after the first stores, with the value that leaves the digest unchanged (see
# CoReConfig.digest). anchor_space acts only in unchanged-instruction recoveries, which no
# digest-carrying artefact (switch manifests, detection banks) ever ran: its neutral value is
# today's default, "joint" (it was "tcp" when added in session 48, before the default moved).
ADDED_LATER = {"anchor_delta_tcp": 0.08, "anchor_space": "joint", "anchor_delta_q": 0.05}


@dataclass(frozen=True)
class CoReConfig:
    # Online suffix OOD detection (Eq. 2)
    detection_samples: int = 8  # K, mean-pooled
    n_consec: int = 3  # n_consec, 3-of-3 raw scores
    plateau_count: int = 5  # plateau backup: 5 consecutive queries ...
    plateau_frac: float = 0.9  # ... above 0.9 tau_k
    refractory_queries: int = 16  # refractory period between triggers
    tau_quantile: float = 0.95  # tau_k quantile on held-out successes
    bank_episodes_per_task: int = 50  # bank size (LS), successes only
    cov_ridge: float = 1e-2  # covariance ridge, Eq. 2
    bank_fit_fraction: float = 0.7  # fixed 70/30 fit / calibration split
    # Phase-aware recovery anchoring (Eq. 3-5)
    anchor_delta: float = 0.09  # delta (LS), normalised actions
    anchor_delta_tcp: float = 0.08  # delta (LB), metres of TCP deviation: unchanged instruction
    # where Eq. 4's unchanged-instruction d_t is taken: "joint" (Eq. 4 as written,
    # || q_clean - q_trace ||_2 over the arm joints: the xArm6 is not redundant) or "tcp" (the
    # paper's LIBERO form, FK'd TCP distance, for a redundant arm's nullspace drift)
    anchor_space: str = "joint"
    anchor_delta_q: float = 0.05  # delta in joint space, rad (our choice: epsilon's scale)
    # Counterfactual continuation (Eq. 6)
    d_prox: float = 0.02  # d_prox (LS), metres to object surface
    rollout_cap_ticks: int = 15  # rollout cap
    rollout_wall_s: float = 10.0  # rollout wall-clock cap
    # Probe-based minimal restoration (Eq. 7)
    eps_pos_xy: float = 0.03  # displaced eps_pos (xy), metres
    eps_pos_z: float = 0.005  # displaced eps_pos (z), metres
    eps_rot: float = 0.30  # displaced eps_rot, radians (quaternion angle)
    r_veto: float = 0.08  # forced-set r_veto, metres
    goal_radius: float = 0.06  # goal-region radius, metres
    subset_eps: float = 0.050  # epsilon, mean joint L2 (Eq. 7)
    # Physical realignment
    eps_verify: float = 0.03  # eps_verify, metres, one retry
    restore_cap_per_object: int = 1  # restore cap per object per episode
    gripper_ramp_steps: int = 20  # arm move: 20-step gripper ramp

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CoReConfig":
        """The config a stored ``to_dict`` describes (a bank's or a manifest's): fields this
        corevla does not know are ignored, missing ones take their defaults."""
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})

    def digest(self) -> str:
        """Short stable hash, recorded in manifests and banks. A field added after stores
        were written enters it only when it differs from its default, so those stores'
        hash stays valid."""
        d = {k: v for k, v in self.to_dict().items() if not (k in ADDED_LATER and v == ADDED_LATER[k])}
        blob = json.dumps(d, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]
