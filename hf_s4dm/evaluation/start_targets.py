"""Return targets that depend on where an episode starts, for goal tasks (Fetch).

In Fetch the return an episode can earn is set by its start: with the dense reward (minus the goal distance,
seed 001) the data's episode returns follow the first goal distance almost exactly (FetchPush expert data:
correlation −0.97; returns −1.2 on average for starts within 0.1 m, −6.1 beyond 0.3 m). One constant target
is then out of the data for most starts: −3 asks a start 0.35 m away for twice what any expert earned from
there. A return-conditioned model that listens to its target (S4DM does; the stock Decision Transformer much
less) acts worse for it. `StartTargets` asks each episode instead for a return the data shows is possible
from its start: the `quantile` of the returns of the `neighbours` data episodes whose first goal distance is
closest. That suits data near the best behaviour (expert Push: S4DM 77 → 89 % success, README); on data a model can
surpass it asks for too little (random Reach: S4DM 100 → 37 %, as it earns what it is asked), so it is an option
beside the constant targets, not the default.

    targets = StartTargets.from_dataset("hf_s4dm/fetchpush/expert-1000ep-s0-0d3c26fb-v0")
    evaluate(model, target_return=targets)          # each copy's target from its first observation
    evaluate(model, target_return="start")          # the table its training run recorded (config.start_targets)

The table is computed once, on a grid of start distances, and read by linear interpolation (flat beyond the
data's range). A `StartTargets` is a callable from a batch of flattened Fetch observations (observation ⊕
achieved_goal ⊕ desired_goal, `FlattenGoalObservation`) to one target return per row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..envs.fetch import goal_distance

GRID_POINTS = 64


@dataclass(frozen=True)
class StartTargets:
    """Per-episode return targets read from the data: `returns[i]` for a start at goal distance `distances[i]`."""

    distances: np.ndarray  # (G,) increasing start goal distances
    returns: np.ndarray  # (G,) the target return for a start at each distance
    quantile: float
    neighbours: int
    goal_dim: int = 3
    source: str = ""

    @classmethod
    def from_starts(
        cls,
        start_distances: np.ndarray,
        episode_returns: np.ndarray,
        quantile: float = 0.9,
        neighbours: int = 50,
        goal_dim: int = 3,
        source: str = "",
    ) -> StartTargets:
        """The table from each data episode's first goal distance and its return. Raises ValueError for
        mismatched or non-finite inputs, a quantile outside [0, 1], or fewer episodes than `neighbours`."""
        d = np.asarray(start_distances, dtype=np.float64).reshape(-1)
        r = np.asarray(episode_returns, dtype=np.float64).reshape(-1)
        where = f"StartTargets{f' ({source})' if source else ''}"
        if d.shape != r.shape:
            raise ValueError(f"{where}: {d.size} start distances but {r.size} episode returns")
        if not (np.isfinite(d).all() and np.isfinite(r).all()):
            raise ValueError(f"{where}: start distances and episode returns must be finite")
        if not 0.0 <= quantile <= 1.0:
            raise ValueError(f"{where}: quantile must lie in [0, 1], got {quantile!r}")
        if not (isinstance(neighbours, int) and neighbours >= 1):
            raise ValueError(f"{where}: neighbours must be a positive integer, got {neighbours!r}")
        if d.size < neighbours:
            raise ValueError(
                f"{where}: {d.size} episodes, fewer than neighbours={neighbours}; pass a smaller one"
            )
        grid = np.unique(np.quantile(d, np.linspace(0.0, 1.0, GRID_POINTS)))
        nearest = np.argsort(np.abs(d[None, :] - grid[:, None]), axis=1, kind="stable")[
            :, :neighbours
        ]  # (G, k)
        returns = np.quantile(r[nearest], quantile, axis=1)
        return cls(grid, returns, float(quantile), neighbours, goal_dim, source)

    @classmethod
    def from_episodes(
        cls, episodes, quantile: float = 0.9, neighbours: int = 50, source: str = ""
    ) -> StartTargets:
        """The table of an episode `datasets.Dataset` with goal columns (`achieved_goal`, `desired_goal`), from its
        recorded rewards. Raises ValueError for a dataset without them."""
        missing = [c for c in ("achieved_goal", "desired_goal") if c not in episodes.column_names]
        if missing:
            raise ValueError(
                f"StartTargets{f' ({source})' if source else ''}: the episodes have no {' / '.join(missing)} "
                "column; start-dependent targets are for goal tasks (Fetch)"
            )
        starts, returns, goal_dim = [], [], 3
        for episode in episodes.select_columns(["achieved_goal", "desired_goal", "rewards"]).with_format(
            "numpy"
        ):
            achieved, desired = episode["achieved_goal"], episode["desired_goal"]
            goal_dim = achieved.shape[-1]
            starts.append(float(goal_distance(achieved[0], desired[0])))
            returns.append(float(np.sum(episode["rewards"])))
        return cls.from_starts(np.array(starts), np.array(returns), quantile, neighbours, goal_dim, source)

    @classmethod
    def from_dataset(
        cls, path_or_id: str, quantile: float = 0.9, neighbours: int = 50, reward_type: str | None = None
    ) -> StartTargets:
        """The table of an episode dataset with goal columns (a Minari id or folder, a saved episode dataset:
        anything `load_episodes` opens), in the reward the model was trained on: `reward_type` relabels a Minari
        dataset as training did (None: the recorded reward). Raises ValueError for a dataset without
        `achieved_goal` / `desired_goal`."""
        from ..data.load import load_episodes

        dataset = load_episodes(path_or_id, reward_type=reward_type, progress=False)
        return cls.from_episodes(dataset, quantile, neighbours, source=str(path_or_id))

    def to_config(self, config) -> None:
        """Record the table in a model config (`config.start_targets`), so `target_return="start"` finds it."""
        config.start_targets = {
            "distances": [float(x) for x in self.distances], "returns": [float(x) for x in self.returns],
            "quantile": self.quantile, "neighbours": self.neighbours, "goal_dim": self.goal_dim, "source": self.source,
        }  # fmt: skip

    @classmethod
    def from_config(cls, config) -> StartTargets | None:
        """The table a training run recorded in `config.start_targets` (see `to_config`), or None."""
        table = getattr(config, "start_targets", None)
        if not table:
            return None
        return cls(
            np.asarray(table["distances"], dtype=np.float64), np.asarray(table["returns"], dtype=np.float64),
            float(table["quantile"]), int(table["neighbours"]), int(table.get("goal_dim", 3)), table.get("source", ""),
        )  # fmt: skip

    @classmethod
    def of_model(cls, config) -> StartTargets:
        """`from_config`, or a ValueError that says how to get a table for a checkpoint without one."""
        found = cls.from_config(config)
        if found is None:
            name = getattr(config, "_name_or_path", None) or type(config).__name__
            raise ValueError(
                f"{name}: target 'start' needs the per-start table a Fetch training run records in "
                "config.start_targets, and this checkpoint has none (trained before it, or not on goal data); pass "
                "target_return=StartTargets.from_dataset(<its training dataset>) instead"
            )
        return found

    def start_distance(self, observations: np.ndarray) -> np.ndarray:
        """(B,) goal distances of a batch of flattened goal observations (B, state_dim): the last `goal_dim`
        values are the desired goal, the `goal_dim` before them the achieved one."""
        obs = np.asarray(observations)
        if obs.ndim != 2 or obs.shape[1] < 2 * self.goal_dim:
            raise ValueError(
                f"StartTargets: expected flattened goal observations (B, state_dim >= {2 * self.goal_dim}), got "
                f"shape {tuple(obs.shape)}"
            )
        g = self.goal_dim
        return goal_distance(obs[:, -2 * g : -g], obs[:, -g:])

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """(B,) float64 target returns for the first observations (B, state_dim) of B episodes."""
        return np.interp(self.start_distance(observations), self.distances, self.returns)

    def describe(self) -> str:
        """A short label for tables: which quantile of how many nearest starts."""
        return f"start q{self.quantile:g} of {self.neighbours} nearest"
