"""`DecisionPolicy`: a trained S4DM, Decision Transformer or BC checkpoint as a policy that maps observations to
actions, for anyone who wants actions, not tensors.

    policy = DecisionPolicy.from_pretrained("runs/s4dm-hopper", target_return=3600)
    obs, _ = env.reset(seed=0)
    policy.reset()
    reward = None
    while True:
        action = policy.act(obs, reward)          # (act_dim,) float32
        obs, reward, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break

As LeRobot's `select_action` / `reset` and SB3's `predict`, the policy keeps the episode's context itself: it
normalises states with the checkpoint's statistics (`Normalization`), divides the target return by the return
scale and lowers it by each reward it is given (ρ' = ρ − r, seed 000), counts the timesteps, flattens a Fetch
goal observation (a dict of observation / achieved_goal / desired_goal), and acts either through the model's
recurrent `step` (constant work per step) or over a sliding window of its last K steps (the Decision
Transformer's way). A batch of B observations (B, state_dim) gives B actions: the evaluator drives B
environments with one policy.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from ..checks import is_int_at_least
from ..envs.fetch import flatten_goal_observation
from ..models.normalization import Normalization
from .start_targets import StartTargets

_KINDS = {"s4_decision": "s4dm", "decision_transformer": "dt", "behavior_cloning": "bc"}
DT_DEFAULT_WINDOW = 20  # the DT reference's K, for checkpoints that do not record their context
POLICY_KWARGS = ("state_mean", "state_std", "return_scale", "context")  # DecisionPolicy's own keywords


def model_kind(model: torch.nn.Module) -> str:
    """'s4dm', 'dt' or 'bc' from the model's config."""
    model_type = getattr(getattr(model, "config", None), "model_type", None)
    if model_type not in _KINDS:
        raise ValueError(f"cannot evaluate a model of type {model_type!r}; expected one of {sorted(_KINDS)}")
    return _KINDS[model_type]


def auto_context(config: Any, kind: str) -> str | int:
    """The context a model acts with by default: the one it was trained with (`config.context_length`, written
    by the collator; 0 = whole episodes).

    S4DM trained on K-step segments acts over a K-step window, as the Decision Transformer does. Run as a
    recurrence over the whole episode it would meet kernel lags it never trained on: on hopper-medium the same
    checkpoint returned 839 recurrently and 1656 over its 20-step window (results/quality, "context"). S4DM
    trained on whole episodes acts recurrently, in constant time per step. BC's `step` keeps its own window.
    Checkpoints without the field: DT 20 steps, the others recurrent.
    """
    K = getattr(config, "context_length", None)
    if kind == "dt":
        return K or DT_DEFAULT_WINDOW
    if kind == "s4dm" and K:
        return int(K)
    return "recurrent"


def check_context(context: str | int, kind: str, where: str = "DecisionPolicy") -> None:
    if context == "recurrent" and kind == "dt":
        raise ValueError(f"{where}: the Decision Transformer has no recurrent mode; use context=K (e.g. 20)")
    if context != "recurrent" and not is_int_at_least(context):
        raise ValueError(f"{where}: context must be 'auto', 'recurrent' or a positive int K, got {context!r}")


def bounded(action: torch.Tensor, model: torch.nn.Module) -> torch.Tensor:
    """A linear action head's output (`config.action_tanh=False`) clipped to [-1, 1], every supported
    environment's action box, before it is played and fed back as the next step's action token; a tanh head's
    output is already inside."""
    return action if getattr(model.config, "action_tanh", True) else action.clamp(-1.0, 1.0)


