"""The D4RL v2 layout of `edbeeching/decision_transformer_gym_replay` through `datasets.load_dataset`.

One row per trajectory with columns observations (T, state_dim), actions (T, act_dim), rewards (T,) and dones
(T,). `dones` are D4RL's terminals: they become `terminations`; an episode whose last step is not done ended by
the time limit (or the end of the dataset), so its last step is marked as a truncation.
"""

from __future__ import annotations

from pathlib import Path

import datasets
import numpy as np
from tqdm.auto import tqdm

from .episodes import episodes_to_dataset
from .iteration import iter_episodes

HUB_COLUMNS = ("observations", "actions", "rewards", "dones")
# datasets' packaged builders for local copies of the hub files, by file suffix.
LOCAL_BUILDERS = {".parquet": "parquet", ".arrow": "arrow", ".json": "json", ".jsonl": "json"}
# Config prefix -> gymnasium env the D4RL data was collected on (v2 there; v5 is what runs here).
_ENV_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}


def _load(path: str, name: str | None, split: str) -> tuple[datasets.Dataset, str]:
    local = Path(path)
    looks_local = local.suffix in LOCAL_BUILDERS or path.startswith((".", "/", "~"))
    if local.is_file():
        builder = LOCAL_BUILDERS.get(local.suffix)
        if builder is None:
            raise ValueError(f"from_hub: {path}: unknown file type; use one of {sorted(LOCAL_BUILDERS)}")
        args, kwargs = (builder,), {"data_files": str(local)}
    elif local.is_dir():
        args, kwargs = (str(local),), {"name": name}
    elif looks_local:
        raise FileNotFoundError(
            f"from_hub: no file or folder at {path}; pass a hub id or an existing local copy"
        )
    else:
        args, kwargs = (path,), {"name": name}
    try:
        loaded = datasets.load_dataset(*args, split=split, **kwargs)
    except FileNotFoundError:
        raise
    except Exception as err:
        raise ValueError(
            f"from_hub: could not read {path}{f' ({name})' if name else ''} with datasets.load_dataset: "
            f"{type(err).__name__}: {err}. Is it a complete copy in the D4RL v2 layout {list(HUB_COLUMNS)}?"
        ) from err
    return loaded, f"hub:{path}" + (f":{name}" if name else "")


def from_hub(
    path: str,
    name: str | None = None,
    split: str = "train",
    env_id: str | None = None,
    progress: bool = True,
) -> datasets.Dataset:
    """Load a D4RL v2 trajectory dataset (hub id + config, or a local parquet/arrow/json copy or folder).

    `env_id` defaults to the gymnasium env of the config name ("hopper-medium-v2" -> "Hopper-v5").
    Returns the episode dataset (see `episodes.py`), metadata {env_id, source, statistics}. Raises
    FileNotFoundError for a missing local path, ValueError for unreadable files, missing columns or bad
    episodes (naming the episode index and field).
    """
    if not isinstance(path, str) or not path:
        raise ValueError(f"from_hub: path must be a hub id or a local file, got {path!r}")
    loaded, source = _load(path, name, split)
    missing = [c for c in HUB_COLUMNS if c not in loaded.column_names]
    if missing:
        raise ValueError(
            f"{source}: missing column(s) {missing}; the D4RL v2 layout has {list(HUB_COLUMNS)}, "
            f"this file has {loaded.column_names}"
        )
    if env_id is None:
        prefix = (name or Path(path).stem).split("-")[0].lower()
        env_id = _ENV_IDS.get(prefix)

    def rows():
        for row in tqdm(
            iter_episodes(loaded, HUB_COLUMNS),
            total=len(loaded),
            desc=f"from_hub {path}",
            disable=not progress,
        ):
            dones = row["dones"]
            if dones is None or np.asarray(dones).dtype == object or len(dones) == 0:
                terminations = truncations = dones  # validation names what is wrong with it
            else:
                terminations = np.asarray(dones).reshape(len(dones), -1)[:, 0].astype(bool)
                truncations = np.zeros_like(terminations)
                truncations[-1] = not terminations[-1]
            yield {
                "observations": row["observations"],
                "actions": row["actions"],
                "rewards": row["rewards"],
                "terminations": terminations,
                "truncations": truncations,
            }

    return episodes_to_dataset(
        rows(), env_id=env_id, source=source, extra_metadata={"reward_type": "recorded"}
    )


__all__ = ["HUB_COLUMNS", "from_hub"]
