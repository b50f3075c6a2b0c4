"""Which segments a training run sees: a seeded, fixed list of (episode, start) pairs as a torch Dataset.

Why an index dataset instead of a random generator inside the collator: the Trainer wraps `train_dataset` in a
DataLoader whose sampler is seeded (`TrainingArguments.seed` / `data_seed`) and which `accelerate` shards
across processes. With every draw made here, up front, from `seed` alone:
- the same seed gives the same segments, whatever the number of DataLoader workers (items are looked up,
  not drawn, so no generator state lives in a worker);
- ranks see different segments, because the sampler hands each rank different indices;
- resuming from a checkpoint is exact: the Trainer skips the batches already seen in the same epoch, and the
  items behind the remaining indices are the same as in the uninterrupted run.
The cost is 8 bytes per sample (two int32), e.g. 51 MB for 100k steps of batch 64.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

Sampling = Literal["length", "uniform"]


class TrajectorySegments(torch.utils.data.Dataset):
    """`n_samples` items {"episode": int, "start": int}, drawn once from `seed`.

    sampling="length" (the Decision Transformer reference): the episode with probability proportional to its
    length and the start uniform over its steps; "uniform": every episode equally likely, start uniform.
    `whole_episodes=True` (S4DM's whole-episode mode) draws episodes the same way and starts at 0.
    """

    def __init__(
        self,
        lengths: Sequence[int],
        n_samples: int,
        seed: int = 0,
        sampling: Sampling = "length",
        whole_episodes: bool = False,
    ) -> None:
        lengths = np.asarray(lengths, dtype=np.int64)
        if lengths.ndim != 1 or len(lengths) == 0 or (lengths <= 0).any():
            raise ValueError(f"TrajectorySegments: need one positive length per episode, got {lengths[:10]}")
        if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
            raise ValueError(f"TrajectorySegments: n_samples must be a positive integer, got {n_samples!r}")
        if sampling not in ("length", "uniform"):
            raise ValueError(f"TrajectorySegments: sampling must be 'length' or 'uniform', got {sampling!r}")
        self.lengths, self.seed, self.sampling, self.whole_episodes = lengths, seed, sampling, whole_episodes
        rng = np.random.default_rng(seed)
        if sampling == "length":
            # A uniform step over all episodes: its episode is drawn ∝ length, its position uniform within.
            offsets = np.concatenate([[0], np.cumsum(lengths)])  # (E + 1,)
            steps = rng.integers(0, offsets[-1], size=int(n_samples))  # (S,)
            episodes = np.searchsorted(offsets, steps, side="right") - 1  # (S,)
            starts = steps - offsets[episodes]  # (S,)
        else:
            episodes = rng.integers(0, len(lengths), size=int(n_samples))  # (S,)
            starts = np.floor(rng.random(int(n_samples)) * lengths[episodes]).astype(np.int64)  # (S,)
        if whole_episodes:
            starts = np.zeros_like(starts)
        self.episodes = episodes.astype(np.int32)
        self.starts = starts.astype(np.int32)

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, index: int) -> dict[str, int]:
        """{"episode": episode index, "start": first step of the segment}."""
        return {"episode": int(self.episodes[index]), "start": int(self.starts[index])}


__all__ = ["TrajectorySegments"]
