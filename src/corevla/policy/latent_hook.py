"""The suffix latent h_t of any torch VLA, without touching the model's code.

Paper, Sec. "Online Suffix OOD Detection": h_t is the action expert's last hidden state
before motor decoding. In a flow-matching or diffusion head that state is the input of the
module that decodes actions (``action_out_proj`` in pi0, pi0.5, SmolVLA and minivla;
``action_decoder`` in GR00T and X-VLA), and that module runs once per denoising step. A
forward pre-hook on it keeps each step's input; :meth:`SuffixLatentHook.pooled` takes the
action tokens (the last H of the sequence), mean-pools them over the chunk, and keeps the
final step (``steps="last"``, as the LeRobot adapter does) or averages the steps
(``steps="all"``, minivla's ``latent_pool="all"``): one [K, D] row per sample.
"""

from __future__ import annotations

import torch

STEP_POOLS = ("last", "all")


class SuffixLatentHook:
    """A forward pre-hook on the one module of ``model`` named ``module_name`` (or ending in
    ``.module_name``). Call :meth:`clear` before each query and :meth:`pooled` after it."""

    def __init__(self, model: torch.nn.Module, module_name: str):
        found = [(n, m) for n, m in model.named_modules() if n == module_name or n.endswith("." + module_name)]
        if len(found) != 1:
            raise ValueError(f"expected one module named {module_name!r} (the module that decodes actions), found "
                             f"{[n for n, _ in found] or 'none'}; pass the name of your action head's output layer")
        self.name = found[0][0]
        self._inputs: list[torch.Tensor] = []
        self._handle = found[0][1].register_forward_pre_hook(self._keep, with_kwargs=True)

    def _keep(self, module, args, kwargs) -> None:
        x = args[0] if args else next(iter(kwargs.values()), None)
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{self.name} was called without a tensor input; the suffix latent is the "
                            "tensor the action-decoding module receives: hook that module instead")
        self._inputs.append(x.detach())

    def clear(self) -> None:
        self._inputs.clear()

    def pooled(self, chunk_length: int, steps: str = "last") -> torch.Tensor:
        """[N, D]: the decoded module's input over its last ``chunk_length`` tokens, mean over
        the chunk, at the last call (``steps="last"``) or averaged over the calls (``"all"``)."""
        if steps not in STEP_POOLS:
            raise ValueError(f"steps must be one of {STEP_POOLS}, got {steps!r}")
        if not self._inputs:
            raise RuntimeError(f"the pre-hook on {self.name} never fired: the query did not decode actions through it")
        last = self._inputs[-1]
        if last.ndim != 3 or last.shape[1] < chunk_length:
            raise ValueError(f"{self.name} received a {tuple(last.shape)} input; the suffix latent needs "
                             f"[N, tokens >= {chunk_length}, D] (the chunk's action tokens last): hook the "
                             "module that decodes the action tokens, or pass that head's chunk length")
        per_step = [x[:, -chunk_length:].float().mean(dim=1) for x in self._inputs]
        return per_step[-1] if steps == "last" else torch.stack(per_step).mean(dim=0)

    def remove(self) -> None:
        self._handle.remove()
