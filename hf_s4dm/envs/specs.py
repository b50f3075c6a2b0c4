"""Environment specs: ids, sizes, horizons, reference scores, target returns and return scales.

One frozen `EnvSpec` per environment of the two protocols: MuJoCo locomotion (seed 000, gymnasium `-v5`) and
gymnasium-robotics Fetch (seed 001, `-v4`). Everything downstream (collator, evaluator, report) reads its
numbers from here, so a checkpoint's `env_id` is enough to normalise its scores.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np

# "synthetic": the long-horizon environments of this package (graph shortest path, delayed credit).
Family = Literal["mujoco", "fetch", "synthetic"]

# Fetch returns-to-go are divided by the episode length for the sparse reward: a return over 50 steps lies in
# [−50, 0], so R/50 is minus the fraction of the remaining steps spent outside the goal, in [−1, 0].
FETCH_SPARSE_RETURN_SCALE = 50.0


@dataclass(frozen=True)
class EnvSpec:
    """Everything the package needs to know about one environment.

    `state_dim` is the flat state the models see (Fetch: observation ⊕ achieved_goal ⊕ desired_goal).
    `ref_random_score`/`ref_expert_score` are the D4RL reference returns (primary normalisation; None for
    Fetch, which reports success rates); `seed_expert_return`/`seed_random_return` the secondary normalisation
    with seed 000's own expert returns. `target_returns` is (high, low) for return-conditioned models.
    """

    env_id: str
    short_name: str
    family: Family
    state_dim: int
    act_dim: int
    max_episode_steps: int
    return_scale: float
    target_returns: tuple[float, float]
    ref_random_score: float | None = None
    ref_expert_score: float | None = None
    seed_random_return: float | None = None
    seed_expert_return: float | None = None
    reward_type: Literal["dense", "sparse"] | None = None
    observation_dim: int | None = None  # Fetch: size of the "observation" part of the flat state
    goal_dim: int = 0  # Fetch: size of achieved_goal (= size of desired_goal)
    sparse_target_returns: tuple[float, float] | None = None  # Fetch: (high, low) for the sparse reward

    @property
    def target_return_high(self) -> float:
        return self.target_returns[0]

    @property
    def target_return_low(self) -> float:
        return self.target_returns[1]


def _mujoco(
    env_id: str,
    short: str,
    state_dim: int,
    act_dim: int,
    random: float,
    expert: float,
    seed_expert: float,
    target: float,
) -> EnvSpec:
    return EnvSpec(
        env_id=env_id,
        short_name=short,
        family="mujoco",
        state_dim=state_dim,
        act_dim=act_dim,
        max_episode_steps=1000,
        return_scale=1000.0,  # Decision Transformer's scale for D4RL returns (hundreds to thousands)
        target_returns=(target, target / 2),  # seed 000: a high target and a low one of half
        ref_random_score=random,
        ref_expert_score=expert,
        # Seed 000 reports no random return of its own; the D4RL random return is the natural zero.
        seed_random_return=random,
        seed_expert_return=seed_expert,
    )


def _fetch(env_id: str, short: str, observation_dim: int, target: float, sparse_target: float) -> EnvSpec:
    return EnvSpec(
        env_id=env_id,
        short_name=short,
        family="fetch",
        state_dim=observation_dim + 2 * 3,
        act_dim=4,
        max_episode_steps=50,
        # Dense returns (−Σ goal distance in metres) over 50 steps lie in about [−25, 0] (the table is about
        # 0.5 m across); dividing by 10 puts returns-to-go in [−2.5, 0], the same order of magnitude as
        # D4RL returns-to-go divided by 1000 (0..3.6), so the embedding sees inputs of the usual size.
        return_scale=10.0,
        # High target: a little better than the scripted expert's mean return (see `hf-s4dm experts`);
        # low target: twice as far from the best return of 0 (the returns are negative: "half" is "double").
        target_returns=(target, 2 * target),
        reward_type="dense",
        observation_dim=observation_dim,
        goal_dim=3,
        sparse_target_returns=(sparse_target, max(2 * sparse_target, -50.0)),
    )


def _synthetic(
    env_id: str,
    short: str,
    state_dim: int,
    act_dim: int,
    steps: int,
    scale: float,
    targets: tuple[float, float],
) -> EnvSpec:
    return EnvSpec(
        env_id=env_id,
        short_name=short,
        family="synthetic",
        state_dim=state_dim,
        act_dim=act_dim,
        max_episode_steps=steps,
        return_scale=scale,
        target_returns=targets,
    )


_SPECS: tuple[EnvSpec, ...] = (
    # D4RL reference scores (random / expert) from d4rl/infos.py; seed 000's expert returns from its Table 2 text.
    _mujoco("Hopper-v5", "hopper", 11, 3, -20.272305, 3234.3, 3511.0, 3600.0),
    _mujoco("HalfCheetah-v5", "halfcheetah", 17, 6, -280.178953, 12135.0, 10656.0, 12000.0),
    _mujoco("Walker2d-v5", "walker2d", 17, 6, 1.629008, 4592.3, 4920.0, 5000.0),
    # Fetch targets from the scripted experts' means over seeds 0..99 (dense / sparse), rounded up.
    _fetch("FetchReach-v4", "fetchreach", 10, -0.25, -1.0),
    _fetch("FetchPush-v4", "fetchpush", 25, -3.0, -15.0),
    _fetch("FetchPickAndPlace-v4", "fetchpickandplace", 25, -3.0, -12.0),
    _fetch("FetchSlide-v4", "fetchslide", 25, -8.0, -30.0),
    # Graph shortest path (hf_s4dm/envs/graph.py): returns in [-20, 0]; the high target is the best return, 0.
    _synthetic("GraphShortestPath-v0", "graph", 40, 20, 20, 10.0, (0.0, -10.0)),
    # Delayed credit (hf_s4dm/envs/delayed_credit.py): return 1 = success, 0 = failure.
    _synthetic("DelayedCredit-T100-v0", "delayedcredit100", 9, 4, 100, 1.0, (1.0, 0.0)),
    _synthetic("DelayedCredit-T1000-v0", "delayedcredit1000", 9, 4, 1000, 1.0, (1.0, 0.0)),
    _synthetic("DelayedCredit-T10000-v0", "delayedcredit10000", 9, 4, 10_000, 1.0, (1.0, 0.0)),
    # ... with the cue shown for the first tenth of the episode
    _synthetic("DelayedCreditLongCue-T100-v0", "delayedcreditlongcue100", 9, 4, 100, 1.0, (1.0, 0.0)),
    _synthetic("DelayedCreditLongCue-T1000-v0", "delayedcreditlongcue1000", 9, 4, 1000, 1.0, (1.0, 0.0)),
    _synthetic("DelayedCreditLongCue-T10000-v0", "delayedcreditlongcue10000", 9, 4, 10_000, 1.0, (1.0, 0.0)),
)
_BY_KEY: dict[str, EnvSpec] = {}
for _s in _SPECS:
    _BY_KEY[_s.env_id.lower()] = _s
    _BY_KEY[_s.short_name] = _s
    _BY_KEY[_s.env_id.split("-")[0].lower()] = _s  # "hopper", "fetchpush"
    if _s.family == "fetch":
        _BY_KEY[_s.short_name.removeprefix("fetch")] = _s  # "push", "pickandplace"
for _s in _SPECS:  # "delayedcredit" alone would be ambiguous: drop the shared prefix key
    if _s.family == "synthetic" and _s.short_name.startswith("delayedcredit"):
        _BY_KEY.pop("delayedcredit", None)
        _BY_KEY.pop("delayedcreditlongcue", None)


def known_env_ids() -> list[str]:
    """The full ids of every environment with a spec, in registry order."""
    return [s.env_id for s in _SPECS]


def _key(env_id: str) -> str:
    return env_id.strip().lower().replace("_", "").replace(" ", "")


def get_spec(env_id: str, reward_type: Literal["dense", "sparse"] | None = None) -> EnvSpec:
    """The `EnvSpec` for a full id ("Hopper-v5") or a short name ("hopper", "fetchpush", "push").

    For Fetch, `reward_type="sparse"` returns the spec with the sparse reward and its return scale (50).
    Raises ValueError naming the unknown id and listing the known ones.
    """
    if not isinstance(env_id, str):
        raise ValueError(
            f"env_id must be a string such as 'Hopper-v5', got {type(env_id).__name__} {env_id!r}"
        )
    spec = _BY_KEY.get(_key(env_id))
    if spec is None:
        raise ValueError(
            f"unknown environment {env_id!r}; known: {', '.join(known_env_ids())} "
            f"(short names such as 'hopper' or 'fetchpush' work too)"
        )
    if reward_type is None or reward_type == spec.reward_type:
        return spec
    if spec.family != "fetch":
        raise ValueError(
            f"{spec.env_id}: reward_type applies to Fetch environments only, got {reward_type!r}"
        )
    if reward_type != "sparse":
        raise ValueError(f"{spec.env_id}: reward_type must be 'dense' or 'sparse', got {reward_type!r}")
    return dataclasses.replace(
        spec,
        reward_type="sparse",
        return_scale=FETCH_SPARSE_RETURN_SCALE,
        target_returns=spec.sparse_target_returns,
    )


def all_specs() -> list[EnvSpec]:
    """Every spec, in registry order (MuJoCo first, then Fetch)."""
    return list(_SPECS)


def _normalize(
    env_id: str, returns: float | np.ndarray, low: float | None, high: float | None, what: str
) -> float | np.ndarray:
    spec = get_spec(env_id)
    if low is None or high is None:
        raise ValueError(
            f"{spec.env_id} has no {what} (Fetch environments are scored by success rate, not normalised return)"
        )
    r = np.asarray(returns, dtype=np.float64)
    if not np.isfinite(r).all():
        raise ValueError(f"{spec.env_id}: returns to normalise must be finite, got {returns!r}")
    score = 100.0 * (r - low) / (high - low)
    return float(score) if score.ndim == 0 else score


def minari_reference_scores(
    env_id: str, reward_type: Literal["dense", "sparse"] | None = None
) -> tuple[float, float]:
    """(ref_min_score, ref_max_score) for a Minari dataset of `env_id`, so that `minari.get_normalized_score`
    works on the datasets this package writes: D4RL's random and expert returns for MuJoCo (100 × Minari's
    score is then `normalized_score`); for the others, which have no published reference returns, the spec's
    low and high target returns (Fetch: those of the recorded `reward_type`). Raises ValueError for an
    unknown env id.
    """
    spec = get_spec(env_id, reward_type)
    if spec.ref_random_score is not None and spec.ref_expert_score is not None:
        return spec.ref_random_score, spec.ref_expert_score
    low, high = spec.target_return_low, spec.target_return_high
    return min(low, high), max(low, high)


def normalized_score(env_id: str, returns: float | np.ndarray) -> float | np.ndarray:
    """D4RL normalised score 100·(R − R_random)/(R_expert − R_random) with the D4RL reference returns.

    Returns a float for a scalar return and an array of the same shape for an array of returns.
    """
    spec = get_spec(env_id)
    return _normalize(env_id, returns, spec.ref_random_score, spec.ref_expert_score, "D4RL reference scores")


def seed_normalized_score(env_id: str, returns: float | np.ndarray) -> float | np.ndarray:
    """Secondary normalised score against seed 000's own expert returns (zero at the D4RL random return).

    Returns a float for a scalar return and an array of the same shape for an array of returns.
    """
    spec = get_spec(env_id)
    return _normalize(
        env_id, returns, spec.seed_random_return, spec.seed_expert_return, "seed 000 expert return"
    )
