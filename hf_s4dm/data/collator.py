"""DecisionTrajectoryCollator: K-step segments of episodes as the batch every model trains on.

Batch keys = the forward arguments of S4DecisionModel and transformers.DecisionTransformerModel plus `labels`:
states (B, K, state_dim), actions (B, K, act_dim), rewards (B, K, 1), returns_to_go (B, K, 1), timesteps
(B, K) long, attention_mask (B, K) long (1 = real step), labels (B, K, act_dim) = the target actions.

As the Decision Transformer reference (kzl/decision-transformer, gym/experiment.py): returns-to-go are the
undiscounted sum of the rewards from t to the episode's end (also before the segment's end), divided by
`return_scale`; states are normalised with the dataset mean and std + 1e-6; timesteps are clipped to
max_ep_len - 1; padding is on the left with actions −10 and mask 0. Departure: padded states are 0 after
normalisation (the reference pads with 0 first and normalises after, giving −mean/std); padded steps are
masked either way, and 0 keeps them the same for every dataset.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import datasets
import numpy as np
import torch

from ..models.normalization import Normalization
from .episodes import get_metadata
from .iteration import iter_episodes
from .segments import Sampling, TrajectorySegments
from .validation import STEP_FIELDS, validate_episode

ACTION_PAD = -10.0
BATCH_KEYS = ("states", "actions", "rewards", "returns_to_go", "timesteps", "attention_mask", "labels")
PADDING_SIDES = ("left", "right")  # left: the DT reference
SAMPLINGS = ("length", "uniform")  # episodes drawn ∝ length (DT reference) or uniformly


def discounted_returns_to_go(rewards: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """R̂_t = Σ_{t' ≥ t} γ^(t'−t) r_t' for one episode's rewards (T,); returns (T,) float64."""
    rewards = np.asarray(rewards, dtype=np.float64)
    if gamma == 1.0:
        return np.cumsum(rewards[::-1])[::-1].copy()
    out = np.empty_like(rewards)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gamma * acc
        out[t] = acc
    return out


class DecisionTrajectoryCollator:
    """Turns rows {"episode", "start"} (from `segments()`) into padded, normalised batches of tensors.

    `context_length` K (20, as DT) or None for whole episodes (S4DM), padded to the batch's longest.
    `padding_side` "left" (DT reference) or "right". `gamma` 1.0 = undiscounted returns-to-go.
    `state_mean`/`state_std` default to the dataset's (std + 1e-6); `env_id` to the dataset's metadata.
    Raises ValueError for bad arguments or bad episodes (naming the episode index and field).
    """

    def __init__(
        self,
        episodes: datasets.Dataset,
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
        if context_length is not None and (
            isinstance(context_length, bool) or not isinstance(context_length, int) or context_length < 1
        ):
            raise ValueError(
                f"DecisionTrajectoryCollator: context_length must be a positive int or None (whole "
                f"episodes), got {context_length!r}"
            )
        if padding_side not in PADDING_SIDES:
            raise ValueError(
                f"DecisionTrajectoryCollator: padding_side must be 'left' or 'right', got {padding_side!r}"
            )
        if not (isinstance(return_scale, (int, float)) and np.isfinite(return_scale) and return_scale > 0):
            raise ValueError(
                f"DecisionTrajectoryCollator: return_scale must be a positive number, got {return_scale!r}"
            )
        if not (isinstance(gamma, (int, float)) and 0.0 < gamma <= 1.0):
            raise ValueError(f"DecisionTrajectoryCollator: gamma must be in (0, 1], got {gamma!r}")
        if isinstance(max_ep_len, bool) or not isinstance(max_ep_len, int) or max_ep_len < 1:
            raise ValueError(
                f"DecisionTrajectoryCollator: max_ep_len must be a positive int, got {max_ep_len!r}"
            )
        if sampling not in SAMPLINGS:
            raise ValueError(
                f"DecisionTrajectoryCollator: sampling must be 'length' or 'uniform', got {sampling!r}"
            )
        if not isinstance(episodes, datasets.Dataset):
            raise ValueError(
                f"DecisionTrajectoryCollator: episodes must be an episode datasets.Dataset (from_minari, from_hub), "
                f"got {type(episodes).__name__}"
            )
        metadata = get_metadata(episodes)
        source = metadata.get("source", "episodes")
        # Everything a batch needs, flattened once over all steps: a batch is then a gather (B, K) -> (B, K, d).
        # One pass: validation hands back the checked float32 arrays.
        observations, actions, rewards, returns_to_go, lengths = [], [], [], [], []
        state_dim = act_dim = None
        for index, row in enumerate(iter_episodes(episodes, STEP_FIELDS)):
            arrays = validate_episode(index, row, state_dim, act_dim, source=source)
            state_dim, act_dim = arrays["observations"].shape[1], arrays["actions"].shape[1]
            observations.append(arrays["observations"])
            actions.append(arrays["actions"])
            rewards.append(arrays["rewards"])
            returns_to_go.append(discounted_returns_to_go(arrays["rewards"], gamma))
            lengths.append(len(arrays["rewards"]))
        if not lengths:
            raise ValueError(
                f"DecisionTrajectoryCollator: {source} has no episodes; collect or load some first"
            )
        self.state_dim, self.act_dim = state_dim, act_dim
        states = np.concatenate(observations)  # (N, state_dim)
        if state_mean is None or state_std is None:
            norm = Normalization.of_states(states, return_scale)
        else:
            mean, std = np.asarray(state_mean, dtype=np.float64), np.asarray(state_std, dtype=np.float64)
            if mean.shape != (self.state_dim,) or std.shape != (self.state_dim,) or (std <= 0).any():
                raise ValueError(
                    f"DecisionTrajectoryCollator: state_mean/state_std need {self.state_dim} entries (std > 0), "
                    f"got shapes {mean.shape}/{std.shape}"
                )
            norm = Normalization(mean, std, return_scale)
        self.normalization = norm  # what the model's config gets: the policy scales its inputs with it
        mean, std = np.asarray(norm.state_mean), np.asarray(norm.state_std)  # (state_dim,) float64
        self.state_mean, self.state_std = mean, std  # state_std includes the +1e-6
        self.states = ((states - mean) / std).astype(np.float32)  # (N, state_dim)
        self.actions = np.concatenate(actions)  # (N, act_dim)
        self.rewards = np.concatenate(rewards)  # (N,)
        self.returns_to_go = (np.concatenate(returns_to_go) / return_scale).astype(np.float32)  # (N,)
        self.lengths = np.asarray(lengths, dtype=np.int64)  # (E,)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])  # (E + 1,)

        self.context_length, self.padding_side = context_length, padding_side
        self.return_scale, self.gamma, self.max_ep_len = float(return_scale), float(gamma), max_ep_len
        self.sampling, self.seed = sampling, seed
        self.env_id = env_id if env_id is not None else metadata.get("env_id")

    @property
    def n_episodes(self) -> int:
        return len(self.lengths)

    def segments(self, n_samples: int, seed: int | None = None) -> TrajectorySegments:
        """The `train_dataset` for the Trainer: `n_samples` seeded (episode, start) draws (see segments.py).

        Use n_samples = max_steps × per-device batch × processes for a run that never repeats a draw.
        """
        return TrajectorySegments(
            self.lengths,
            n_samples,
            seed=self.seed if seed is None else seed,
            sampling=self.sampling,
            whole_episodes=self.context_length is None,
        )

    def _rows(self, rows: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
        if len(rows) == 0:
            raise ValueError("DecisionTrajectoryCollator: empty batch")
        try:
            episodes = np.asarray([int(r["episode"]) for r in rows], dtype=np.int64)  # (B,)
            starts = np.asarray([int(r.get("start", 0)) for r in rows], dtype=np.int64)  # (B,)
        except (KeyError, TypeError, AttributeError):
            raise ValueError(
                "DecisionTrajectoryCollator: rows must be {'episode': int, 'start': int}; pass "
                f"collator.segments(n_samples) as the Trainer's train_dataset (got a row like {rows[0]!r:.200})"
            ) from None
        bad = np.flatnonzero((episodes < 0) | (episodes >= self.n_episodes))
        if len(bad):
            raise ValueError(
                f"DecisionTrajectoryCollator: episode index {episodes[bad[0]]} out of range [0, {self.n_episodes})"
            )
        bad = np.flatnonzero((starts < 0) | (starts >= self.lengths[episodes]))
        if len(bad):
            e = episodes[bad[0]]
            raise ValueError(
                f"DecisionTrajectoryCollator: episode {e}: start {starts[bad[0]]} outside its {self.lengths[e]} steps"
            )
        return episodes, starts

    def __call__(self, rows: Sequence[Mapping[str, Any]]) -> dict[str, torch.Tensor]:
        """The batch for rows {"episode", "start"}: the BATCH_KEYS tensors, K steps (or the longest episode)."""
        episodes, starts = self._rows(rows)
        remaining = self.lengths[episodes] - starts  # (B,)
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
        index = self.offsets[episodes][:, None] + step  # (B, K) row in the flat arrays

        states = np.where(mask[..., None], self.states[index], 0.0)  # (B, K, state_dim)
        actions = np.where(mask[..., None], self.actions[index], ACTION_PAD)  # (B, K, act_dim)
        rewards = np.where(mask, self.rewards[index], 0.0)[..., None]  # (B, K, 1)
        returns_to_go = np.where(mask, self.returns_to_go[index], 0.0)[..., None]  # (B, K, 1)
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
        self.normalization.save_to(config)
        config.env_id = self.env_id
        # The training context in environment steps (0 = whole episodes): the evaluator acts with the same one.
        config.context_length = int(self.context_length or 0)
        return config


__all__ = ["BATCH_KEYS", "DecisionTrajectoryCollator", "discounted_returns_to_go"]
