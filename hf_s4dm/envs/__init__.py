"""Environments: specs, Fetch wrappers, policies (random, mixtures, scripted experts)."""

from .fetch import FlattenGoalObservation, flatten_goal_observation, goal_reward, is_success
from .policies import MixturePolicy, Policy, RandomPolicy

__all__ = [
    "FlattenGoalObservation",
    "MixturePolicy",
    "Policy",
    "RandomPolicy",
    "flatten_goal_observation",
    "goal_reward",
    "is_success",
]
