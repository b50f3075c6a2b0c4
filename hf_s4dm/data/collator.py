"""DecisionTrajectoryCollator: K-step segments of a `TrajectoryDataset`, padded, as the batch every model trains on.

Batch keys = the forward arguments of S4DecisionModel and transformers.DecisionTransformerModel plus `labels`:
states (B, K, state_dim), actions (B, K, act_dim), rewards (B, K, 1), returns_to_go (B, K, 1), timesteps
(B, K) long, attention_mask (B, K) long (1 = real step), labels (B, K, act_dim) = the target actions.

The dataset (trajectories.py) flattens the episodes and owns their statistics and index; the collator only cuts
and pads. As the Decision Transformer reference (kzl/decision-transformer, gym/experiment.py): timesteps are
clipped to max_ep_len - 1; padding is on the left with actions −10 and mask 0. Departure: padded states are 0
after normalisation (the reference pads with 0 first and normalises after, giving −mean/std); padded steps are
masked either way, and 0 keeps them the same for every dataset.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import datasets
import numpy as np
import torch

from ..checks import is_int_at_least
from .segments import Sampling, TrajectorySegments
from .trajectories import SAMPLINGS, TrajectoryDataset, discounted_returns_to_go

ACTION_PAD = -10.0
BATCH_KEYS = ("states", "actions", "rewards", "returns_to_go", "timesteps", "attention_mask", "labels")
PADDING_SIDES = ("left", "right")  # left: the DT reference
_WHERE = "DecisionTrajectoryCollator"


class DecisionTrajectoryCollator:
    """Turns rows {"episode", "start"} (from `segments()`) into padded, normalised batches of tensors.

    `episodes`: a `TrajectoryDataset`, or an episode `datasets.Dataset`, flattened here into one with
    `return_scale`, `gamma`, `state_mean`, `state_std` and `env_id` (see TrajectoryDataset).
    `context_length` K (20, as DT) or None for whole episodes (S4DM), padded to the batch's longest.
    `padding_side` "left" (DT reference) or "right"; `sampling` and `seed` are those of `segments()`.
    Raises ValueError for bad arguments or bad episodes (naming the episode index and field).
    """

    def __init__(
        self,
        episodes: datasets.Dataset | TrajectoryDataset,
        context_length: int | None = 20,
        padding_side: Literal["left", "right"] = "left",
        return_scale: float = 1000.0,
        gamma: float = 1.0,
        max_ep_len: int = 1000,
        sampling: Sampling = "length",
        seed: int = 0,
        state_mean: Sequence[float] | None = None,
        state_std: Sequence[float] | None = None,
        env_id: str | None = None,
    ) -> None:
        if context_length is not None and not is_int_at_least(context_length):
            raise ValueError(
                f"{_WHERE}: context_length must be a positive int or None (whole episodes), got {context_length!r}"
            )
        if padding_side not in PADDING_SIDES:
            raise ValueError(f"{_WHERE}: padding_side must be 'left' or 'right', got {padding_side!r}")
        if not is_int_at_least(max_ep_len):
            raise ValueError(f"{_WHERE}: max_ep_len must be a positive int, got {max_ep_len!r}")
        if sampling not in SAMPLINGS:
            raise ValueError(f"{_WHERE}: sampling must be 'length' or 'uniform', got {sampling!r}")
        self.data = (
            episodes
            if isinstance(episodes, TrajectoryDataset)
            else TrajectoryDataset(episodes, return_scale, gamma, state_mean, state_std, env_id, where=_WHERE)
        )
        self.context_length, self.padding_side, self.max_ep_len = context_length, padding_side, max_ep_len
        self.sampling, self.seed = sampling, seed

    # the dataset's facts, for the Trainer script and the tests
    state_dim = property(lambda self: self.data.state_dim)
    act_dim = property(lambda self: self.data.act_dim)
    state_mean = property(lambda self: self.data.state_mean)
    state_std = property(lambda self: self.data.state_std)
    lengths = property(lambda self: self.data.lengths)
    n_episodes = property(lambda self: self.data.n_episodes)
    normalization = property(lambda self: self.data.normalization)
    env_id = property(lambda self: self.data.env_id)
    return_scale = property(lambda self: self.data.return_scale)

    def segments(self, n_samples: int, seed: int | None = None) -> TrajectorySegments:
        """The `train_dataset` for the Trainer: `n_samples` seeded (episode, start) draws (see segments.py).

        Use n_samples = max_steps × per-device batch × processes for a run that never repeats a draw.
        """
        return self.data.segments(
            n_samples, self.seed if seed is None else seed, self.sampling, self.context_length is None
        )

    def __call__(self, rows: Sequence[Mapping[str, Any]]) -> dict[str, torch.Tensor]:
        """The batch for rows {"episode", "start"}: the BATCH_KEYS tensors, K steps (or the longest episode)."""
        data = self.data
        episodes, starts = data.locate(rows, where=_WHERE)
        remaining = data.lengths[episodes] - starts  # (B,)
        K = self.context_length if self.context_length is not None else int(remaining.max())
        n_real = np.minimum(remaining, K)  # (B,)
        slot = np.arange(K)[None, :]  # (1, K)
        # Position of each slot within its segment; real steps are 0 <= pos < n_real.
        pos = (
            slot - (K - n_real)[:, None]
            if self.padding_side == "left"
            else np.broadcast_to(slot, (len(rows), K))
        )
        mask = (pos >= 0) & (pos < n_real[:, None])  # (B, K)
        step = starts[:, None] + np.clip(pos, 0, (n_real - 1)[:, None])  # (B, K) step within the episode
        index = data.offsets[episodes][:, None] + step  # (B, K) row in the flat arrays

        states = np.where(mask[..., None], data.states[index], 0.0)  # (B, K, state_dim)
        actions = np.where(mask[..., None], data.actions[index], ACTION_PAD)  # (B, K, act_dim)
        rewards = np.where(mask, data.rewards[index], 0.0)[..., None]  # (B, K, 1)
        returns_to_go = np.where(mask, data.returns_to_go[index], 0.0)[..., None]  # (B, K, 1)
        timesteps = np.where(mask, np.minimum(step, self.max_ep_len - 1), 0)  # (B, K)
        actions_t = torch.from_numpy(actions.astype(np.float32))
        return {
            "states": torch.from_numpy(states.astype(np.float32)),
            "actions": actions_t,
            "rewards": torch.from_numpy(rewards.astype(np.float32)),
            "returns_to_go": torch.from_numpy(returns_to_go.astype(np.float32)),
            "timesteps": torch.from_numpy(timesteps.astype(np.int64)),
            "attention_mask": torch.from_numpy(mask.astype(np.int64)),
            # Padded targets stay −10 like the padded inputs: a loss that forgot the mask shows it at once.
            "labels": actions_t.clone(),
        }

    def write_to_config(self, config: Any) -> Any:
        """Write state_mean, state_std (with the +1e-6), return_scale, env_id and context_length into a config.

        Works for S4DecisionConfig, transformers.DecisionTransformerConfig and the BC config, so a checkpoint
        evaluates without its dataset. Returns the config. Raises ValueError when config.state_dim / act_dim
        differ from the data, or config.max_ep_len / max_length are too small for the collator's timesteps /
        context.
        """
        where = f"{type(config).__name__} vs dataset{f' of {self.env_id}' if self.env_id else ''}"
        for name, data_dim in (("state_dim", self.state_dim), ("act_dim", self.act_dim)):
            if getattr(config, name, None) != data_dim:
                raise ValueError(
                    f"{where}: config.{name}={getattr(config, name, None)!r} but the episodes have {data_dim} "
                    f"dims per step; build the config with {name}={data_dim}"
                )
        config_ep_len = getattr(config, "max_ep_len", None)
        if config_ep_len is not None and config_ep_len < self.max_ep_len:
            raise ValueError(
                f"{where}: config.max_ep_len={config_ep_len} < the collator's max_ep_len={self.max_ep_len}; "
                "timesteps would overflow the timestep embedding"
            )
        longest = self.context_length or int(self.lengths.max())
        config_len = getattr(config, "max_length", None)
        if isinstance(config_len, int) and config_len < longest:
            raise ValueError(
                f"{where}: config.max_length={config_len} < the longest context {longest} the collator produces; "
                "raise max_length or lower context_length"
            )
        self.data.normalization.save_to(config)
        config.env_id = self.env_id
        # The training context in environment steps (0 = whole episodes): the evaluator acts with the same one.
        config.context_length = int(self.context_length or 0)
        return config


__all__ = ["BATCH_KEYS", "DecisionTrajectoryCollator", "discounted_returns_to_go"]
