"""Delayed credit: a cue seen only at t = 0 decides which final action is rewarded T steps later.

Seed 000 closes by asking how S4DM and the Decision Transformer compare when trajectories are far longer than
MuJoCo's 1000 steps. This environment isolates that question. An episode has exactly `horizon` steps:

    t < cue_steps  the observation shows one of `n_cues` cues (one-hot; registered envs: cue_steps = 1);
    0 < t < T - 1  distractor steps: a random one-hot in a separate block, the cue block is zero;
    t = T - 1      the "answer" flag is set; the action taken here is judged.

Actions are `n_cues`-dimensional in [-1, 1]; only the final one matters, read as its argmax. The final step gives
reward 1 if that argmax is the cue, 0 otherwise, and terminates the episode; every other step gives 0. So the
return is 1 for a success and 0 for a failure, `info["is_success"]` says which, and a policy that never saw the
cue is right with probability 1 / n_cues (chance). A model acting at the last step must carry one cue across
T - 1 steps of distractors: a K-step window with K < T cannot see it.

The behaviour policy (`make_behavior_policy`, what `hf-s4dm collect --policy behavior` records) waits with
the zero action until the last step, then answers the cue with probability `p_correct` (default 0.5) and a
uniformly drawn wrong cue otherwise: a dataset where about half the episodes succeed, and where conditioning
on return 1 is what separates the right answer from the wrong ones.

Registered ids (on import of `hf_s4dm`): DelayedCredit-T100-v0, DelayedCredit-T1000-v0,
DelayedCredit-T10000-v0; DelayedCreditLongCue-T{100,1000,10000}-v0 show the cue for the first tenth of the
episode, then distractors up to the answer step at T - 1: a memory gap of 0.9 T with T / 10 times more cue
signal; other settings with `gym.make("DelayedCredit-v0", horizon=T, ...)`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ..checks import is_int_at_least

HORIZONS = (100, 1000, 10_000)
N_CUES = 4


def delayed_credit_id(horizon: int, long_cue: bool = False) -> str:
    """The registered id for one of `HORIZONS`: "DelayedCredit-T1000-v0" (cue at t = 0 only), or with
    `long_cue` "DelayedCreditLongCue-T1000-v0" (the cue shown for the first tenth of the episode)."""
    return f"DelayedCredit{'LongCue' if long_cue else ''}-T{horizon}-v0"


class DelayedCreditEnv(gym.Env):
    """See the module docstring. Observation (2 * n_cues + 1,) float32: cue block, distractor block, answer flag."""

    metadata = {"render_modes": []}

    def __init__(
        self, horizon: int = 1000, n_cues: int = N_CUES, distractors: bool = True, cue_steps: int = 1
    ) -> None:
        if not is_int_at_least(horizon, 2):
            raise ValueError(f"DelayedCreditEnv: horizon must be an integer >= 2, got {horizon!r}")
        if not is_int_at_least(n_cues, 2):
            raise ValueError(f"DelayedCreditEnv: n_cues must be an integer >= 2, got {n_cues!r}")
        if isinstance(cue_steps, bool) or not isinstance(cue_steps, int) or not 1 <= cue_steps < horizon:
            raise ValueError(
                f"DelayedCreditEnv: cue_steps must be an integer in [1, horizon), got {cue_steps!r}"
            )
        self.cue_steps = cue_steps
        self.horizon = horizon
        self.n_cues = n_cues
        self.distractors = distractors
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(2 * n_cues + 1,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_cues,), dtype=np.float32)
        self.cue = 0
        self.t = 0

    def _observation(self) -> np.ndarray:
        obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        if self.t == self.horizon - 1:
            obs[-1] = 1.0
        elif self.t < self.cue_steps:
            obs[self.cue] = 1.0
        elif self.distractors:
            obs[self.n_cues + int(self.np_random.integers(self.n_cues))] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.cue = int(self.np_random.integers(self.n_cues))
        self.t = 0
        return self._observation(), {"cue": self.cue}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.n_cues,) or not np.isfinite(action).all():
            raise ValueError(
                f"DelayedCreditEnv.step: action must be {self.n_cues} finite numbers, got {action!r}"
            )
        if self.t >= self.horizon:
            raise RuntimeError("DelayedCreditEnv.step called after the episode ended; call reset()")
        final = self.t == self.horizon - 1
        success = final and int(np.argmax(action)) == self.cue
        self.t += 1
        info: dict[str, Any] = {"cue": self.cue}
        if final:
            info["is_success"] = bool(success)
            obs = np.zeros(self.observation_space.shape, dtype=np.float32)  # terminal observation
        else:
            obs = self._observation()
        return obs, float(success), final, False, info

    def make_behavior_policy(self, seed: int | None = None, p_correct: float = 0.5) -> DelayedCreditBehavior:
        """The dataset's behaviour policy for this env (see `DelayedCreditBehavior`)."""
        return DelayedCreditBehavior(self.n_cues, p_correct=p_correct, seed=seed)


class DelayedCreditBehavior:
    """Waits (zero action), remembers the cue, and at the answer step answers it with probability `p_correct`,
    otherwise a uniformly drawn wrong cue; answers are ±1 one-hots. Seeded per episode."""

    def __init__(self, n_cues: int, p_correct: float = 0.5, seed: int | None = None) -> None:
        if not 0.0 <= p_correct <= 1.0:
            raise ValueError(f"DelayedCreditBehavior: p_correct must be in [0, 1], got {p_correct!r}")
        self.n_cues = n_cues
        self.p_correct = p_correct
        self.name = f"delayed-credit-behavior-p{p_correct:g}"
        self.rng = np.random.default_rng(seed)
        self.cue: int | None = None

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.cue = None

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        obs = np.asarray(observation)
        n = self.n_cues
        if obs[:n].any():
            self.cue = int(np.argmax(obs[:n]))
        action = np.zeros(n, dtype=np.float32)
        if obs[-1] > 0.5:
            if self.cue is None:
                raise ValueError(
                    "DelayedCreditBehavior: reached the answer step without seeing a cue at t = 0"
                )
            answer = self.cue
            if self.rng.random() >= self.p_correct:
                answer = int(self.rng.choice([c for c in range(n) if c != self.cue]))
            action[:] = -1.0
            action[answer] = 1.0
        return action


def register() -> None:
    """Register DelayedCredit-v0 and the ids of `HORIZONS` with gymnasium (idempotent)."""
    entry = f"{__name__}:DelayedCreditEnv"
    if "DelayedCredit-v0" not in gym.registry:
        gym.register("DelayedCredit-v0", entry_point=entry)
    for horizon in HORIZONS:
        if delayed_credit_id(horizon) not in gym.registry:
            # No TimeLimit: the episode ends itself (terminated) after exactly `horizon` steps.
            gym.register(delayed_credit_id(horizon), entry_point=entry, kwargs={"horizon": horizon})
        if delayed_credit_id(horizon, long_cue=True) not in gym.registry:
            gym.register(
                delayed_credit_id(horizon, long_cue=True),
                entry_point=entry,
                kwargs={"horizon": horizon, "cue_steps": horizon // 10},
            )


__all__ = ["HORIZONS", "N_CUES", "DelayedCreditBehavior", "DelayedCreditEnv", "delayed_credit_id", "register"]
