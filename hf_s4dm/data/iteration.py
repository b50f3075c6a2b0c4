"""Reading the rows of an episode dataset as numpy arrays, fast."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import datasets


def iter_episodes(
    dataset: datasets.Dataset, columns: Sequence[str] | None = None, batch_size: int = 256
) -> Iterator[dict[str, Any]]:
    """Yield each row of `dataset` as a dict of numpy arrays (only `columns` when given).

    Reads `batch_size` rows at a time: datasets formats a batch about ten times faster than as many rows.
    """
    if columns is not None:
        dataset = dataset.select_columns([c for c in columns if c in dataset.column_names])
    for batch in dataset.with_format("numpy").iter(batch_size=batch_size):
        names = list(batch)
        for i in range(len(batch[names[0]])):
            yield {name: batch[name][i] for name in names}


__all__ = ["iter_episodes"]
