"""What `setup_step` computes once for the recurrence, and a check that it still matches the parameters."""

from __future__ import annotations

import torch
from torch import nn


def _signature(module: nn.Module) -> tuple:
    # An optimizer step, load_state_dict or any in-place write bumps `_version`; `.to()` or replacing the
    # parameter changes `data_ptr`. Writes through `param.data` bypass both: call setup_step() after those.
    return tuple((p.data_ptr(), p._version, p.device, p.dtype) for p in module.parameters(recurse=False))


class StepCache:
    """The discretised matrices of one kernel (tensors) and the parameter signature they were made from."""

    def __init__(self) -> None:
        self.tensors: dict[str, torch.Tensor] | None = None
        self._signature: tuple | None = None

    def store(self, module: nn.Module, **tensors: torch.Tensor) -> None:
        self.tensors = tensors
        self._signature = _signature(module)

    def fresh(self, module: nn.Module) -> bool:
        """True when `store` ran after the last change to `module`'s own parameters."""
        return self.tensors is not None and self._signature == _signature(module)
