"""The episode dataset: one `datasets.Dataset` row per episode, typed features, metadata that travels with it.

Columns: observations (T, state_dim) float32, actions (T, act_dim) float32, rewards (T,) float32, terminations
and truncations (T,) bool; goal-conditioned data adds achieved_goal and desired_goal (T, goal_dim) float32 next
to the flattened observations. Per episode also: episode_id (its index at the source), seed and policy (None
where the source does not know them).

Metadata (env id, source, reward type, the summary statistics) is a JSON object in `dataset.info.description`:
`DatasetInfo` has no free-form field, and the description survives `select`, `map`, `filter`,
`save_to_disk`/`load_from_disk` and `push_to_hub` (where it lands in the dataset card).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from typing import Any

import datasets
import numpy as np

from .summary import summarize
from .validation import validate_episode

METADATA_KEY = "hf_s4dm"


def episode_features(state_dim: int, act_dim: int, goal_dim: int = 0) -> datasets.Features:
    """The typed features of an episode dataset (goal columns when `goal_dim` > 0)."""
    features = {
        "observations": datasets.Array2D((None, state_dim), "float32"),
        "actions": datasets.Array2D((None, act_dim), "float32"),
        "rewards": datasets.List(datasets.Value("float32")),
        "terminations": datasets.List(datasets.Value("bool")),
        "truncations": datasets.List(datasets.Value("bool")),
    }
    if goal_dim:
        features["achieved_goal"] = datasets.Array2D((None, goal_dim), "float32")
        features["desired_goal"] = datasets.Array2D((None, goal_dim), "float32")
    features["episode_id"] = datasets.Value("int64")
    features["seed"] = datasets.Value("int64")
    features["policy"] = datasets.Value("string")
    return datasets.Features(features)


def episodes_to_dataset(
    episodes: Iterable[Mapping[str, Any]],
    env_id: str | None,
    source: str,
    extra_metadata: Mapping[str, Any] | None = None,
) -> datasets.Dataset:
    """Validate `episodes` (dicts of step fields) and return them as an episode `datasets.Dataset`.

    Every episode is kept: a bad one raises ValueError naming `source`, its index and the field. The returned
    dataset carries {env_id, source, statistics (see `summarize`), **extra_metadata} as its metadata.
    """
    rows: list[dict[str, Any]] = []
    state_dim = act_dim = goal_dim = None
    for index, episode in enumerate(episodes):
        arrays = validate_episode(index, episode, state_dim, act_dim, goal_dim, source)
        state_dim, act_dim = arrays["observations"].shape[1], arrays["actions"].shape[1]
        has_goals = "achieved_goal" in arrays and "desired_goal" in arrays
        if index == 0:
            goal_dim = arrays["achieved_goal"].shape[1] if has_goals else 0
        elif has_goals != bool(goal_dim):
            raise ValueError(
                f"{source}: episode {index}, field 'achieved_goal'/'desired_goal': "
                f"{'present' if has_goals else 'missing'}, unlike episode 0; all episodes must agree"
            )
        seed, episode_id = episode.get("seed"), episode.get("episode_id")
        rows.append(
            {
                **arrays,
                "episode_id": index if episode_id is None else int(episode_id),
                "seed": None if seed is None or int(seed) < 0 else int(seed),
                "policy": episode.get("policy"),
            }
        )
    if not rows:
        raise ValueError(f"{source}: has no episodes; collect or load some first")
    features = episode_features(state_dim, act_dim, goal_dim or 0)
    columns = {name: [row[name] for row in rows] for name in features}
    dataset = datasets.Dataset.from_dict(columns, features=features)
    set_metadata(
        dataset,
        {
            "env_id": env_id,
            "source": source,
            **(extra_metadata or {}),
            "statistics": summarize(dataset).to_dict(),
        },
    )
    return dataset


def episodes_fingerprint(dataset: datasets.Dataset) -> str:
    """16 hex digits of sha256 over the step fields of every episode (values and episode lengths, in order):
    equal for the same data however it was loaded, different as soon as one number or episode differs."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if dataset._indices is not None:  # a select / shuffle view: hash the rows it shows, in its order
        dataset = dataset.flatten_indices()
    digest = hashlib.sha256()

    def feed(array: pa.Array) -> None:
        if isinstance(array, pa.ExtensionArray):
            array = array.storage
        if pa.types.is_list(array.type) or pa.types.is_large_list(array.type):
            digest.update(pc.list_value_length(array).to_numpy(zero_copy_only=False).astype(np.int64).tobytes())
            feed(array.flatten())
        else:
            digest.update(array.to_numpy(zero_copy_only=False).tobytes())

    table = dataset.data.table
    for name in ("observations", "actions", "rewards", "terminations", "truncations"):
        if name in table.column_names:
            digest.update(name.encode())
            for chunk in table.column(name).chunks:
                feed(chunk)
    return digest.hexdigest()[:16]


def get_metadata(dataset: datasets.Dataset) -> dict[str, Any]:
    """The metadata dict an episode dataset carries ({} for a dataset made elsewhere)."""
    try:
        return dict(json.loads(dataset.info.description or "{}").get(METADATA_KEY, {}))
    except (json.JSONDecodeError, AttributeError):
        return {}


def set_metadata(dataset: datasets.Dataset, metadata: Mapping[str, Any]) -> datasets.Dataset:
    """Store `metadata` (JSON-serialisable) in `dataset.info.description`; returns the same dataset."""

    def plain(value: Any) -> Any:
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
        raise TypeError(f"metadata value {value!r} is not JSON-serialisable")

    dataset.info.description = json.dumps({METADATA_KEY: dict(metadata)}, default=plain)
    return dataset


__all__ = ["episode_features", "episodes_fingerprint", "episodes_to_dataset", "get_metadata", "set_metadata"]
