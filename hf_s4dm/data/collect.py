"""Recording episodes from a real gymnasium environment into a real Minari dataset, written by Minari.

Minari's `DataCollector` pulls in jax (`minari[create]`); `minari.create_dataset_from_buffers` does not, so
episodes are gathered here as `EpisodeBuffer`s (N+1 observations, the env's own observation space: Fetch keeps
its dict) and handed to Minari, which writes the dataset and its metadata. The result opens with
`minari.load_dataset` and Minari's tools; `recover_environment()` rebuilds the env from its spec.

Per episode the seed and the acting policy's name (for a `MixturePolicy`, the component drawn for that
episode) go into Minari's episode metadata, so a 90/10 random/expert dataset knows which episodes are expert.
As Minari's own datasets, the dataset carries `ref_min_score` / `ref_max_score` (D4RL's references for MuJoCo,
the env spec's for the others; see `envs.specs.minari_reference_scores`), so `minari.get_normalized_score`
works on it, and the pip `requirements` that rebuild its environment.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import io
import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id
from minari.storage import get_dataset_path
from tqdm.auto import tqdm

from ..checks import is_int_at_least
from ..envs.policies import MixturePolicy, Policy, RandomPolicy
from ..envs.specs import get_spec, minari_reference_scores

PolicyFactory = Callable[[gym.Env, "int | None"], Policy]


def _random(env: gym.Env, seed: int | None) -> Policy:
    return RandomPolicy(env.action_space, seed)


def _scripted_expert(env: gym.Env, seed: int | None) -> Policy:
    try:
        from ..envs.experts import get_expert  # the envs layer's scripted Fetch experts (seed 001's "expert")
    except ImportError as err:
        raise ValueError(f"policy 'expert' needs hf_s4dm.envs.experts, which did not import: {err}") from None
    return get_expert(env.spec.id)


def _env_behavior(env: gym.Env, seed: int | None) -> Policy:
    make = getattr(env.unwrapped, "make_behavior_policy", None)
    if make is None:
        raise ValueError(
            f"policy 'behavior' needs an environment that defines its own behaviour policy "
            f"(make_behavior_policy, e.g. GraphShortestPath-v0 or DelayedCredit-T1000-v0); {env.spec.id} does not"
        )
    return make(seed=seed)


# Name -> factory(env, seed). Later layers (behaviour policies, trained models) add theirs with register_policy.
_POLICIES: dict[str, PolicyFactory] = {"random": _random, "expert": _scripted_expert, "behavior": _env_behavior}


def register_policy(name: str, factory: PolicyFactory) -> None:
    """Make `name` usable in `collect(policy=...)` and `hf-s4dm collect --policy`; factory(env, seed) -> Policy."""
    if not name or any(c in name for c in ":,"):
        raise ValueError(f"register_policy: name {name!r} must be non-empty and contain no ':' or ','")
    _POLICIES[name] = factory


def make_policy(spec: str, env: gym.Env, seed: int | None = None) -> Policy:
    """A policy from its name ("random") or a mixture spec ("random:0.9,expert:0.1", one draw per episode).

    Returns the policy; raises ValueError for unknown names (listing the known ones) or bad weights.
    """
    parts = [p.strip() for p in spec.split(",") if p.strip()]
    if not parts:
        raise ValueError(f"policy spec {spec!r} is empty; use e.g. 'random' or 'random:0.9,expert:0.1'")
    names, weights = [], []
    for part in parts:
        name, _, weight = part.partition(":")
        if name not in _POLICIES:
            raise ValueError(f"unknown policy {name!r} in {spec!r}; known: {sorted(_POLICIES)}")
        try:
            weights.append(float(weight) if weight else None)
        except ValueError:
            raise ValueError(f"policy spec {spec!r}: weight {weight!r} of {name!r} is not a number") from None
        names.append(name)
    if len(parts) > 1:
        given = [w for w in weights if w is not None]
        if given and len(given) != len(weights):
            raise ValueError(
                f"policy spec {spec!r}: give every component a weight (e.g. 'random:0.9,expert:0.1'), or none "
                "for equal shares"
            )
        if not given:
            weights = [1.0 / len(weights)] * len(weights)
        elif not all(math.isfinite(w) and w >= 0 for w in weights) or abs(sum(weights) - 1.0) > 1e-6:
            raise ValueError(
                f"policy spec {spec!r}: the weights are the shares of episodes each policy collects; they must be "
                f"non-negative and sum to 1, got {' + '.join(f'{w:g}' for w in weights)} = {sum(weights):g}"
            )
    policies = [_POLICIES[n](env, None if seed is None else seed + i) for i, n in enumerate(names)]
    if len(policies) == 1:
        return policies[0]
    return MixturePolicy(policies, weights, seed=seed)


def make_recording_env(env_id: str, max_episode_steps: int | None = None, **kwargs: Any) -> gym.Env:
    """`gym.make(env_id, ...)` with the raw observation space (Fetch: its dict), registering Fetch if needed."""
    try:
        gym.spec(env_id)
    except gym.error.Error:
        # gymnasium-robotics prints a notice about Adroit rewards on import; it concerns no env used here.
        with contextlib.redirect_stderr(io.StringIO()):
            import gymnasium_robotics
        gym.register_envs(gymnasium_robotics)
        try:
            gym.spec(env_id)
        except gym.error.Error as err:
            raise ValueError(f"collect: unknown environment {env_id!r} ({err})") from None
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    return gym.make(env_id, **kwargs)


def _check_arguments(dataset_id: str, n_episodes: int, max_episode_steps: int | None) -> None:
    if not is_int_at_least(n_episodes):
        raise ValueError(f"collect: n_episodes must be a positive integer, got {n_episodes!r}")
    if max_episode_steps is not None and not is_int_at_least(max_episode_steps):
        raise ValueError(
            f"collect: max_episode_steps must be a positive integer or None, got {max_episode_steps!r}"
        )
    try:
        parse_dataset_id(dataset_id)
    except Exception as err:
        raise ValueError(
            f"collect: dataset_id {dataset_id!r} is not a Minari id "
            f"('namespace/env/name-vN', e.g. 'hf_s4dm/hopper/random-v0'): {err}"
        ) from None
    if (get_dataset_path(dataset_id) / "data").exists():
        raise ValueError(
            f"collect: Minari dataset {dataset_id!r} already exists at {get_dataset_path(dataset_id)}; "
            "choose a new id or version, or delete it with minari.delete_dataset"
        )


def _requirement(package: str) -> str:
    """`package~=<installed version>` (pip's compatible release), as Minari's datasets state theirs."""
    return f"{package}~={importlib.metadata.version(package)}"


def dataset_references(env: gym.Env) -> dict[str, Any]:
    """The Minari metadata that `collect` adds for `env`: `ref_min_score` / `ref_max_score` (when the env has
    a spec here) and `requirements` (the packages that build the env again: gymnasium, mujoco,
    gymnasium-robotics for Fetch, hf-s4dm for its own long-horizon envs)."""
    out: dict[str, Any] = {}
    requirements = ["gymnasium"]
    try:
        spec = get_spec(env.spec.id)
    except ValueError:  # an env without a spec here: no reference scores
        spec = None
    if spec is not None:
        reward_type = getattr(env.unwrapped, "reward_type", None) if spec.family == "fetch" else None
        out["ref_min_score"], out["ref_max_score"] = minari_reference_scores(spec.env_id, reward_type)
        requirements += {"mujoco": ["mujoco"], "fetch": ["mujoco", "gymnasium-robotics"], "synthetic": ["hf-s4dm"]}[
            spec.family
        ]
    out["requirements"] = [_requirement(p) for p in requirements]
    return out


def _check_action(action: Any, space: gym.Space, policy: Policy, env_id: str) -> np.ndarray:
    action = np.asarray(action, dtype=getattr(space, "dtype", None))
    if action.shape != space.shape:
        raise ValueError(
            f"collect {env_id}: policy {policy.name!r} returned an action of shape {action.shape}, "
            f"the action space is {space}"
        )
    if not np.isfinite(action).all():
        raise ValueError(f"collect {env_id}: policy {policy.name!r} returned a non-finite action {action}")
    return action


def _stack(observations: list[Any]) -> np.ndarray | dict[str, np.ndarray]:
    if isinstance(observations[0], Mapping):
        return {k: np.stack([o[k] for o in observations]) for k in observations[0]}  # each (N+1, ...)
    return np.stack(observations)  # (N+1, obs_dim)


def collect(
    env_id: str,
    policy: Policy | str = "random",
    n_episodes: int = 10,
    dataset_id: str | None = None,
    seed: int = 0,
    max_episode_steps: int | None = None,
    author: str = "hf_s4dm",
    description: str | None = None,
    progress: bool = True,
    env_kwargs: Mapping[str, Any] | None = None,
) -> minari.MinariDataset:
    """Run `policy` for `n_episodes` in a real `env_id` and write them as Minari dataset `dataset_id`.

    `policy` is a `Policy` (see hf_s4dm/envs/policies.py) or a spec for `make_policy` ("random",
    "random:0.9,expert:0.1"). Episode i is reset with seed `seed + i` (env and policy), so any episode can be
    replayed alone. `dataset_id` defaults to "hf_s4dm/<env>/<policy>-v0". Returns the `MinariDataset` Minari
    wrote (in MINARI_DATASETS_PATH). Raises ValueError, before any episode runs, for bad arguments or an
    existing id.
    """
    env = make_recording_env(env_id, max_episode_steps, **dict(env_kwargs or {}))
    if isinstance(policy, str):
        policy = make_policy(policy, env, seed)
    if not isinstance(policy, Policy):
        raise ValueError(
            f"collect: policy must be a Policy (name, reset, __call__) or a spec string, got {policy!r}"
        )
    if dataset_id is None:
        short = env_id.split("-v")[0].lower()
        dataset_id = f"hf_s4dm/{short}/{policy.name.replace(':', '').replace('+', '-').replace('.', '')}-v0"
    _check_arguments(dataset_id, n_episodes, max_episode_steps)

    buffers, policy_names = [], []
    for i in tqdm(range(n_episodes), desc=f"collect {env_id}", unit="episode", disable=not progress):
        episode_seed = seed + i
        observation, _ = env.reset(seed=episode_seed)
        policy.reset(episode_seed)
        observations, actions, rewards, terminations, truncations = [observation], [], [], [], []
        while True:
            action = _check_action(policy(observation), env.action_space, policy, env_id)
            observation, reward, terminated, truncated, _ = env.step(action)
            observations.append(observation)
            actions.append(action)
            rewards.append(float(reward))
            terminations.append(bool(terminated))
            truncations.append(bool(truncated))
            if terminated or truncated:
                break
        buffers.append(
            EpisodeBuffer(
                id=i,
                seed=episode_seed,
                observations=_stack(observations),
                actions=np.stack(actions),  # (N, act_dim)
                rewards=rewards,
                terminations=terminations,
                truncations=truncations,
            )
        )
        policy_names.append(getattr(policy, "current", policy).name)

    with warnings.catch_warnings():
        # Minari warns about unset permalink / e-mail / eval_env; none applies to a locally made dataset.
        warnings.simplefilter("ignore", UserWarning)
        dataset = minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=env,
            algorithm_name=policy.name,
            author=author,
            description=description
            or f"{n_episodes} episodes of {env_id} by policy {policy.name!r} (seed {seed})",
            data_format="arrow",  # minari's default (hdf5) needs h5py, which is not a dependency
            # reference scores given, not measured by Minari: no episodes are averaged for them
            num_episodes_average_score=0,
            **dataset_references(env),
        )
    # Episode metadata: which policy acted (mixtures draw one component per episode).
    dataset.storage.update_episode_metadata([{"policy": name} for name in policy_names], range(n_episodes))
    env.close()
    return dataset


__all__ = ["collect", "make_policy", "make_recording_env", "register_policy"]
