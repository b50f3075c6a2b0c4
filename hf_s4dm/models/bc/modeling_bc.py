"""BehaviorCloningModel: an MLP policy with the forward arguments and output fields of the sequence models."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from transformers import PreTrainedModel
from transformers import initialization as init
from transformers.utils import ModelOutput

from ..remote_code import RemoteCodeMixin
from .configuration_bc import BehaviorCloningConfig

_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh, "silu": nn.SiLU}


@dataclass
class BehaviorCloningOutput(ModelOutput):
    """action_preds (B, L, act_dim); state_preds / return_preds are None (BC predicts actions only);
    last_hidden_state (B, L, hidden_size)."""

    state_preds: torch.FloatTensor | None = None
    action_preds: torch.FloatTensor | None = None
    return_preds: torch.FloatTensor | None = None
    hidden_states: tuple[torch.FloatTensor, ...] | None = None
    last_hidden_state: torch.FloatTensor | None = None


@dataclass
class BehaviorCloningCache:
    """The last `context_steps` states of each episode in the batch, for `step`."""

    states: torch.Tensor  # (B, K, state_dim)
    steps: int = 0


class BehaviorCloningModel(RemoteCodeMixin, PreTrainedModel):
    """a_t = MLP(s_{t-K+1}, ..., s_t); returns-to-go, rewards, actions and timesteps are accepted and ignored."""

    config: BehaviorCloningConfig
    config_class = BehaviorCloningConfig
    base_model_prefix = "behavior_cloning"
    main_input_name = "states"
    accepts_loss_kwargs = False  # the loss is the Trainer's (training.action_loss); see S4DecisionModel

    def __init__(self, config: BehaviorCloningConfig):
        super().__init__(config)
        layers: list[nn.Module] = []
        width = config.state_dim * config.context_steps
        for _ in range(config.n_layer):
            layers += [
                nn.Linear(width, config.hidden_size),
                _ACTIVATIONS[config.activation](),
                nn.Dropout(config.dropout),
            ]
            width = config.hidden_size
        self.mlp = nn.Sequential(*layers)
        self.predict_action = nn.Sequential(
            *([nn.Linear(width, config.act_dim)] + ([nn.Tanh()] if config.action_tanh else []))
        )
        self.post_init()

    def _init_weights(self, module: nn.Module) -> None:
        # PyTorch's own nn.Linear init (Kaiming-uniform): a plain MLP trains far slower from GPT-2's N(0, 0.02).
        if isinstance(module, nn.Linear):
            init.kaiming_uniform_(module.weight, a=math.sqrt(5))
            if module.bias is not None:
                bound = 1 / math.sqrt(module.weight.shape[1])
                init.uniform_(module.bias, -bound, bound)

    def forward(
        self,
        states: torch.FloatTensor | None = None,
        actions: torch.FloatTensor | None = None,
        rewards: torch.FloatTensor | None = None,
        returns_to_go: torch.FloatTensor | None = None,
        timesteps: torch.LongTensor | None = None,
        attention_mask: torch.FloatTensor | None = None,
        output_hidden_states: bool | None = None,
        return_dict: bool | None = None,
        **kwargs,
    ) -> tuple | BehaviorCloningOutput:
        r"""states (B, L, state_dim), attention_mask (B, L) with 1 for real steps; the other arguments match the
        sequence models' and are ignored. Returns [`BehaviorCloningOutput`] with action_preds (B, L, act_dim)."""
        cfg = self.config
        return_dict = return_dict if return_dict is not None else cfg.return_dict
        if states is None or states.dim() != 3 or states.shape[-1] != cfg.state_dim:
            got = None if states is None else tuple(states.shape)
            raise ValueError(
                f"BehaviorCloningModel: states must be (B, L, state_dim={cfg.state_dim}), got {got}"
            )
        B, L = states.shape[:2]
        if B == 0 or L == 0:
            raise ValueError(
                f"BehaviorCloningModel.forward: empty input (batch B={B}, length L={L}); pass at least one "
                "sequence of at least one step"
            )
        if states.dtype != self.dtype:
            raise ValueError(
                f"BehaviorCloningModel.forward: states is {states.dtype} but the model's weights are "
                f"{self.dtype}; pass inputs of the model's dtype (states.to(model.dtype))"
            )
        if attention_mask is not None:
            if tuple(attention_mask.shape) != (B, L):
                raise ValueError(
                    f"attention_mask must be {(B, L)} to match states, got {tuple(attention_mask.shape)}"
                )
            states = states * attention_mask.unsqueeze(-1).to(states.dtype)  # padded steps contribute zeros
        K = cfg.context_steps
        # the last K states at every step, zeros before the start: (B, L, K * state_dim)
        window = (
            F.pad(states, (0, 0, K - 1, 0)).unfold(1, K, 1).transpose(2, 3).reshape(B, L, K * cfg.state_dim)
        )
        hidden = self.mlp(window)  # (B, L, hidden)
        action_preds = self.predict_action(hidden)  # (B, L, act_dim)
        if not return_dict:
            # DecisionTransformerModel's and S4DecisionModel's order, so outputs[1] is action_preds for all
            # three; BC predicts neither states nor returns, hence the None placeholders.
            return (None, action_preds, None) + (((hidden,),) if output_hidden_states else ()) + (hidden,)
        return BehaviorCloningOutput(
            action_preds=action_preds,
            hidden_states=(hidden,) if output_hidden_states else None,
            last_hidden_state=hidden,
        )

    @torch.no_grad()
    def step(
        self,
        states: torch.FloatTensor,
        returns_to_go: torch.FloatTensor | None = None,
        timesteps: torch.LongTensor | None = None,
        prev_actions: torch.FloatTensor | None = None,
        cache: BehaviorCloningCache | None = None,
    ) -> tuple[torch.FloatTensor, BehaviorCloningCache]:
        """Same signature as `S4DecisionModel.step`: states (B, state_dim) -> (action_preds (B, act_dim), cache)."""
        cfg = self.config
        if states.dim() != 2 or states.shape[-1] != cfg.state_dim:
            raise ValueError(
                f"step: states must be (B, state_dim={cfg.state_dim}), got {tuple(states.shape)}"
            )
        if states.shape[0] == 0:
            raise ValueError("step: empty batch (B=0); pass the states of at least one rollout")
        if states.dtype != self.dtype:
            raise ValueError(
                f"BehaviorCloningModel.step: states is {states.dtype} but the model's weights are {self.dtype}; "
                "pass inputs of the model's dtype (states.to(model.dtype))"
            )
        if cache is not None and cache.states.shape[0] != states.shape[0]:
            raise ValueError(
                f"step: the cache holds {cache.states.shape[0]} rollouts but this call has B={states.shape[0]}; "
                "the batch of a rollout is fixed: start a new rollout with cache=None"
            )
        if cache is None:
            window = torch.zeros(
                states.shape[0], cfg.context_steps, cfg.state_dim, dtype=states.dtype, device=states.device
            )
            cache = BehaviorCloningCache(states=window)
        cache.states = torch.cat([cache.states[:, 1:], states[:, None]], dim=1)  # (B, K, state_dim)
        cache.steps += 1
        hidden = self.mlp(cache.states.reshape(states.shape[0], -1))
        return self.predict_action(hidden), cache


__all__ = ["BehaviorCloningModel", "BehaviorCloningOutput", "BehaviorCloningCache"]
