"""Building the environments of the specs: one call for MuJoCo and Fetch, single or vectorised."""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from typing import Any

import gymnasium as gym

from ..checks import is_int_at_least
from .fetch import FlattenGoalObservation, RewardType
from .specs import EnvSpec, get_spec, known_env_ids

_ROBOTICS_REGISTERED = False


def register_robotics_envs() -> None:
    """Register the gymnasium-robotics environments (Fetch) with gymnasium, once per process."""
    global _ROBOTICS_REGISTERED
    if _ROBOTICS_REGISTERED:
        return
    # gymnasium-robotics prints a notice about its Adroit envs' rewards on import; it concerns no env used
    # here, and would otherwise land in every CLI run's output.
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    _ROBOTICS_REGISTERED = True


def register_long_horizon_envs() -> None:
    """Register this package's long-horizon envs (graph shortest path, delayed credit) with gymnasium."""
    from . import delayed_credit, graph

    graph.register()
    delayed_credit.register()


def _check_episode_steps(spec: EnvSpec, max_episode_steps: int | None) -> None:
    if max_episode_steps is not None and not is_int_at_least(max_episode_steps):
        raise ValueError(
            f"{spec.env_id}: max_episode_steps must be a positive integer or None (default "
            f"{spec.max_episode_steps}), got {max_episode_steps!r}"
        )


def make_env(
    env_id: str,
    reward_type: RewardType = "dense",
    max_episode_steps: int | None = None,
    flatten: bool = True,
    **kwargs: Any,
) -> gym.Env:
    """Build the environment of `env_id` (full id or short name, see `get_spec`).

    MuJoCo envs come as gymnasium builds them. Fetch envs are built with `reward_type` and, with `flatten`
    (the default), wrapped in `FlattenGoalObservation`: a Box observation of `spec.state_dim` and seed 001's
    dense (−distance) or sparse reward; `info["goal_observation"]` keeps the raw dict. `max_episode_steps`
    overrides the spec's horizon (seed 001 also evaluates at 100). Extra `kwargs` go to `gym.make`.
    Returns the environment; raises ValueError naming the env id (and the known ones) on bad arguments.
    """
    spec = get_spec(env_id)
    _check_episode_steps(spec, max_episode_steps)
    steps = max_episode_steps or spec.max_episode_steps
    if spec.family == "fetch":
        if reward_type not in ("dense", "sparse"):
            raise ValueError(f"{spec.env_id}: reward_type must be 'dense' or 'sparse', got {reward_type!r}")
        register_robotics_envs()
        env = gym.make(spec.env_id, reward_type=reward_type, max_episode_steps=steps, **kwargs)
        return FlattenGoalObservation(env, reward_type=reward_type) if flatten else env
    if spec.family == "synthetic":
        if reward_type != "dense":
            raise ValueError(f"{spec.env_id}: reward_type {reward_type!r} applies to Fetch only")
        register_long_horizon_envs()
        # DelayedCredit ends itself after exactly its horizon; a TimeLimit of the same length would also flag
        # the last step truncated, so the spec's own horizon adds none.
        override = None if max_episode_steps in (None, spec.max_episode_steps) else max_episode_steps
        return gym.make(spec.env_id, max_episode_steps=override, **kwargs)
    if reward_type != "dense":
        raise ValueError(
            f"{spec.env_id}: reward_type {reward_type!r} applies to Fetch only; MuJoCo envs have their own reward"
        )
    return gym.make(spec.env_id, max_episode_steps=steps, **kwargs)


def make_vector_env(
    env_id: str,
    n: int,
    reward_type: RewardType = "dense",
    max_episode_steps: int | None = None,
    flatten: bool = True,
    **kwargs: Any,
) -> gym.vector.SyncVectorEnv:
    """`n` copies of `make_env(env_id, ...)` in one `gymnasium.vector.SyncVectorEnv` (stepped in-process).

    Returns the vector env; seed it with `reset(seed=[...])` (one seed per copy) for reproducible episodes.
    """
    if not is_int_at_least(n):
        raise ValueError(
            f"make_vector_env({env_id!r}): n must be a positive integer (number of envs), got {n!r}"
        )
    make_env(
        env_id, reward_type, max_episode_steps, flatten, **kwargs
    ).close()  # argument errors before n builds

    def factory() -> gym.Env:
        return make_env(env_id, reward_type, max_episode_steps, flatten, **kwargs)

    fns: list[Callable[[], gym.Env]] = [factory] * n
    return gym.vector.SyncVectorEnv(fns)


__all__ = ["known_env_ids", "make_env", "make_vector_env", "register_robotics_envs"]
