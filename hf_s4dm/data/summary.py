"""Dataset summary: episodes, steps, returns (seed 000 Table 1's "Target Max / Mean") and state statistics.

The summary accounts for every episode: `n_episodes` is the number of rows, and the per-policy counts and the
terminated / truncated / open counts each add up to it.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import datasets
import numpy as np

from .iteration import iter_episodes


@dataclass(frozen=True)
class DatasetSummary:
    """What `hf-s4dm data info` prints and what an episode dataset carries in its metadata."""

    n_episodes: int
    n_steps: int
    state_dim: int
    act_dim: int
    return_max: float
    return_mean: float
    return_min: float
    return_std: float
    length_min: int
    length_mean: float
    length_max: int
    n_terminated: int  # episodes whose last step is a termination
    n_truncated: int  # episodes cut by a time limit (last step truncated, not terminated)
    n_open: int  # episodes that end with neither flag (e.g. a dataset that stops mid-episode)
    policies: dict[str, int] = field(
        default_factory=dict
    )  # episodes per behaviour policy ("unknown" if None)
    state_mean: list[float] = field(default_factory=list)  # over all steps, the collator's normalisation
    state_std: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def format(self) -> str:
        """A human-readable table (one `key  value` line each; state statistics shortened)."""
        lines = [
            f"episodes        {self.n_episodes}",
            f"steps           {self.n_steps}",
            f"state_dim       {self.state_dim}",
            f"act_dim         {self.act_dim}",
            f"return max      {self.return_max:.3f}",
            f"return mean     {self.return_mean:.3f}",
            f"return min      {self.return_min:.3f}",
            f"return std      {self.return_std:.3f}",
            f"length min/mean/max  {self.length_min} / {self.length_mean:.1f} / {self.length_max}",
            f"terminated / truncated / open  {self.n_terminated} / {self.n_truncated} / {self.n_open}",
            "policies        " + ", ".join(f"{k}: {v}" for k, v in sorted(self.policies.items())),
        ]
        return "\n".join(lines)


def summarize(episodes: Iterable[Mapping[str, Any]]) -> DatasetSummary:
    """Summary of `episodes` (an episode `datasets.Dataset` or any iterable of episode dicts).

    Returns the counts, undiscounted returns (max / mean / min / std over episodes), lengths, how episodes end,
    episodes per policy, and the per-dimension state mean and std over all steps. Raises ValueError when there
    are no episodes.
    """
    if isinstance(episodes, datasets.Dataset):
        episodes = iter_episodes(
            episodes, ("observations", "actions", "rewards", "terminations", "truncations", "policy")
        )
    returns, lengths, policies = [], [], Counter()
    ends = Counter()
    state_sum = state_sq = None
    for episode in episodes:
        observations = np.asarray(episode["observations"], dtype=np.float64)  # (T, state_dim)
        rewards = np.asarray(episode["rewards"], dtype=np.float64)  # (T,)
        returns.append(float(rewards.sum()))
        lengths.append(len(rewards))
        policy = episode.get("policy")
        policies[str(policy) if policy not in (None, "") else "unknown"] += 1
        terminated = bool(np.asarray(episode["terminations"])[-1])
        truncated = bool(np.asarray(episode["truncations"])[-1])
        ends["terminated" if terminated else "truncated" if truncated else "open"] += 1
        if state_sum is None:
            state_sum = np.zeros(observations.shape[1])
            state_sq = np.zeros(observations.shape[1])
            act_dim = np.asarray(episode["actions"]).shape[1]
        state_sum += observations.sum(0)
        state_sq += (observations**2).sum(0)
    if not returns:
        raise ValueError("summarize: the dataset has no episodes")
    n_steps = int(sum(lengths))
    mean = state_sum / n_steps
    # E[x²] − E[x]² in float64; clipped at 0 against rounding for constant dimensions.
    std = np.sqrt(np.maximum(state_sq / n_steps - mean**2, 0.0))
    r = np.asarray(returns)
    return DatasetSummary(
        n_episodes=len(returns),
        n_steps=n_steps,
        state_dim=len(mean),
        act_dim=int(act_dim),
        return_max=float(r.max()),
        return_mean=float(r.mean()),
        return_min=float(r.min()),
        return_std=float(r.std()),
        length_min=int(min(lengths)),
        length_mean=float(np.mean(lengths)),
        length_max=int(max(lengths)),
        n_terminated=ends["terminated"],
        n_truncated=ends["truncated"],
        n_open=ends["open"],
        policies=dict(policies),
        state_mean=mean.tolist(),
        state_std=std.tolist(),
    )


__all__ = ["DatasetSummary", "summarize"]
