"""Opening an episode dataset from whatever a user names: a saved dataset folder, a hub-layout file, a Minari id."""

from __future__ import annotations

from pathlib import Path

import datasets

from ..envs.fetch import RewardType
from .hub_source import LOCAL_BUILDERS, from_hub
from .minari_source import from_minari
from .validation import validate_episodes


def load_episodes(
    path_or_id: str,
    name: str | None = None,
    reward_type: RewardType | None = None,
    progress: bool = True,
    hindsight: str | None = None,
) -> datasets.Dataset:
    """The episode dataset behind `path_or_id`.

    In order: a folder written by `Dataset.save_to_disk` (an episode dataset, loaded as is); a Minari dataset
    folder; a local parquet/arrow/json file in the D4RL v2 layout (`from_hub`); a local Minari id; a hub id
    (`from_hub(path_or_id, name)`). `reward_type` relabels Minari goal-conditioned data's rewards, `hindsight`
    its goals (see `from_minari`). Returns the episode dataset; raises FileNotFoundError when nothing matches.
    """
    path = Path(path_or_id)
    if (path / "dataset_info.json").is_file() and (path / "state.json").is_file():
        for flag, value in (("reward_type", reward_type), ("hindsight", hindsight)):
            if value is not None:
                raise ValueError(f"{path_or_id}: {flag} applies to Minari datasets, this is a saved episode dataset")
        dataset = datasets.load_from_disk(str(path))
        # saved elsewhere, or by hand: checked whole here, as the Minari and hub readers check theirs
        validate_episodes(dataset.with_format("numpy"), source=str(path))
        return dataset
    if (path / "data" / "metadata.json").is_file() or (path / "metadata.json").is_file():
        return from_minari(path, reward_type=reward_type, progress=progress, hindsight=hindsight)
    if path.is_file() or path.suffix in LOCAL_BUILDERS:
        for flag, value in (("reward_type", reward_type), ("hindsight", hindsight)):
            if value is not None:
                raise ValueError(f"{path_or_id}: {flag} applies to Minari datasets, not to D4RL-layout files")
        return from_hub(str(path), name, progress=progress)
    try:
        return from_minari(path_or_id, reward_type=reward_type, progress=progress, hindsight=hindsight)
    except FileNotFoundError as minari_error:
        if path_or_id.count("/") != 1:
            raise
        try:
            return from_hub(path_or_id, name, progress=progress)
        except Exception as hub_error:
            raise FileNotFoundError(
                f"{path_or_id!r} is neither a local Minari dataset ({minari_error}) nor loadable from the hub "
                f"({hub_error})"
            ) from None


__all__ = ["load_episodes"]
