"""BehaviorCloningConfig: the seeds' third column, an MLP from the current (or last K) states to the action."""

from __future__ import annotations

from huggingface_hub.dataclasses import strict
from transformers import PreTrainedConfig

ACTIVATIONS = ("relu", "gelu", "tanh", "silu")


@strict
class BehaviorCloningConfig(PreTrainedConfig):
    r"""
    Configuration of [`BehaviorCloningModel`].

    state_dim / act_dim (`int`): environment state and action sizes.
    context_steps (`int`, defaults to 1): the MLP sees the last `context_steps` states (1 = current state only).
    hidden_size (`int`, defaults to 256), n_layer (`int`, defaults to 2): width and number of hidden layers.
    dropout (`float`, defaults to 0.1), activation (`str`, defaults to `"relu"`), action_tanh (`bool`).
    state_mean / state_std / return_scale / env_id / target_returns: written by the collator and the trainer,
        as in [`S4DecisionConfig`], so a checkpoint evaluates without its dataset.
    """

    model_type = "behavior_cloning"
    attribute_map = {"num_hidden_layers": "n_layer"}

    state_dim: int = 17
    act_dim: int = 6
    context_steps: int = 1
    hidden_size: int = 256
    n_layer: int = 2
    dropout: float | int = 0.1
    activation: str = "relu"
    action_tanh: bool = True
    max_ep_len: int = 4096
    state_mean: list[float] | None = None
    state_std: list[float] | None = None
    return_scale: float | int = 1000.0
    env_id: str | None = None
    target_returns: list[float] | None = None

    def __post_init__(self, **kwargs):
        super().__post_init__(**kwargs)
        for field in ("state_dim", "act_dim", "context_steps", "hidden_size", "n_layer", "max_ep_len"):
            if getattr(self, field) <= 0:
                raise ValueError(
                    f"BehaviorCloningConfig.{field}={getattr(self, field)!r}: must be a positive integer"
                )
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"BehaviorCloningConfig.activation={self.activation!r}: choose one of {ACTIVATIONS}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"BehaviorCloningConfig.dropout={self.dropout!r}: must be in [0, 1)")
        for field in ("state_mean", "state_std"):
            v = getattr(self, field)
            if v is not None and len(v) != self.state_dim:
                raise ValueError(
                    f"BehaviorCloningConfig.{field}: {len(v)} entries, state_dim is {self.state_dim}"
                )


__all__ = ["BehaviorCloningConfig"]