class _Recurrent:
    """S4DM / BC through `model.step`: constant work per environment step."""

    def __init__(self, model: torch.nn.Module) -> None:
        self.model, self.cache, self.prev = model, None, None

    def act(self, states: torch.Tensor, rtg: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        action, self.cache = self.model.step(states, rtg, timesteps, prev_actions=self.prev, cache=self.cache)
        self.prev = action = bounded(action, self.model)
        return action


class _Window:
    """Any model over its last K steps (the Decision Transformer's evaluation, seed 000 Algorithm 3)."""

    def __init__(self, model: torch.nn.Module, K: int, act_dim: int) -> None:
        self.model, self.K, self.act_dim = model, K, act_dim
        self.states: list[torch.Tensor] = []
        self.rtg: list[torch.Tensor] = []
        self.timesteps: list[torch.Tensor] = []
        self.actions: list[torch.Tensor] = []

    def act(self, states: torch.Tensor, rtg: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        self.states.append(states)
        self.rtg.append(rtg)
        self.timesteps.append(timesteps)
        self.actions.append(torch.zeros(states.shape[0], self.act_dim, device=states.device))  # a_t unknown yet
        s = torch.stack(self.states[-self.K :], dim=1)  # (B, k, state_dim), k <= K
        a = torch.stack(self.actions[-self.K :], dim=1)  # (B, k, act_dim)
        out = self.model(
            states=s,
            actions=a,
            rewards=torch.zeros(s.shape[0], s.shape[1], 1, device=s.device),
            returns_to_go=torch.stack(self.rtg[-self.K :], dim=1),  # (B, k, 1)
            timesteps=torch.stack(self.timesteps[-self.K :], dim=1),  # (B, k)
            attention_mask=torch.ones(s.shape[0], s.shape[1], dtype=torch.long, device=s.device),
        )
        action = bounded(out.action_preds[:, -1], self.model)  # (B, act_dim)
        self.actions[-1] = action
        return action


class DecisionPolicy:
    """A return-conditioned policy over a trained S4DM, stock `DecisionTransformerModel` or BC model.

    `target_return` is the return asked for at the start of an episode (default: the checkpoint's first
    `config.target_returns`, the high target it was validated with), or a callable that maps the first
    (unnormalised, flattened) observations (B, state_dim) of an episode to B targets, one per copy: a
    `StartTargets` asks each start for what the data earned from starts like it (goal tasks); "start" is the
    table the checkpoint's training run recorded (`config.start_targets`, Fetch). `state_mean`, `state_std`, `return_scale`
    replace the checkpoint's statistics; a checkpoint without them needs them here (ValueError otherwise).
    `context`: "auto" (the training context, `auto_context`), "recurrent", or K for a K-step window.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        target_return: float | str | Callable[[np.ndarray], np.ndarray] | None = None,
        *,
        state_mean: Sequence[float] | None = None,
        state_std: Sequence[float] | None = None,
        return_scale: float | None = None,
        context: str | int = "auto",
    ) -> None:
        self.kind = model_kind(model)
        self.model = model.eval()
        config = model.config
        self.normalization = Normalization.from_config(config, state_mean, state_std, return_scale)
        if target_return is None:
            targets = getattr(config, "target_returns", None)
            if not targets:
                raise ValueError(
                    f"{getattr(config, '_name_or_path', None) or type(config).__name__}: the checkpoint records no "
                    "target_returns; pass target_return=... (the return to ask the policy for)"
                )
            target_return = float(targets[0])
        if isinstance(target_return, str) and target_return == "start":
            target_return = StartTargets.of_model(config)
        # a callable target is read at an episode's first observation (`act`); `target_return` is then None
        self.target_fn = target_return if callable(target_return) else None
        self.target_return = None if self.target_fn is not None else float(target_return)
        self.context = auto_context(config, self.kind) if context == "auto" else context
        check_context(self.context, self.kind)
        self.max_ep_len = getattr(config, "max_ep_len", 4096)
        self.device = next(model.parameters()).device
        # host-side (numpy, float32) state statistics: an observation is normalised before it becomes a tensor
        self._mean = np.asarray(self.normalization.state_mean, dtype=np.float32)  # (state_dim,)
        self._std = np.asarray(self.normalization.state_std, dtype=np.float32)
        self.reset()

    @classmethod
    def from_pretrained(cls, path_or_id: str, target_return: float | None = None, **kwargs: Any) -> DecisionPolicy:
        """The policy of the checkpoint in `path_or_id` (a folder or a hub id). `state_mean`, `state_std`,
        `return_scale` and `context` go to the policy (see the class); every other keyword to
        `AutoModel.from_pretrained` (e.g. `trust_remote_code=True`, `revision=`)."""
        from transformers import AutoModel  # hf_s4dm, this package's parent, has registered S4DM and BC

        policy_kwargs = {k: kwargs.pop(k) for k in POLICY_KWARGS if k in kwargs}
        return cls(AutoModel.from_pretrained(path_or_id, **kwargs), target_return, **policy_kwargs)

    @property
    def return_scale(self) -> float:
        return self.normalization.return_scale

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: the full target return, timestep 0, an empty context. `seed` seeds torch (the
        policies act deterministically; the seed is for models or wrappers that sample)."""
        if seed is not None:
            torch.manual_seed(seed)
        self._t = 0
        self._rtg: np.ndarray | None = None  # (B, 1) float32 scaled returns-to-go, made at the first act
        self._actor = (
            _Recurrent(self.model)
            if self.context == "recurrent"
            else _Window(self.model, self.context, self.model.config.act_dim)
        )

    def _states(self, observation: Any) -> tuple[torch.Tensor, np.ndarray, bool]:
        """(B, state_dim) normalised states, the raw float32 batch and whether the observation was a single one
        (no batch axis)."""
        if isinstance(observation, Mapping):  # a Fetch goal observation
            observation = flatten_goal_observation(observation)
        obs = np.asarray(observation, dtype=np.float32)
        single = obs.ndim == 1
        if single:
            obs = obs[None]
        if obs.ndim != 2 or obs.shape[1] != self._mean.shape[0]:
            raise ValueError(
                f"DecisionPolicy.act: expected an observation of {self._mean.shape[0]} values (or a batch "
                f"(B, {self._mean.shape[0]})), got shape {tuple(obs.shape)}"
            )
        # float32 arithmetic on the host, as torch's on the CPU (the same IEEE roundings), one copy to the device
        return torch.from_numpy((obs - self._mean) / self._std).to(self.device), obs, single

    def _first_rtg(self, raw: np.ndarray) -> np.ndarray:
        """(B, 1) float32 scaled returns-to-go of an episode's first step: the target, or `target_fn`'s one per copy."""
        B = raw.shape[0]
        if self.target_fn is None:
            return np.full((B, 1), self.target_return / self.return_scale, dtype=np.float32)
        targets = np.asarray(self.target_fn(raw), dtype=np.float64).reshape(-1)
        if targets.shape != (B,) or not np.isfinite(targets).all():
            raise ValueError(
                f"DecisionPolicy: the target function {self.target_fn!r} must return {B} finite targets for {B} "
                f"observations, got shape {targets.shape}{'' if np.isfinite(targets).all() else ' with non-finite values'}"
            )
        self.episode_targets = targets  # what each copy was asked for, for the record
        return (targets / self.return_scale).astype(np.float32)[:, None]

    def act(self, observation: Any, reward: float | np.ndarray | None = None) -> np.ndarray:
        """The action for `observation` (state_dim,) or a batch (B, state_dim), as float32 (act_dim,) or (B, act_dim).

        `reward` is the reward the previous action earned (None on an episode's first step): the returns-to-go
        drop by it before the model acts.
        """
        states, raw, single = self._states(observation)
        B = states.shape[0]
        if self._rtg is None:
            self._rtg = self._first_rtg(raw)
        elif self._rtg.shape[0] != B:
            raise ValueError(f"DecisionPolicy.act: {B} observations but this episode started with {self._rtg.shape[0]}")
        if reward is not None and self._t > 0:
            r = np.asarray(reward, dtype=np.float32).reshape(B, 1)
            self._rtg = self._rtg - r / np.float32(self.return_scale)
        rtg = torch.from_numpy(self._rtg).to(self.device)
        timesteps = torch.from_numpy(np.full((B,), min(self._t, self.max_ep_len - 1), dtype=np.int64)).to(self.device)
        with torch.inference_mode():
            action = self._actor.act(states, rtg, timesteps)  # (B, act_dim)
        self._t += 1
        action = action.float().cpu().numpy()
        return action[0] if single else action
