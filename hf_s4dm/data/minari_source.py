"""Minari datasets as episode datasets: N+1 observations per episode, Box or Dict observation spaces.

A Minari episode holds N+1 observations (the last one after the final action) and N actions, rewards,
terminations and truncations. Decision models pair s_t with a_t, so the episode dataset keeps the first N
observations; the last one is used only to relabel Fetch rewards (r_t depends on the goal after step t).
Fetch dict observations become observation ⊕ achieved_goal ⊕ desired_goal, with the goal columns kept.
"""

from __future__ import annotations

import os
from pathlib import Path

import datasets
import gymnasium as gym
import minari
import numpy as np
from tqdm.auto import tqdm

from ..envs.fetch import GOAL_KEYS, RewardType, flatten_goal_observation, goal_reward
from .episodes import episodes_to_dataset


def open_minari(dataset_or_id: str | os.PathLike | minari.MinariDataset) -> minari.MinariDataset:
    """A Minari dataset from an id (under MINARI_DATASETS_PATH), a dataset folder, or as given.

    An id that is not on this machine (e.g. `mujoco/hopper/medium-v0`) is downloaded with
    `minari.load_dataset(id, download=True)` when the hub is online. Raises FileNotFoundError naming the id,
    where Minari looked, the datasets it has, and what to do (offline: `minari download ID` on a connected
    machine).
    """
    if isinstance(dataset_or_id, minari.MinariDataset):
        return dataset_or_id
    if not isinstance(dataset_or_id, (str, os.PathLike)):
        raise ValueError(
            f"from_minari: expected a Minari dataset, id or path, got {type(dataset_or_id).__name__}"
        )
    path = Path(dataset_or_id)
    for data_path in (path / "data", path):
        if (data_path / "metadata.json").is_file():
            return minari.MinariDataset(data_path)
    dataset_id = str(dataset_or_id)
    try:
        return minari.load_dataset(dataset_id)
    except FileNotFoundError:
        pass
    local = sorted(minari.list_local_datasets())
    where = (
        f"Minari dataset {dataset_id!r} not found locally (not at {minari.storage.get_dataset_path(dataset_id)}, "
        f"under MINARI_DATASETS_PATH; local datasets: {', '.join(local) or 'none'})"
    )
    if not _is_minari_id(dataset_id):
        raise FileNotFoundError(
            f"{where}, and {dataset_id!r} is not a Minari id ('namespace/env/name-vN') to download. "
            "Collect one with `hf-s4dm collect`, or set MINARI_DATASETS_PATH to where it lives."
        ) from None
    from huggingface_hub import is_offline_mode

    if is_offline_mode():
        raise FileNotFoundError(
            f"{where}, and the hub is in offline mode (HF_HUB_OFFLINE), so it cannot be downloaded here. On a "
            f"connected machine run `minari download {dataset_id}` and copy the dataset folder into "
            "MINARI_DATASETS_PATH here; or make one locally with `hf-s4dm collect` / `hf-s4dm data build`."
        ) from None
    try:
        return minari.load_dataset(dataset_id, download=True)  # Minari's remote (its hub organisation)
    except Exception as err:  # noqa: BLE001 - no network, unknown id, incompatible version: all end here
        raise FileNotFoundError(
            f"{where}, and downloading it from Minari's remote failed ({type(err).__name__}: {err}). Check the "
            f"id and the network, or run `minari download {dataset_id}` on a connected machine and copy the "
            "dataset folder into MINARI_DATASETS_PATH here; or collect one with `hf-s4dm collect`."
        ) from None


def _is_minari_id(dataset_id: str) -> bool:
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(dataset_id)
    except Exception:  # noqa: BLE001 - minari raises ValueError or TypeError for a malformed id
        return False
    return not Path(dataset_id).is_absolute()


def _flat_observations(space: gym.Space, observations, where: str) -> dict[str, np.ndarray]:
    """observations (N+1, state_dim) and, for goal-conditioned dicts, achieved_goal / desired_goal (N+1, g)."""
    if isinstance(space, gym.spaces.Box):
        return {"observations": np.asarray(observations, dtype=np.float32).reshape(len(observations), -1)}
    if isinstance(space, gym.spaces.Dict):
        if set(GOAL_KEYS) <= set(space.keys()):
            return {
                "observations": flatten_goal_observation(observations),  # (N+1, obs + 2 * goal)
                "achieved_goal": np.asarray(observations["achieved_goal"], dtype=np.float32),
                "desired_goal": np.asarray(observations["desired_goal"], dtype=np.float32),
            }
        if all(isinstance(s, gym.spaces.Box) for s in space.values()):
            # Other dict spaces: concatenated in the space's (sorted) key order, as gymnasium's flatten does.
            parts = [np.asarray(observations[k], dtype=np.float32) for k in space.keys()]
            return {"observations": np.concatenate([p.reshape(len(p), -1) for p in parts], axis=-1)}
    raise ValueError(
        f"{where}: observation space {space} is not supported; use a Box, a Fetch goal Dict, or a Dict of Boxes"
    )


