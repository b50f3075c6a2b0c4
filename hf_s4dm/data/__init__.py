"""Trajectory data: episode datasets (hub, Minari, local collection), validation, summary, the collator.

Data flows source → validated episode `datasets.Dataset` → `DecisionTrajectoryCollator` → Trainer.
The reference datasets (`build_reference_dataset`, hf_s4dm/data/reference.py) are rebuilt from real simulators.
"""

from .collator import BATCH_KEYS, DecisionTrajectoryCollator
from .collect import collect, make_policy, make_recording_env, register_policy
from .episodes import episode_features, episodes_fingerprint, episodes_to_dataset, get_metadata, set_metadata
from .hub_source import HUB_COLUMNS, from_hub
from .iteration import iter_episodes
from .load import load_episodes
from .minari_source import from_minari, open_minari
from .reference import REFERENCE_DATASETS, ReferenceDataset, build_reference_dataset, reference_dataset_id
from .segments import TrajectorySegments
from .summary import DatasetSummary, summarize
from .trajectories import TrajectoryDataset, discounted_returns_to_go
from .validation import validate_episode, validate_episodes

__all__ = [
    "BATCH_KEYS",
    "DatasetSummary",
    "DecisionTrajectoryCollator",
    "HUB_COLUMNS",
    "REFERENCE_DATASETS",
    "ReferenceDataset",
    "TrajectoryDataset",
    "TrajectorySegments",
    "build_reference_dataset",
    "collect",
    "discounted_returns_to_go",
    "episode_features",
    "episodes_to_dataset",
    "from_hub",
    "from_minari",
    "episodes_fingerprint",
    "get_metadata",
    "iter_episodes",
    "load_episodes",
    "make_policy",
    "make_recording_env",
    "open_minari",
    "reference_dataset_id",
    "register_policy",
    "set_metadata",
    "summarize",
    "validate_episode",
    "validate_episodes",
]
