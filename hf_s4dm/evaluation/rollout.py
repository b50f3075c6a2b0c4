"""Return-conditioned rollouts of S4DM, the stock Decision Transformer and BC in real simulators.

Many episodes run at once, with one batched model call per environment step. The copies are stepped
in-process, and only while their episode lasts: a `gymnasium.vector.SyncVectorEnv` steps every copy at every
step, so with episodes of mixed lengths (Hopper: 200-1000 steps) it spent about a third of its simulator steps
on new, auto-reset episodes that no one reads (`benchmarks/eval_overhead.py`). Episode i is seeded `seed + i`.
The target return is reduced by each reward (ρ' = ρ − r, seed 000). S4DM (and BC) can act through their
recurrent `step` over the whole episode (`context="recurrent"`); any model can act over a sliding window of
its last K steps (`context=K`), which is how the Decision Transformer acts. By default each model acts with
the context it was trained with (`auto_context`).

Fetch success at a horizon H (seed 001, Table 2: H = 50 and 100) is "the achieved goal came within 0.05 of the
desired goal at some step t < H", not "is within 0.05 at step H − 1". Seed 001 measures "trials which are able
to successfully reach the goal state"; reaching it is what the task asks, and the "some step" reading makes
success at 50 and at 100 two readings of one 100-step rollout, with success_50 <= success_100 by construction.
`success_rate()` with no horizon keeps the final-step reading for reference.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from ..checks import is_int_at_least
from ..envs.make import make_env
from ..envs.specs import get_spec, normalized_score, seed_normalized_score
from .policy import DecisionPolicy, auto_context, check_context, model_kind
from .start_targets import StartTargets

logger = logging.getLogger(__name__)

# Fetch success is reported at these horizons (seed 001, Table 2) whenever the rollout ran at least that long.
SUCCESS_HORIZONS = (50, 100)


@dataclass
class EpisodeRecord:
    """One evaluation episode: its seed, return, length, success (Fetch) and a fault, if it could not be played
    to its end: "env error: ..." (reset or step raised, or returned something malformed), "unstable
    simulation: ..." (the simulator's state or reward went non-finite after a finite action) or "model: ..."
    (the model's action was non-finite). A faulted episode's return counts in no aggregate."""

    seed: int
    episode_return: float = 0.0
    length: int = 0
    success: bool | None = None
    first_success_step: int | None = None
    fault: str | None = None
    target_return: float | None = None  # this episode's own target, where it had one (`StartTargets`)


@dataclass
class EvaluationResult:
    """Per-episode records and their aggregates for one model, environment and target return."""

    env_id: str
    model_type: str
    target_return: float
    context: str
    episodes: list[EpisodeRecord] = field(default_factory=list)
    wall_time_s: float = 0.0
    max_episode_steps: int | None = None  # the rollout horizon; None: the spec's
    target_rule: str | None = None  # per-episode targets (`StartTargets.describe`); target_return is then their mean

    @property
    def played(self) -> list[EpisodeRecord]:
        """The episodes that ran to their end without a fault: the only ones any aggregate counts."""
        return [e for e in self.episodes if e.fault is None]

    @property
    def returns(self) -> np.ndarray:
        """Returns of the played episodes (faulted ones excluded)."""
        return np.array([e.episode_return for e in self.played], dtype=np.float64)

    def fault_counts(self) -> dict[str, int]:
        """How many episodes faulted for each reason."""
        counts: dict[str, int] = {}
        for e in self.episodes:
            if e.fault is not None:
                counts[e.fault] = counts.get(e.fault, 0) + 1
        return counts

    def success_rate(self, horizon: int | None = None) -> float | None:
        """Fraction of episodes within 0.05 of the goal at some step t < `horizon` (seed 001's success at 50
        and 100 steps), or at the episode's last step (`horizon=None`). None for environments without success.
        """
        played = self.played
        if not played or played[0].success is None:
            return None
        if horizon is None:
            return float(np.mean([bool(e.success) for e in played]))
        return float(
            np.mean([e.first_success_step is not None and e.first_success_step < horizon for e in played])
        )

    def aggregates(self) -> dict[str, float | None]:
        """Episode count (`episodes`: played to the end; `faults`: could not be, see `EpisodeRecord`), and over
        the played episodes only: return mean / std / s.e., mean length; for MuJoCo the D4RL-normalised score
        (mean and s.e.) and the seed-expert-normalised score; for Fetch and the synthetic long-horizon envs the
        final-step success rate; for Fetch also `success_rate_50` / `success_rate_100` for each horizon the
        rollout reached."""
        r = self.returns
        n = len(r)
        std = float(r.std(ddof=1)) if n > 1 else 0.0
        spec = get_spec(self.env_id)
        out: dict[str, float | None] = {
            "episodes": n,
            "return_mean": float(r.mean()) if n else math.nan,
            "return_std": std,
            "return_sem": std / math.sqrt(n) if n > 1 else 0.0,
            "length_mean": float(np.mean([e.length for e in self.played])) if n else math.nan,
            "faults": len(self.episodes) - n,
        }
        if spec.ref_expert_score is not None and n:
            scores = normalized_score(self.env_id, r)
            out["normalized_score"] = float(np.mean(scores))
            out["normalized_score_sem"] = float(np.std(scores, ddof=1) / math.sqrt(n)) if n > 1 else 0.0
            out["seed_normalized_score"] = float(np.mean(seed_normalized_score(self.env_id, r)))
        if spec.family != "mujoco":
            out["success_rate"] = self.success_rate()
        if spec.family == "fetch":
            horizon = self.max_episode_steps or spec.max_episode_steps
            for h in SUCCESS_HORIZONS:
                if horizon >= h:
                    out[f"success_rate_{h}"] = self.success_rate(h)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "env_id": self.env_id,
            "model_type": self.model_type,
            "target_return": self.target_return,
            "target_rule": self.target_rule,
            "context": self.context,
            "max_episode_steps": self.max_episode_steps,
            "wall_time_s": self.wall_time_s,
            "aggregates": self.aggregates(),
            "episodes": [asdict(e) for e in self.episodes],
        }


class FaultTolerantEnv(gym.Wrapper):
    """Ends the episode, not the evaluation, when it cannot go on, with `info["fault"]` saying why:

    - "env error: ...": `reset` or `step` raised, or returned an observation of the wrong shape or a reward that
      is not a number;
    - "unstable simulation: ...": the state or reward went non-finite after a finite action (the simulator's
      fault);
    - "model: ...": the action to take is non-finite (the model's fault; the simulator is not stepped).

    After a fault the episode is over: `step` returns terminated=True and the fault until the next `reset`.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._last_obs = None
        self._fault: str | None = None
        space = env.observation_space  # read once: every step checks against it
        self._box_shape = space.shape if isinstance(space, gym.spaces.Box) else None  # None: no Box checks

    def _placeholder(self) -> np.ndarray:
        # a vector env needs an observation of the right shape from every copy, even a broken one
        if self._last_obs is not None:
            return self._last_obs
        return np.zeros(self.observation_space.shape, dtype=self.observation_space.dtype)

    def _malformed(self, obs: Any) -> str | None:
        """What is wrong with the form of a Box observation (not numbers, wrong shape), or None."""
        if self._box_shape is None:
            return None
        if isinstance(obs, np.ndarray) and obs.dtype.kind in "fiu":  # the usual case, without a copy
            shape = obs.shape
        else:
            try:
                shape = np.asarray(obs, dtype=np.float64).shape
            except (TypeError, ValueError):
                return f"observation is not numeric ({type(obs).__name__})"
        if shape != self._box_shape:
            return f"observation has shape {shape}, the observation space {self._box_shape}"
        return None

    def reset(self, **kwargs):
        self._fault, self._last_obs = None, None
        try:
            obs, info = self.env.reset(**kwargs)
        except Exception as exc:  # noqa: BLE001 - a failing reset ends this episode only
            self._fault = f"env error: reset raised {type(exc).__name__}: {exc}"
        else:
            bad = self._malformed(obs)
            if bad is None and self._box_shape is not None and not np.isfinite(obs).all():
                bad = "observation is non-finite"
            self._fault = None if bad is None else f"env error: reset returned an {bad}"
        if self._fault is not None:
            return self._placeholder(), {"fault": self._fault}
        self._last_obs = obs
        return obs, info

    def step(self, action):
        if self._fault is not None:  # the episode already ended with a fault
            return self._placeholder(), 0.0, True, False, {"fault": self._fault}
        if not np.isfinite(action).all():
            self._fault = "model: non-finite action (NaN or inf)"
            return self._placeholder(), 0.0, True, False, {"fault": self._fault}
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
        except Exception as exc:  # noqa: BLE001 - any simulator failure ends this episode only
            self._fault = f"env error: step raised {type(exc).__name__}: {exc}"
            return self._placeholder(), 0.0, True, False, {"fault": self._fault}
        bad = self._malformed(obs)
        if bad is not None:
            self._fault = f"env error: step returned an {bad}"
        elif not isinstance(reward, float) and (
            np.ndim(reward) != 0 or np.asarray(reward).dtype.kind not in "iuf"
        ):  # a Python or NumPy float (np.float64 is a float) passes without building an array
            self._fault = f"env error: step returned reward {reward!r}, not a number"
        elif not math.isfinite(float(reward)) or (self._box_shape is not None and not np.isfinite(obs).all()):
            self._fault = "unstable simulation: non-finite state or reward after a finite action"
        if self._fault is not None:
            return self._placeholder(), 0.0, True, False, {"fault": self._fault}
        self._last_obs = obs
        return obs, reward, terminated, truncated, info


def first_non_finite(model: torch.nn.Module) -> tuple[str, int, int] | None:
    """(name, NaN/inf count, size) of the first floating parameter or buffer of `model` that holds NaN or inf,
    or None. Cheap when all is well: one fused norm over the tensors and one device sync."""
    tensors = [(n, t) for n, t in [*model.named_parameters(), *model.named_buffers()] if t.is_floating_point()]
    if not tensors:
        return None
    with torch.no_grad():
        norms = torch._foreach_norm([t.detach() for _, t in tensors], ord=float("inf"))  # NaN/inf propagate
        if bool(torch.isfinite(torch.stack(norms)).all()):
            return None
        for name, t in tensors:
            bad = int((~torch.isfinite(t)).sum())
            if bad:
                return name, bad, t.numel()
    return None


def check_finite_parameters(model: torch.nn.Module, where: str = "evaluate") -> None:
    """Raises ValueError naming the first parameter or buffer holding NaN or inf: such a model has diverged or
    its checkpoint is corrupt, and any number it produced would not mean anything."""
    bad = first_non_finite(model)
    if bad is not None:
        name, count, numel = bad
        raise ValueError(
            f"{where}: the model's {name} holds {count} NaN or inf value(s) of {numel}; the model diverged or its "
            "checkpoint is corrupt. Evaluate an earlier checkpoint (checkpoint-* of its run)"
        )


class EvaluationFaulted(RuntimeError):
    """Every episode of an evaluation faulted: there is no return to report."""


def _target_rule(target_return: Any) -> str | None:
    """How per-episode targets were chosen (`StartTargets.describe`, or the callable's repr); None for a number."""
    if not callable(target_return):
        return None
    describe = getattr(target_return, "describe", None)
    return describe() if callable(describe) else repr(target_return)


def evaluate(
    model: torch.nn.Module,
    env_id: str | None = None,
    n_episodes: int = 10,
    target_return: float | None = None,
    seed: int = 0,
    context: str | int = "auto",
    max_episode_steps: int | None = None,
    reward_type: str | None = None,
    progress: bool | tqdm = True,
    num_threads: int | None = 1,
    env_fn: Callable[[], gym.Env] | None = None,
    state_mean: Sequence[float] | None = None,
    state_std: Sequence[float] | None = None,
    return_scale: float | None = None,
) -> EvaluationResult:
    """Roll out `model` for `n_episodes` seeded episodes (seed + i) at once; returns the records and aggregates.

    `env_id` defaults to the checkpoint's `config.env_id`, `target_return` to its first `target_returns` entry or
    the spec's high target; a callable `target_return` (a `StartTargets`, or "start" for the table the
    checkpoint's training run recorded) gives each copy its own target from its
    first observation (recorded in `EpisodeRecord.target_return`; the result's `target_return` is their mean). `context`: "auto" (the training context: see `auto_context`),
    "recurrent", or an int K for a K-step window. `num_threads` bounds torch's intra-op threads during the
    rollout (None: leave as is): per-step model calls work on tiny tensors, where thread synchronisation costs
    more than it saves, and the simulator runs on the main thread anyway. `env_fn` builds one copy of the
    environment (default: `make_env` of the spec with the horizon and reward type); each copy is wrapped in
    `FaultTolerantEnv`, so a copy that raises or goes non-finite ends only its own episode. Fetch success is
    recorded at every step, so `max_episode_steps=100` gives success at both 50 and 100 steps. `progress`
    shows a bar over the environment steps; given a `tqdm` bar instead, the rollout advances that bar by its
    horizon (so one bar can follow several rollouts) and leaves it open. The model acts through a
    `DecisionPolicy` (normalisation, returns-to-go, context); `state_mean`, `state_std` and `return_scale`
    are for a model whose config lacks them (ValueError otherwise).
    """
    kind = model_kind(model)
    config = model.config
    env_id = env_id or getattr(config, "env_id", None)
    if env_id is None:
        raise ValueError("evaluate: pass env_id (the model's config has no env_id)")
    spec = get_spec(env_id)
    if (config.state_dim, config.act_dim) != (spec.state_dim, spec.act_dim):
        raise ValueError(
            f"evaluate: model expects state_dim={config.state_dim}, act_dim={config.act_dim} but {spec.env_id} "
            f"has state_dim={spec.state_dim}, act_dim={spec.act_dim}"
        )
    if not is_int_at_least(n_episodes):
        raise ValueError(f"evaluate: n_episodes must be a positive integer, got {n_episodes!r}")
    if max_episode_steps is not None and not is_int_at_least(max_episode_steps):
        raise ValueError(
            f"evaluate: max_episode_steps must be a positive integer or None (default {spec.max_episode_steps} "
            f"for {spec.env_id}), got {max_episode_steps!r}"
        )
    if context == "auto":
        context = auto_context(config, kind)
    check_context(context, kind, where="evaluate")
    if isinstance(target_return, str) and target_return == "start":
        target_return = StartTargets.of_model(config)
    if target_return is None:
        targets = getattr(config, "target_returns", None)
        target_return = float(targets[0]) if targets else spec.target_return_high
    reward_type = reward_type or spec.reward_type or "dense"
    env_kwargs = {"reward_type": reward_type} if spec.family == "fetch" else {}

    check_finite_parameters(model)
    was_training = model.training
    policy = DecisionPolicy(
        model, target_return, state_mean=state_mean, state_std=state_std, return_scale=return_scale, context=context
    )  # puts the model in eval mode; restored below
    horizon = max_episode_steps or spec.max_episode_steps
    if env_fn is None:

        def env_fn() -> gym.Env:
            return make_env(spec.env_id, max_episode_steps=horizon, **env_kwargs)

    envs = [FaultTolerantEnv(env_fn()) for _ in range(n_episodes)]
    space = envs[0].observation_space
    obs = gym.vector.utils.create_empty_array(space, n_episodes)  # the batch the policy sees, filled in place
    records = [EpisodeRecord(seed=seed + i) for i in range(n_episodes)]
    start = time.perf_counter()
    threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        last = []  # each copy's latest observation; a finished copy keeps its last one
        for i, env in enumerate(envs):
            o, info = env.reset(seed=seed + i)
            if "fault" in info:
                records[i].fault = str(info["fault"])
            last.append(o)
        done = np.array([rec.fault is not None for rec in records])
        reward = np.zeros(n_episodes)  # the reward of each copy's previous action: its returns-to-go drop by it
        own_bar = not isinstance(progress, tqdm)
        bar = (
            tqdm(total=horizon, desc=f"eval {kind} {spec.env_id}", unit="step", disable=not progress, leave=False)
            if own_bar
            else progress
        )
        steps_done = 0
        for t in range(horizon):
            gym.vector.utils.concatenate(space, last, obs)
            action = policy.act(obs, reward if t else None).astype(np.float64)  # (n, act_dim)
            if t == 0 and policy.target_fn is not None:
                for rec, target in zip(records, policy.episode_targets):
                    rec.target_return = float(target)
            for i in np.flatnonzero(~done):  # only the copies still playing: a finished one is not stepped again
                last[i], r, terminated, truncated, info = envs[i].step(action[i])
                rec = records[i]
                reward[i] = r
                rec.episode_return += float(r)
                rec.length += 1
                if "fault" in info:
                    rec.fault = str(info["fault"])
                if "is_success" in info:
                    rec.success = bool(info["is_success"])
                    if rec.success and rec.first_success_step is None:
                        rec.first_success_step = t
                done[i] = terminated or truncated
            reward[done] = 0.0  # finished copies: their rows are still in the batch, but nothing reads them
            bar.update(1)
            steps_done += 1
            if done.all():
                break
        if own_bar:
            bar.close()
        else:
            bar.update(horizon - steps_done)  # episodes that ended early: the rest of this rollout's share
    finally:
        for env in envs:
            env.close()
        model.train(was_training)
        torch.set_num_threads(threads)
    result = EvaluationResult(
        env_id=spec.env_id,
        model_type=kind,
        target_return=(
            float(np.mean([r.target_return for r in records])) if policy.target_fn is not None else float(target_return)
        ),
        target_rule=_target_rule(target_return),
        context=str(context),
        episodes=records,
        wall_time_s=time.perf_counter() - start,
        max_episode_steps=horizon,
    )
    faults = result.fault_counts()
    summary = "; ".join(f"{k} x{v}" for k, v in faults.items())
    if not result.played:
        raise EvaluationFaulted(
            f"evaluate {kind} on {spec.env_id}: all {n_episodes} episodes faulted, there is no return to report "
            f"({summary})"
        )
    if faults:
        logger.warning(
            "evaluate %s on %s: %d of %d episodes faulted and count in no aggregate (%s)",
            kind, spec.env_id, sum(faults.values()), n_episodes, summary,
        )  # fmt: skip
    return result