def _is_whole(dataset: minari.MinariDataset, indices: list[int]) -> bool:
    """True when `dataset` is the whole Minari dataset, not a view of some of its episodes."""
    return indices == list(range(int(dataset.storage.metadata.get("total_episodes", len(indices)))))


def _check_whole(dataset: minari.MinariDataset, indices: list[int], source: str) -> dict[int, dict]:
    """Every listed episode's files exist, and a whole dataset lists every episode its metadata counts.

    Returns the per-episode metadata by id. Raises FileNotFoundError naming the first missing file: Minari
    itself reads what it finds and pairs it with the ids in order, so a lost part file silently gives one
    episode fewer and shifts every later episode's seed and policy onto its neighbour.
    """
    storage = dataset.storage
    data_path = Path(storage.data_path)
    total = storage.metadata.get("total_episodes")
    if indices == list(range(len(indices))) and total is not None and len(indices) != int(total):
        raise ValueError(
            f"{source}: {data_path / 'metadata.json'} records total_episodes={total} but {len(indices)} "
            "episodes are listed; the dataset is incomplete: rebuild or re-download it"
        )
    if storage.metadata.get("data_format", "arrow") == "arrow":  # one folder per episode: data + metadata.json
        for i in indices:
            folder = data_path / str(i)
            for want, found in (
                ("its data file (part-*.arrow)", folder.is_dir() and any(folder.glob("part-*"))),
                ("metadata.json", (folder / "metadata.json").is_file()),
            ):
                if not found:
                    raise FileNotFoundError(
                        f"{source}: episode {i} of {total}: {want} is missing from {folder}; the dataset is "
                        "incomplete: rebuild or re-download it"
                    )
    meta = {}
    for i, m in zip(indices, storage.get_episode_metadata(indices)):
        if int(m.get("id", i)) != i:
            raise ValueError(f"{source}: {data_path / str(i) / 'metadata.json'} records id {m['id']}, not {i}")
        meta[i] = m
    return meta


HINDSIGHT = ("final",)  # goal relabelling strategies (HER's names): "final" = the goal the episode ended at


