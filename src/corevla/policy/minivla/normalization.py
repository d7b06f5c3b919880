"""State and action normalisation of minivla.

The action expert models the chunk in a normalised target space:
- arm dimensions ``j < relative_dims``: the absolute joint target minus the current joint
  angle, ``a_{t+i, j} - q_{t, j}`` (pi0's "delta transform" of absolute joint actions);
- the remaining dimensions (the gripper): the absolute target;
then z-scored per dimension with statistics over every frame and chunk position of the
training set. Outputs are mapped back to absolute targets for a ``pd_joint_pos``
controller. The statistics of the raw absolute actions are kept as well: CoRe's anchor
divergence (Eq. 4, LangSwitch) compares std-normalised actions.
"""

from __future__ import annotations

import numpy as np
import torch

STD_FLOOR = 1e-3  # a constant dimension (std 0) is scaled by this instead of dividing by 0

STAT_NAMES = ("state_mean", "state_std", "target_mean", "target_std", "action_mean", "action_std")


class Normalizer:
    """Mean/std statistics; tensors are float32 of shape [dim]."""

    def __init__(self, relative_dims: int, **stats: torch.Tensor):
        missing = [n for n in STAT_NAMES if n not in stats]
        if missing:
            raise ValueError(f"normalisation statistics {missing} are missing from the checkpoint")
        self.relative_dims = int(relative_dims)
        for n in STAT_NAMES:
            t = torch.as_tensor(stats[n], dtype=torch.float32).reshape(-1)
            if not torch.all(torch.isfinite(t)):
                raise ValueError(f"normalisation statistic {n} is not finite: {t}")
            setattr(self, n, t)

    # ----------------------------------------------------------------- fitting
    @classmethod
    def fit(cls, state: np.ndarray, action: np.ndarray, chunk_index: np.ndarray, relative_dims: int) -> "Normalizer":
        """Statistics from a training set: state [N,S], action [M,A], chunk_index [N,H] (rows
        of ``action``; row j of frame i's chunk is chunk_index[i, j], its own action at j = 0),
        so a subset of frames is given by its state rows and chunk_index rows."""
        s = np.asarray(state, dtype=np.float64)
        chunks = np.asarray(action, dtype=np.float64)[chunk_index]  # [N, H, A]
        a = np.ascontiguousarray(chunks[:, 0])  # each frame's own action
        target = _relative(chunks, s, relative_dims)
        flat = target.reshape(-1, a.shape[1])
        return cls(
            relative_dims,
            state_mean=torch.from_numpy(s.mean(0)),
            state_std=torch.from_numpy(np.maximum(s.std(0), STD_FLOOR)),
            target_mean=torch.from_numpy(flat.mean(0)),
            target_std=torch.from_numpy(np.maximum(flat.std(0), STD_FLOOR)),
            action_mean=torch.from_numpy(a.mean(0)),
            action_std=torch.from_numpy(np.maximum(a.std(0), STD_FLOOR)),
        )

    # -------------------------------------------------------------- transforms
    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state - self.state_mean) / self.state_std

    def chunk_to_target(self, chunk: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Absolute chunk [..., H, A] with state [..., S] -> normalised targets [..., H, A]."""
        return (_relative(chunk, state, self.relative_dims) - self.target_mean) / self.target_std

    def target_to_chunk(self, target: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`chunk_to_target`: normalised targets -> absolute actions."""
        x = target * self.target_std + self.target_mean
        r = self.relative_dims
        if r:
            x = torch.cat([x[..., :r] + state[..., None, :r], x[..., r:]], dim=-1)
        return x

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {n: getattr(self, n).clone() for n in STAT_NAMES}


def _relative(chunk, state, r: int):
    """Arm dims of an absolute chunk [..., H, A] made relative to the state [..., S]."""
    if not r:
        return chunk
    if isinstance(chunk, np.ndarray):
        return np.concatenate([chunk[..., :r] - state[..., None, :r], chunk[..., r:]], axis=-1)
    return torch.cat([chunk[..., :r] - state[..., None, :r], chunk[..., r:]], dim=-1)
