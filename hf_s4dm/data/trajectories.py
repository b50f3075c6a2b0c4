"""TrajectoryDataset: a dataset's episodes flattened once over all steps, with their statistics and index.

Everything a batch needs lives in flat arrays, so a batch is one gather (B, K) -> (B, K, d): states already
normalised with the training data's `Normalization` (mean and std + 1e-6), actions, rewards, and the
(discounted) returns-to-go from each step to the episode's end divided by `return_scale`, as the Decision
Transformer reference computes them. `lengths` and `offsets` index the episodes; `locate` checks the
{"episode", "start"} rows the Trainer hands the collator; `segments` draws those rows.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import datasets
import numpy as np

from ..models.normalization import Normalization
from .episodes import get_metadata
from .iteration import iter_episodes
from .segments import Sampling, TrajectorySegments
from .validation import STEP_FIELDS, validate_episode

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


class TrajectoryDataset:
    """The episodes of `episodes` (an episode `datasets.Dataset`: from_minari, from_hub) as flat arrays.

    `state_mean`/`state_std` default to the episodes' own statistics (std + 1e-6; pass the training data's for
    held-out episodes); `env_id` to the dataset's metadata. `gamma` 1.0 = undiscounted returns-to-go. Raises
    ValueError for bad arguments or bad episodes (naming the episode index and field).
    """

    def __init__(
        self,
        episodes: datasets.Dataset,
        return_scale: float = 1000.0,
        gamma: float = 1.0,
        state_mean: Sequence[float] | None = None,
        state_std: Sequence[float] | None = None,
        env_id: str | None = None,
        where: str = "TrajectoryDataset",
    ) -> None:
        if not (isinstance(return_scale, (int, float)) and np.isfinite(return_scale) and return_scale > 0):
            raise ValueError(f"{where}: return_scale must be a positive number, got {return_scale!r}")
        if not (isinstance(gamma, (int, float)) and 0.0 < gamma <= 1.0):
            raise ValueError(f"{where}: gamma must be in (0, 1], got {gamma!r}")
        if not isinstance(episodes, datasets.Dataset):
            raise ValueError(
                f"{where}: episodes must be an episode datasets.Dataset (from_minari, from_hub), "
                f"got {type(episodes).__name__}"
            )
        metadata = get_metadata(episodes)
        source = metadata.get("source", "episodes")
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
            raise ValueError(f"{where}: {source} has no episodes; collect or load some first")
        self.state_dim, self.act_dim = state_dim, act_dim
        states = np.concatenate(observations)  # (N, state_dim)
        if state_mean is None or state_std is None:
            norm = Normalization.of_states(states, return_scale)
        else:
            mean, std = np.asarray(state_mean, dtype=np.float64), np.asarray(state_std, dtype=np.float64)
            if mean.shape != (self.state_dim,) or std.shape != (self.state_dim,) or (std <= 0).any():
                raise ValueError(
                    f"{where}: state_mean/state_std need {self.state_dim} entries (std > 0), "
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
        self.return_scale, self.gamma = float(return_scale), float(gamma)
        self.env_id = env_id if env_id is not None else metadata.get("env_id")

    @property
    def n_episodes(self) -> int:
        return len(self.lengths)

    def segments(
        self, n_samples: int, seed: int = 0, sampling: Sampling = "length", whole_episodes: bool = False
    ) -> TrajectorySegments:
        """`n_samples` seeded (episode, start) draws over these episodes (see segments.py)."""
        return TrajectorySegments(self.lengths, n_samples, seed=seed, sampling=sampling, whole_episodes=whole_episodes)

    def locate(self, rows: Sequence[Mapping[str, Any]], where: str = "TrajectoryDataset") -> tuple[np.ndarray, np.ndarray]:
        """(episodes (B,), starts (B,)) of rows {"episode", "start"}, checked against the episodes' lengths."""
        if len(rows) == 0:
            raise ValueError(f"{where}: empty batch")
        try:
            episodes = np.asarray([int(r["episode"]) for r in rows], dtype=np.int64)  # (B,)
            starts = np.asarray([int(r.get("start", 0)) for r in rows], dtype=np.int64)  # (B,)
        except (KeyError, TypeError, AttributeError):
            raise ValueError(
                f"{where}: rows must be {{'episode': int, 'start': int}}; pass "
                f"collator.segments(n_samples) as the Trainer's train_dataset (got a row like {rows[0]!r:.200})"
            ) from None
        bad = np.flatnonzero((episodes < 0) | (episodes >= self.n_episodes))
        if len(bad):
            raise ValueError(f"{where}: episode index {episodes[bad[0]]} out of range [0, {self.n_episodes})")
        bad = np.flatnonzero((starts < 0) | (starts >= self.lengths[episodes]))
        if len(bad):
            e = episodes[bad[0]]
            raise ValueError(f"{where}: episode {e}: start {starts[bad[0]]} outside its {self.lengths[e]} steps")
        return episodes, starts


__all__ = ["SAMPLINGS", "TrajectoryDataset", "discounted_returns_to_go"]
