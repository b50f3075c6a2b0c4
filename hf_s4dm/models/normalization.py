"""How a policy's inputs are scaled, in training and when it acts: one object, saved in the checkpoint's config.

States enter every model as (s − state_mean) / state_std (the training data's statistics, std + 1e-6), and
returns-to-go divided by `return_scale` (the env spec's, e.g. 1000 for Hopper). The collator computes them from
the training episodes and writes them into the model's config (`save_to`); `DecisionPolicy` reads them back
(`from_config`) and refuses a checkpoint that has none, since guessing mean 0 / std 1 would act on inputs the
model never saw. Why config fields and not a processor file or buffers: README, "Design notes".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

STATE_STD_EPS = 1e-6
FIELDS = ("state_mean", "state_std", "return_scale")


@dataclass(frozen=True)
class Normalization:
    """State mean and std (state_dim each, std > 0) and the return scale (> 0)."""

    state_mean: tuple[float, ...]
    state_std: tuple[float, ...]
    return_scale: float

    def __post_init__(self) -> None:
        mean, std = np.asarray(self.state_mean, dtype=np.float64), np.asarray(self.state_std, dtype=np.float64)
        if mean.ndim != 1 or mean.shape != std.shape or not np.isfinite(mean).all() or not (std > 0).all():
            raise ValueError(
                f"Normalization: state_mean and state_std need one finite entry per state dimension (std > 0), "
                f"got shapes {mean.shape} / {std.shape}"
            )
        scale = self.return_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"Normalization: return_scale must be a positive number, got {scale!r}")
        object.__setattr__(self, "state_mean", tuple(float(x) for x in mean))
        object.__setattr__(self, "state_std", tuple(float(x) for x in std))
        object.__setattr__(self, "return_scale", float(scale))

    @classmethod
    def of_states(cls, states: np.ndarray, return_scale: float) -> Normalization:
        """The statistics of `states` (N, state_dim): mean and std over the steps (float64), std + 1e-6."""
        states = np.asarray(states)
        return cls(
            states.mean(0, dtype=np.float64),
            states.std(0, dtype=np.float64) + STATE_STD_EPS,
            return_scale,
        )

    @classmethod
    def from_config(
        cls,
        config: Any,
        state_mean: Sequence[float] | None = None,
        state_std: Sequence[float] | None = None,
        return_scale: float | None = None,
    ) -> Normalization:
        """The statistics saved in `config` (config.json's state_mean, state_std, return_scale), each replaced by the
        value given here when one is. Raises ValueError naming what is missing and what to pass."""
        given = {"state_mean": state_mean, "state_std": state_std, "return_scale": return_scale}
        values = {k: v if v is not None else getattr(config, k, None) for k, v in given.items()}
        missing = [k for k in FIELDS if values[k] is None]
        if missing:
            name = getattr(config, "_name_or_path", None) or type(config).__name__
            what = {"state_mean": "the training data's state mean", "state_std": "its state std",
                    "return_scale": "the returns-to-go divisor, e.g. 1000 for the MuJoCo tasks"}  # fmt: skip
            raise ValueError(
                f"{name}: the checkpoint's config has no {', '.join(missing)}, which the model's inputs were scaled "
                f"with in training; pass {', '.join(f'{k}=...' for k in missing)} "
                f"({'; '.join(what[k] for k in missing)})"
            )
        norm = cls(values["state_mean"], values["state_std"], values["return_scale"])
        state_dim = getattr(config, "state_dim", None)
        if state_dim is not None and len(norm.state_mean) != state_dim:
            raise ValueError(
                f"state_mean / state_std have {len(norm.state_mean)} entries but the model's state_dim is {state_dim}"
            )
        return norm

    def save_to(self, config: Any) -> Any:
        """Write the three fields into `config` (any PretrainedConfig, the stock DecisionTransformerConfig too)."""
        config.state_mean = list(self.state_mean)
        config.state_std = list(self.state_std)
        config.return_scale = self.return_scale
        return config
