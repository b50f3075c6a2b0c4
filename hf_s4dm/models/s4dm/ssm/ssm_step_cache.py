"""What `setup_step` computes for the recurrence, and when it is rebuilt.

The rule, the cheapest one that is always right: **the step matrices belong to one rollout.** Every rollout
starts from `S4Layer.default_state` (and `S4DecisionModel.step` with `cache=None`, which reads every block's
transition the same way), and that checks them against the parameters as they are at that moment: the
parameters' values are compared with a copy taken when the matrices were built (`torch.equal`, exact, a few
microseconds), and any difference rebuilds them. A rollout never spans an optimiser step (`step` runs under
`no_grad`, in eval mode, between training steps), so whatever updated the weights before it (fused or foreach
AdamW, 8-bit optimisers, FSDP/DeepSpeed, `load_state_dict`, writes through `param.data`) is seen, and an
unchanged model pays nothing: building them again would cost one discretisation per layer per rollout (for
dplr, C = C̃ (I - Ā^l_max)^-1 over l_max frequencies: about 1 s a layer at H = 128, N = 64, l_max = 3072).

Within a rollout the parameter signature `(data_ptr, _version)` is a fast path that catches the changes it
can see (an in-place write that bumps `_version`, `.to()`); nothing relies on it for correctness: fused AdamW
and `param.data` writes leave `_version` alone.
"""

from __future__ import annotations

import torch
from torch import nn


def _parameters(module: nn.Module, recurse: bool) -> list:
    # `module.parameters()` walks named_parameters with a memo set; reading `_parameters` directly is several
    # times cheaper, and this check runs on every recurrent step.
    params = [p for p in module._parameters.values() if p is not None]
    if recurse:
        for child in module._modules.values():
            if child is not None:
                params += _parameters(child, recurse)
    return params


def _signature(module: nn.Module, recurse: bool) -> list:
    # A fast path only, never relied on: see the module docstring.
    return [(p.data_ptr(), p._version) for p in _parameters(module, recurse)]


class StepCache:
    """The discretised matrices of one kernel (tensors), and the parameter signature and values they were made
    from."""

    def __init__(self, recurse: bool = False) -> None:
        self.tensors: dict | None = None
        self._signature: list | None = None
        self._values: list | None = None
        self._recurse = recurse  # also watch the parameters of submodules

    def store(self, module: nn.Module, **tensors) -> None:
        self.tensors = tensors
        self._signature = _signature(module, self._recurse)
        self._values = [p.detach().clone() for p in _parameters(module, self._recurse)]

    def same_values(self, module: nn.Module) -> bool:
        """True when `module`'s parameters equal, exactly, the ones `store` saw (whatever wrote them since)."""
        params = _parameters(module, self._recurse)
        if self.tensors is None or self._values is None or len(params) != len(self._values):
            return False
        return all(
            p.shape == v.shape and p.dtype == v.dtype and p.device == v.device and torch.equal(p, v)
            for p, v in zip(params, self._values)
        )

    def fresh(self, module: nn.Module) -> bool:
        """True when `store` ran after the last change to `module`'s own parameters (and its submodules' with
        `recurse`)."""
        return self.tensors is not None and self._signature == _signature(module, self._recurse)