def hindsight_final(
    flat: dict[str, np.ndarray], reward_type: RewardType
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """A copy of one goal-conditioned episode (`flat`: observations, achieved_goal, desired_goal of N+1 rows) whose
    desired goal is the one it achieved at its end (after its last action), HER's "final" strategy: the goal part
    of every observation is replaced and the N rewards are recomputed for the new goal (`reward_type`). Returns
    the relabelled (observations, achieved_goal, desired_goal) and the rewards."""
    goal = flat["achieved_goal"][-1]  # where the episode ended
    g = goal.shape[-1]
    desired = np.broadcast_to(goal, flat["desired_goal"].shape).astype(np.float32)
    observations = flat["observations"].copy()
    observations[:, -g:] = desired  # the flattened layout ends with the desired goal (flatten_goal_observation)
    rewards = goal_reward(flat["achieved_goal"][1:], desired[1:], reward_type)
    return {"observations": observations, "achieved_goal": flat["achieved_goal"], "desired_goal": desired}, rewards


def from_minari(
    dataset_or_id: str | os.PathLike | minari.MinariDataset,
    reward_type: RewardType | None = None,
    env_id: str | None = None,
    progress: bool = True,
    hindsight: str | None = None,
) -> datasets.Dataset:
    """Convert a Minari dataset into an episode `datasets.Dataset` (see `episodes.py` for the columns).

    `reward_type` ("dense" = −‖achieved − desired‖, seed 001; or "sparse" −1/0) relabels goal-conditioned
    rewards from the goals after each step; None keeps the recorded rewards. `env_id` defaults to the
    dataset's env spec. `hindsight="final"` (goal-conditioned data) follows every episode with a relabelled copy
    whose desired goal is the one the episode ended at (HER's "final" strategy, for offline data: a random
    episode is then a demonstration of reaching where it went), rewarded with `reward_type` (default dense);
    the copy's policy reads "<policy>+hindsight-final" and its episode_id is the original's plus the episode count.
    Returns the dataset with metadata {env_id, source, reward_type, minari_id, hindsight, statistics}.
    Raises ValueError naming the episode and field for bad data, FileNotFoundError for an unknown id.
    """
    if reward_type not in (None, "dense", "sparse"):
        raise ValueError(f"from_minari: reward_type must be None, 'dense' or 'sparse', got {reward_type!r}")
    if hindsight not in (None, *HINDSIGHT):
        raise ValueError(f"from_minari: hindsight must be None or one of {HINDSIGHT}, got {hindsight!r}")
    dataset = open_minari(dataset_or_id)
    dataset_id = dataset.spec.dataset_id
    source = f"minari:{dataset_id}"
    space = dataset.observation_space
    goal_conditioned = isinstance(space, gym.spaces.Dict) and set(GOAL_KEYS) <= set(space.keys())
    if reward_type is not None and not goal_conditioned:
        raise ValueError(f"{source}: reward_type={reward_type!r} relabels goal-conditioned (Fetch) data only")
    if hindsight is not None and not goal_conditioned:
        raise ValueError(f"{source}: hindsight={hindsight!r} relabels goals, and this dataset has none (Fetch only)")
    if env_id is None and dataset.spec.env_spec is not None:
        env_id = dataset.spec.env_spec.id
    indices = [int(i) for i in dataset.episode_indices]
    meta = _check_whole(dataset, indices, source)

    def rows():
        n_read = steps_read = 0
        for episode in tqdm(
            dataset.iterate_episodes(indices),
            total=len(indices),
            desc=f"from_minari {dataset_id}",
            disable=not progress,
        ):
            where = f"{source}: episode {episode.id}"
            flat = _flat_observations(space, episode.observations, where)
            n = len(episode.actions)
            expected = meta[int(episode.id)].get("total_steps")
            if expected is not None and n != expected:
                # Minari pairs ids with the part files it finds, in order: a lost or extra file shifts them
                raise ValueError(
                    f"{where}: {n} steps read but its metadata.json records {expected}; the episode files of "
                    f"{dataset.storage.data_path} do not match their metadata (a part file is missing, extra "
                    "or from another dataset): rebuild or re-download the dataset"
                )
            n_read, steps_read = n_read + 1, steps_read + n
            if len(flat["observations"]) != n + 1:
                raise ValueError(
                    f"{where}, field 'observations': {len(flat['observations'])} rows for {n} actions; a Minari "
                    "episode holds one observation more than actions"
                )
            rewards = episode.rewards
            if reward_type is not None:
                # r_t is earned by a_t: the goal distance after the step, as Fetch's compute_reward does.
                rewards = goal_reward(
                    flat["achieved_goal"][1:], flat["desired_goal"][1:], reward_type
                )  # (N,)
            info = meta.get(episode.id, {})
            policy = info.get("policy") or dataset.storage.metadata.get("algorithm_name")
            row = {
                **{k: v[:n] for k, v in flat.items()},  # drop the final observation (no action pairs with it)
                "actions": episode.actions,
                "rewards": rewards,
                "terminations": episode.terminations,
                "truncations": episode.truncations,
                "episode_id": episode.id,
                "seed": info.get("seed"),
                "policy": policy,
            }
            yield row
            if hindsight == "final":
                relabelled, new_rewards = hindsight_final(flat, reward_type or "dense")
                yield {
                    **row, **{k: v[:n] for k, v in relabelled.items()}, "rewards": new_rewards,
                    "episode_id": int(episode.id) + len(indices), "policy": f"{policy}+hindsight-final",
                }  # fmt: skip
        if n_read != len(indices):
            raise ValueError(
                f"{source}: {n_read} episodes read, {len(indices)} listed; {dataset.storage.data_path} is "
                "incomplete: rebuild or re-download the dataset"
            )
        total = dataset.storage.metadata.get("total_steps")
        if _is_whole(dataset, indices) and total is not None and steps_read != total:
            raise ValueError(
                f"{source}: {steps_read} steps read but its metadata.json records total_steps={total}; "
                f"{dataset.storage.data_path} is incomplete or altered: rebuild or re-download the dataset"
            )

    return episodes_to_dataset(
        rows(),
        env_id=env_id,
        source=source,
        extra_metadata={"minari_id": dataset_id, "reward_type": reward_type or "recorded", "hindsight": hindsight},
    )


__all__ = ["from_minari", "open_minari"]
