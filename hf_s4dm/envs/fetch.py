"""Fetch goal-conditioned observations and rewards as in seed 001.

State = observation ⊕ achieved_goal ⊕ desired_goal (31 dims; FetchReach 16). Dense reward = −‖achieved − desired‖;
sparse reward = −1 outside, 0 within `DISTANCE_THRESHOLD` of the goal.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np

DISTANCE_THRESHOLD = 0.05
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")
RewardType = Literal["dense", "sparse"]


def flatten_goal_observation(observation: dict[str, np.ndarray]) -> np.ndarray:
    """Concatenate observation, achieved_goal and desired_goal along the last axis (works on batches too)."""
    missing = [k for k in GOAL_KEYS if k not in observation]
    if missing:
        raise ValueError(f"goal-conditioned observation lacks keys {missing}; it has {sorted(observation)}")
    return np.concatenate([np.asarray(observation[k], dtype=np.float32) for k in GOAL_KEYS], axis=-1)


def goal_distance(achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
    """Euclidean distance over the last axis."""
    return np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)


def goal_reward(
    achieved_goal: np.ndarray, desired_goal: np.ndarray, reward_type: RewardType = "dense"
) -> np.ndarray:
    """Seed 001's dense reward (minus the goal distance) or the sparse −1/0 reward, element-wise over batches."""
    d = goal_distance(achieved_goal, desired_goal)
    if reward_type == "dense":
        return (-d).astype(np.float32)
    if reward_type == "sparse":
        return -(d > DISTANCE_THRESHOLD).astype(np.float32)
    raise ValueError(f"reward_type must be 'dense' or 'sparse', got {reward_type!r}")


def is_success(achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
    """Within 0.05 of the goal (the Fetch success criterion)."""
    return goal_distance(achieved_goal, desired_goal) < DISTANCE_THRESHOLD


class FlattenGoalObservation(gym.ObservationWrapper):
    """Fetch env with the flattened goal state as a Box observation and a dense or sparse reward.

    `info["is_success"]` and the raw dict (`info["goal_observation"]`) stay available to the caller.
    """

    def __init__(self, env: gym.Env, reward_type: RewardType = "dense") -> None:
        super().__init__(env)
        if not isinstance(env.observation_space, gym.spaces.Dict):
            raise ValueError(
                f"{env.spec.id if env.spec else env}: expected a Dict observation space for Fetch"
            )
        goal_reward(np.zeros(3), np.zeros(3), reward_type)  # validates reward_type before any episode
        self.reward_type = reward_type
        dim = sum(int(np.prod(env.observation_space[k].shape)) for k in GOAL_KEYS)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self._last: dict[str, np.ndarray] | None = None

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        self._last = observation
        return flatten_goal_observation(observation)

    def step(self, action: Any):
        obs, _, terminated, truncated, info = self.env.step(action)
        reward = float(goal_reward(obs["achieved_goal"], obs["desired_goal"], self.reward_type))
        info = dict(info, goal_observation=obs)
        return self.observation(obs), reward, terminated, truncated, info
