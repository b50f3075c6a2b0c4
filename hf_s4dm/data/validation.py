"""Validation of episodes before any work starts: every error names the source, the episode index and the field.

Checked: missing fields, ragged steps, wrong ranks, empty episodes, lengths that disagree between fields, NaN or
Inf, and sizes that disagree with the other episodes or with a model config (`state_dim`, `act_dim`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

# (field, rank): one row per step; observations/actions/goals are (T, dim), the rest (T,).
STEP_FIELDS: dict[str, int] = {
    "observations": 2,
    "actions": 2,
    "rewards": 1,
    "terminations": 1,
    "truncations": 1,
}
GOAL_FIELDS: dict[str, int] = {"achieved_goal": 2, "desired_goal": 2}
BOOL_FIELDS = ("terminations", "truncations")


def _where(source: str, index: int, field: str | None = None) -> str:
    prefix = f"{source}: " if source else ""
    return f"{prefix}episode {index}" + (f", field '{field}'" if field else "")


def _as_array(value: Any, rank: int, where: str, dtype: type) -> np.ndarray:
    """`value` as a `dtype` array of `rank` dimensions, or a ValueError saying what was found."""
    if value is None:
        raise ValueError(f"{where}: is missing (None)")
    try:
        arr = np.asarray(value) if not isinstance(value, np.ndarray) else value
    except ValueError:  # nested Python lists of different lengths
        arr = np.empty(len(value), dtype=object)
        arr[:] = [np.atleast_1d(np.asarray(row, dtype=object)) for row in value]
    if arr.dtype == object:
        # Nested lists of different lengths come back from numpy/arrow as arrays of arrays; so do text and
        # other non-numbers, which are not ragged and must not be called so.
        rows = arr.reshape(-1)
        values = [v for row in rows for v in np.atleast_1d(np.asarray(row, dtype=object)).reshape(-1)]
        odd = [v for v in values if not isinstance(v, (int, float, bool, np.number, np.bool_))][:1]
        if odd:
            odd = odd[0]
            raise ValueError(
                f"{where}: expected numbers, got {type(odd).__name__} values (e.g. {odd!r}); convert the column "
                "to numbers at its source"
            )
        lengths = sorted({len(np.atleast_1d(row)) for row in rows})
        if len(lengths) > 1:
            raise ValueError(
                f"{where}: ragged steps (row sizes {lengths}); every step of a field must have the same size"
            )
        arr = np.array(rows.tolist(), dtype=np.float64).reshape(arr.shape + np.shape(rows[0]))
    if arr.dtype.kind in "USO":
        sample = str(arr.reshape(-1)[0]) if arr.size else ""
        raise ValueError(
            f"{where}: expected numbers, got text (dtype {arr.dtype}, e.g. {sample!r}); convert the column to "
            "numbers at its source"
        )
    if rank == 1 and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]  # (T, 1) rewards/dones as some sources store them
    if arr.ndim != rank:
        shape = "(T,)" if rank == 1 else "(T, dim)"
        raise ValueError(f"{where}: expected shape {shape}, got {arr.shape}")
    if dtype is bool:
        if arr.dtype != bool and not np.isin(arr, (0, 1)).all():
            raise ValueError(
                f"{where}: flags must be booleans or 0/1, got values {np.unique(arr)[:5].tolist()}"
            )
        return arr.astype(bool)
    if not np.issubdtype(arr.dtype, np.number) and arr.dtype != bool:
        raise ValueError(f"{where}: expected numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float32)
    bad = ~np.isfinite(arr)
    if bad.any():
        step = int(np.argwhere(bad)[0][0])
        kind = "NaN" if np.isnan(arr).any() else "Inf"
        raise ValueError(
            f"{where}: {int(bad.sum())} non-finite value(s) ({kind}, first at step {step}); "
            "clean or drop this episode at its source"
        )
    return arr


def validate_episode(
    index: int,
    episode: Mapping[str, Any],
    state_dim: int | None = None,
    act_dim: int | None = None,
    goal_dim: int | None = None,
    source: str = "",
) -> dict[str, np.ndarray]:
    """Check one episode and return its step fields as arrays (float32, flags as bool).

    `state_dim`/`act_dim`/`goal_dim`, when given, are the sizes the episode must have. Goal fields are checked
    when present. Other keys of `episode` are ignored. Raises ValueError naming `source`, `index` and the field.
    """
    missing = [f for f in STEP_FIELDS if f not in episode]
    if missing:
        raise ValueError(
            f"{_where(source, index)}: missing field(s) {missing}; an episode needs {list(STEP_FIELDS)} "
            f"(it has {sorted(episode)})"
        )
    for f in ("observations", "actions"):
        try:
            empty = episode[f] is not None and len(episode[f]) == 0
        except TypeError:  # a scalar: `_as_array` names its shape
            empty = False
        if empty:
            raise ValueError(f"{_where(source, index)}: empty episode (0 steps); remove it from the source")
    fields = {**STEP_FIELDS, **{f: r for f, r in GOAL_FIELDS.items() if episode.get(f) is not None}}
    out = {
        f: _as_array(episode[f], rank, _where(source, index, f), bool if f in BOOL_FIELDS else float)
        for f, rank in fields.items()
    }
    lengths = {f: len(a) for f, a in out.items()}
    if lengths["observations"] == 0 or lengths["actions"] == 0:
        raise ValueError(f"{_where(source, index)}: empty episode (0 steps); remove it from the source")
    if len(set(lengths.values())) > 1:
        raise ValueError(
            f"{_where(source, index)}: fields disagree on the episode length: {lengths}; every field needs one "
            "row per step (Minari observations have one more row: convert them with from_minari)"
        )
    for field, expected, name in (
        ("observations", state_dim, "state_dim"),
        ("actions", act_dim, "act_dim"),
        ("achieved_goal", goal_dim, "goal_dim"),
        ("desired_goal", goal_dim, "goal_dim"),
    ):
        if expected is not None and field in out and out[field].shape[1] != expected:
            raise ValueError(
                f"{_where(source, index, field)}: has {out[field].shape[1]} dims per step, expected "
                f"{name}={expected}; all episodes (and the model config) must agree"
            )
    return out


def validate_episodes(
    episodes: Iterable[Mapping[str, Any]],
    state_dim: int | None = None,
    act_dim: int | None = None,
    source: str = "",
) -> tuple[int, int, int]:
    """Check every episode (e.g. the rows of an episode `datasets.Dataset` in numpy format).

    Sizes not given are taken from the first episode, so every later episode must agree with it.
    Returns (number of episodes, state_dim, act_dim). Raises ValueError on the first bad episode, or when
    there is none.
    """
    goal_dim = None
    n = 0
    for n, episode in enumerate(episodes, start=1):
        arrays = validate_episode(n - 1, episode, state_dim, act_dim, goal_dim, source)
        state_dim = arrays["observations"].shape[1]
        act_dim = arrays["actions"].shape[1]
        if "achieved_goal" in arrays:
            goal_dim = arrays["achieved_goal"].shape[1]
    if n == 0 or state_dim is None or act_dim is None:
        raise ValueError(f"{source or 'dataset'}: has no episodes; collect or load some first")
    return n, state_dim, act_dim


__all__ = ["GOAL_FIELDS", "STEP_FIELDS", "validate_episode", "validate_episodes"]
