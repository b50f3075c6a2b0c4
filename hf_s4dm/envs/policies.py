"""The policy protocol that data collection and evaluation plug into.

A policy maps one raw environment observation (an array, or a dict for goal-conditioned envs) to one action.
Scripted experts, behaviour policies, random policies and trained models all implement it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np


@runtime_checkable
class Policy(Protocol):
    """What `collect` and the evaluator call: `reset` at every episode start, then one call per step."""

    name: str

    def reset(self, seed: int | None = None) -> None: ...

    def __call__(self, observation: Any) -> np.ndarray: ...


class RandomPolicy:
    """Uniform random actions from the action space, seeded per episode."""

    name = "random"

    def __init__(self, action_space: gym.spaces.Box, seed: int | None = None) -> None:
        self.action_space = action_space
        self.action_space.seed(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.action_space.seed(seed)

    def __call__(self, observation: Any) -> np.ndarray:
        return np.asarray(self.action_space.sample(), dtype=np.float32)


class MixturePolicy:
    """Draws one component per episode with the given weights (e.g. 90 % random + 10 % expert, seed 001).

    `current` is the component acting in the running episode; its name is recorded per episode.
    """

    def __init__(self, policies: Sequence[Policy], weights: Sequence[float], seed: int | None = None) -> None:
        if len(policies) == 0 or len(policies) != len(weights):
            raise ValueError(
                f"MixturePolicy needs one weight per policy, got {len(policies)} policies and {len(weights)} weights"
            )
        w = np.asarray(weights, dtype=np.float64)
        if np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError(
                f"MixturePolicy weights must be finite, non-negative and not all zero, got {list(weights)}"
            )
        self.policies = list(policies)
        self.weights = w / w.sum()
        self.rng = np.random.default_rng(seed)
        self.current: Policy = self.policies[0]
        self.name = "+".join(f"{p.name}:{wi:.2f}" for p, wi in zip(self.policies, self.weights))

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.current = self.policies[int(self.rng.choice(len(self.policies), p=self.weights))]
        self.current.reset(seed)

    def __call__(self, observation: Any) -> np.ndarray:
        return self.current(observation)
