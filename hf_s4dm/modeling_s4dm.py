"""S4DecisionModel: the Decision Transformer with its GPT-2 stack replaced by S4 blocks (seed 000, sec. 4.3).

Inputs, outputs and token layout follow `transformers.DecisionTransformerModel`, so one collator and one loss
serve both. `forward` runs the S4 blocks as causal FFT convolutions; `step` runs the same blocks as recurrences,
one environment step per call with constant work, and reproduces `forward` over the whole prefix.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from transformers import PreTrainedModel
from transformers import initialization as init
from transformers.utils import ModelOutput

from .configuration_s4dm import S4DecisionConfig
from .remote_code import RemoteCodeMixin
from .ssm import S4Block


@dataclass
class S4DecisionOutput(ModelOutput):
    """Outputs of [`S4DecisionModel`], named as in `DecisionTransformerOutput`.

    state_preds (B, L, state_dim), action_preds (B, L, act_dim), return_preds (B, L, 1),
    last_hidden_state (B, tokens_per_step * L, H), hidden_states: one (B, tokens, H) per block plus the
    embeddings, when `output_hidden_states`.
    """

    state_preds: torch.FloatTensor | None = None
    action_preds: torch.FloatTensor | None = None
    return_preds: torch.FloatTensor | None = None
    hidden_states: tuple[torch.FloatTensor, ...] | None = None
    last_hidden_state: torch.FloatTensor | None = None


@dataclass
class S4DecisionCache:
    """Recurrent state carried between `S4DecisionModel.step` calls: one SSM state per block, and the
    timesteps of the previous call (the action token of step t-1 is fed with step t-1's time embedding)."""

    layer_states: list
    prev_timesteps: torch.LongTensor | None = None
    steps: int = 0


class S4DecisionPreTrainedModel(RemoteCodeMixin, PreTrainedModel):
    """Checkpoints hold config.json, model.safetensors and the source files (`trust_remote_code` route)."""

    config: S4DecisionConfig
    config_class = S4DecisionConfig
    base_model_prefix = "s4_decision"
    main_input_name = "states"
    supports_gradient_checkpointing = False
    # The loss is the Trainer's masked action MSE (training.action_loss), not the model's: without this, the
    # Trainer counts (and under DDP gathers) `num_items_in_batch` every step for a forward that ignores it.
    accepts_loss_kwargs = False

    def _init_weights(self, module: nn.Module) -> None:
        # GPT-2 style for the embeddings and heads (as DecisionTransformerModel); the SSM parameters are
        # initialised by their own modules (HiPPO / S4D inits) and are left alone here.
        std = self.config.initializer_range
        if isinstance(module, nn.Linear):
            init.normal_(module.weight, mean=0.0, std=std)
            if module.bias is not None:
                init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            init.normal_(module.weight, mean=0.0, std=std)
        elif isinstance(module, nn.LayerNorm):
            init.ones_(module.weight)
            init.zeros_(module.bias)


class S4DecisionModel(S4DecisionPreTrainedModel):
    """Return-conditioned S4 sequence model over (R̂_t, s_t, a_t) tokens; the action is read at the state token."""

    def __init__(self, config: S4DecisionConfig):
        super().__init__(config)
        if (
            config.bidirectional
        ):  # the config refuses it too; a checkpoint edited by hand must not slip through
            raise ValueError("S4DecisionModel needs a causal kernel: set bidirectional=False")
        H = config.hidden_size
        self.hidden_size = H
        self.embed_timestep = nn.Embedding(config.max_ep_len, H)
        self.embed_return = nn.Linear(1, H)
        self.embed_state = nn.Linear(config.state_dim, H)
        self.embed_action = nn.Linear(config.act_dim, H)
        # DT's embedding layer norm; config.embed_layer_norm=False leaves the embeddings' sizes to the SSM
        self.embed_ln = nn.LayerNorm(H, eps=config.layer_norm_epsilon) if config.embed_layer_norm else nn.Identity()
        self.embed_dropout = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList(
            S4Block(
                d_model=H,
                d_state=config.d_state,
                mode=config.mode,
                init=config.init,
                dropout=config.dropout,
                activation=config.activation,
                prenorm=config.prenorm,
                dt_min=config.dt_min,
                dt_max=config.dt_max,
                l_max=config.tokens_per_step * config.max_length,
                lr=config.ssm_lr,
                layer_norm_epsilon=config.layer_norm_epsilon,
            )
            for _ in range(config.n_layer)
        )
        # Pre-norm blocks leave the residual stream un-normalised: close it with a layer norm, like GPT-2's ln_f.
        self.final_ln = nn.LayerNorm(H, eps=config.layer_norm_epsilon) if config.prenorm else nn.Identity()
        self.predict_state = nn.Linear(H, config.state_dim)
        self.predict_action = nn.Sequential(
            *([nn.Linear(H, config.act_dim)] + ([nn.Tanh()] if config.action_tanh else []))
        )
        self.predict_return = nn.Linear(H, 1)
        self.post_init()

    # ------------------------------------------------------------------ tokens
    def _embed(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: torch.LongTensor,
        attention_mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Token embeddings (B, T, H) and the token mask (B, T), T = tokens_per_step * L."""
        B, L = states.shape[:2]
        time = self.embed_timestep(timesteps)  # (B, L, H)
        r = self.embed_return(returns_to_go) + time  # (B, L, H)
        s = self.embed_state(states) + time  # (B, L, H)
        if self.config.token_layout == "interleaved":
            a = self.embed_action(actions) + time  # (B, L, H)
            tokens = torch.stack((r, s, a), dim=2).reshape(
                B, 3 * L, self.hidden_size
            )  # (R_0, s_0, a_0, R_1, ...)
            mask = attention_mask.repeat_interleave(3, dim=1)  # (B, 3L)
        else:
            # fused: step t sees a_{t-1}; the first real step (and a step after padding) has no previous action
            prev_actions = torch.cat([torch.zeros_like(actions[:, :1]), actions[:, :-1]], dim=1)  # (B, L, A)
            prev_real = torch.cat([torch.zeros_like(attention_mask[:, :1]), attention_mask[:, :-1]], dim=1)
            a = self.embed_action(prev_actions) * prev_real.unsqueeze(-1).to(r.dtype)  # (B, L, H)
            tokens = r + s + a - time  # one time embedding per token  (B, L, H)
            mask = attention_mask
        return tokens, mask

    def _read_out(self, hidden: torch.Tensor, L: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(state_preds, action_preds, return_preds) from the last hidden layer (B, T, H)."""
        B = hidden.shape[0]
        if self.config.token_layout == "interleaved":
            h = hidden.reshape(B, L, 3, self.hidden_size)  # (B, L, {R, s, a}, H)
            h_state, h_action = h[:, :, 1], h[:, :, 2]
            # as DT: the action from the state token; next state and return from the action token
            return self.predict_state(h_action), self.predict_action(h_state), self.predict_return(h_action)
        return self.predict_state(hidden), self.predict_action(hidden), self.predict_return(hidden)

    # ------------------------------------------------------------------ forward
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
    ) -> tuple | S4DecisionOutput:
        r"""
        states (`(B, L, state_dim)`), actions (`(B, L, act_dim)`), rewards (`(B, L, 1)`, unused as in DT),
        returns_to_go (`(B, L, 1)`), timesteps (`(B, L)` long), attention_mask (`(B, L)`, 1 = real step, 0 =
        padding on either side; padded steps never change the outputs at real steps).

        Returns [`S4DecisionOutput`] (or a tuple `(state_preds, action_preds, return_preds, ...)`).
        """
        output_hidden_states = (
            output_hidden_states if output_hidden_states is not None else self.config.output_hidden_states
        )
        return_dict = return_dict if return_dict is not None else self.config.return_dict
        self._check_inputs(states, actions, returns_to_go, timesteps, attention_mask)
        B, L = states.shape[:2]
        if L > self.config.max_length:
            raise ValueError(
                f"sequence of {L} steps is longer than S4DecisionConfig.max_length={self.config.max_length}; "
                "raise max_length in the config (before training) or feed shorter segments"
            )
        if attention_mask is None:
            attention_mask = torch.ones(B, L, dtype=torch.long, device=states.device)

        x, mask = self._embed(states, actions, returns_to_go, timesteps, attention_mask)
        x = self.embed_dropout(self.embed_ln(x))  # (B, T, H)
        mask = mask.to(x.dtype)
        all_hidden = (x,) if output_hidden_states else None
        for block in self.blocks:
            x = block(x, mask=mask)  # (B, T, H)
            if output_hidden_states:
                all_hidden = all_hidden + (x,)
        x = self.final_ln(x)
        state_preds, action_preds, return_preds = self._read_out(x, L)

        if not return_dict:
            return tuple(v for v in (state_preds, action_preds, return_preds, all_hidden, x) if v is not None)
        return S4DecisionOutput(
            state_preds=state_preds,
            action_preds=action_preds,
            return_preds=return_preds,
            hidden_states=all_hidden,
            last_hidden_state=x,
        )

    def _check_inputs(self, states, actions, returns_to_go, timesteps, attention_mask) -> None:
        cfg = self.config
        if states is None or actions is None or returns_to_go is None or timesteps is None:
            raise ValueError("S4DecisionModel.forward needs states, actions, returns_to_go and timesteps")
        if states.dim() != 3 or states.shape[-1] != cfg.state_dim:
            raise ValueError(f"states must be (B, L, state_dim={cfg.state_dim}), got {tuple(states.shape)}")
        B, L = states.shape[:2]
        expected = {
            "actions": (actions, (B, L, cfg.act_dim)),
            "returns_to_go": (returns_to_go, (B, L, 1)),
            "timesteps": (timesteps, (B, L)),
        }
        if attention_mask is not None:
            expected["attention_mask"] = (attention_mask, (B, L))
        for name, (tensor, shape) in expected.items():
            if tuple(tensor.shape) != shape:
                raise ValueError(f"{name} must have shape {shape} to match states, got {tuple(tensor.shape)}")
        if B == 0 or L == 0:
            raise ValueError(
                f"S4DecisionModel.forward: empty input (batch B={B}, length L={L}); pass at least one sequence of "
                "at least one step"
            )
        self._check_dtypes_and_timesteps(
            "forward", {"states": states, "actions": actions, "returns_to_go": returns_to_go}, timesteps
        )

    def _check_dtypes_and_timesteps(self, where: str, floats: dict, timesteps: torch.Tensor) -> None:
        """The weights' precision, the inputs' dtype against it, and timesteps in [0, max_ep_len)."""
        dtype = self.dtype
        if dtype not in (torch.float32, torch.float64):
            # The S4 kernel is built in complex arithmetic that half precisions lack, and the recurrent state
            # needs its digits over long episodes; torch.autocast keeps the weights in float32 and works.
            raise ValueError(
                f"S4DecisionModel.{where}: the weights are {dtype}; S4DM runs in float32 or float64 (its S4 kernel "
                "and recurrent state need the precision). Keep the weights in float32 (model.float()) and use "
                "torch.autocast or --bf16 for mixed precision"
            )
        for name, tensor in floats.items():
            if tensor is not None and tensor.dtype != dtype:
                raise ValueError(
                    f"S4DecisionModel.{where}: {name} is {tensor.dtype} but the model's weights are {dtype}; pass "
                    f"{dtype} inputs (e.g. {name}.to(model.dtype)) or convert the model"
                )
        if timesteps.dtype.is_floating_point or timesteps.dtype.is_complex or timesteps.dtype == torch.bool:
            raise ValueError(
                f"S4DecisionModel.{where}: timesteps must be integers (torch.long), got {timesteps.dtype}"
            )
        bound = self.config.max_ep_len
        if ((timesteps < 0) | (timesteps >= bound)).any():  # one check, one device sync
            lo, hi = int(timesteps.min()), int(timesteps.max())
            raise ValueError(
                f"S4DecisionModel.{where}: timesteps must lie in [0, max_ep_len={bound}), got values in [{lo}, "
                f"{hi}]; the timestep embedding has max_ep_len rows. Clip them (as the evaluator does at "
                "max_ep_len - 1) or train with a larger max_ep_len"
            )

    # ------------------------------------------------------------------ recurrent inference
    @torch.no_grad()
    def step(
        self,
        states: torch.FloatTensor,
        returns_to_go: torch.FloatTensor,
        timesteps: torch.LongTensor,
        prev_actions: torch.FloatTensor | None = None,
        cache: S4DecisionCache | None = None,
    ) -> tuple[torch.FloatTensor, S4DecisionCache]:
        r"""One environment step of recurrent inference; constant work per call, whatever the episode length.

        states (B, state_dim), returns_to_go (B, 1), timesteps (B,) long, prev_actions (B, act_dim): the action
        taken at the previous call (None on the first call, when `cache` is None).

        Returns `(action_preds (B, act_dim), cache)`; over an episode these equal `forward(...).action_preds[:, t]`
        on the whole prefix. Call in eval mode (dropout off).
        """
        cfg = self.config
        if states.dim() != 2 or states.shape[-1] != cfg.state_dim:
            raise ValueError(
                f"step: states must be (B, state_dim={cfg.state_dim}), got {tuple(states.shape)}"
            )
        B = states.shape[0]
        if tuple(returns_to_go.shape) != (B, 1) or tuple(timesteps.shape) != (B,):
            raise ValueError(
                f"step: returns_to_go must be (B, 1) and timesteps (B,), got {tuple(returns_to_go.shape)} and "
                f"{tuple(timesteps.shape)} for B={B}"
            )
        if B == 0:
            raise ValueError("step: empty batch (B=0); pass the states of at least one rollout")
        self._check_dtypes_and_timesteps(
            "step", {"states": states, "returns_to_go": returns_to_go, "prev_actions": prev_actions}, timesteps
        )
        if cache is not None and cache.prev_timesteps is not None and cache.prev_timesteps.shape[0] != B:
            raise ValueError(
                f"step: the cache holds {cache.prev_timesteps.shape[0]} rollouts but this call has B={B}; the "
                "batch of a rollout is fixed: start a new rollout with cache=None (finished episodes can keep "
                "stepping with any input)"
            )
        if cache is None:
            if prev_actions is not None:
                raise ValueError("step: prev_actions must be None on the first call (cache=None)")
            # a new rollout: every step matrix is rebuilt from the weights as they are now (ssm_step_cache)
            self._step_embedding_cache = None
            cache = S4DecisionCache(layer_states=[blk.default_state(B, states.device) for blk in self.blocks])
        elif prev_actions is None:
            raise ValueError(
                "step: prev_actions (the action taken at the previous step) is required after step 0"
            )
        elif tuple(prev_actions.shape) != (B, cfg.act_dim):
            raise ValueError(
                f"step: prev_actions must be (B, act_dim={cfg.act_dim}), got {tuple(prev_actions.shape)}"
            )

        # a_{t-1}, R_t and s_t embedded by one matmul (block-diagonal weight), without their time embeddings
        first = cache.prev_timesteps is None
        W, bias = self._step_embedding()  # (3H, act_dim + 1 + state_dim), (3H,)
        a_prev = prev_actions if not first else states.new_zeros(B, cfg.act_dim)  # (B, act_dim)
        E = F.linear(torch.cat([a_prev, returns_to_go, states], dim=-1), W, bias).view(B, 3, -1)  # (B, 3, H)
        if cfg.token_layout == "interleaved":
            if first:
                x = E[:, 1:] + self.embed_timestep(timesteps)[:, None]  # (B, 2, H) R_0, s_0
            else:  # a_{t-1} closes the previous step, with step t-1's time embedding
                times = torch.stack([cache.prev_timesteps, timesteps, timesteps], dim=1)  # (B, 3)
                x = E + self.embed_timestep(times)  # (B, 3, H)
        else:  # fused: R_t + s_t + a_{t-1} with one time embedding; no a_{-1} (not even its bias) at step 0
            x = (E[:, 1] + E[:, 2] if first else E.sum(1)) + self.embed_timestep(timesteps)  # (B, H)
            x = x[:, None]  # (B, 1, H)

        # the step's tokens go through each block as one run: position-wise work once, the recurrence per token
        ln = self.embed_ln
        if isinstance(ln, nn.LayerNorm):
            x = F.layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)  # (B, c, H), c = 1..3
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            # the last block reads out only the last token: s_t (interleaved) or the fused step token
            x, cache.layer_states[i] = block._step(x, cache.layer_states[i], last_only=i == last)  # (B, c, H)
        x = self.final_ln(x[:, -1])  # (B, H)
        cache.prev_timesteps = timesteps
        cache.steps += 1
        return self.predict_action(x), cache

    def _step_embedding(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The action, return and state embeddings as one block-diagonal linear map, built at the start of each
        rollout (and again if the signature shows a change mid-rollout): weight (3H, act_dim + 1 + state_dim),
        bias (3H,)."""
        parts = (self.embed_action, self.embed_return, self.embed_state)
        signature = tuple((p.data_ptr(), p._version) for m in parts for p in (m.weight, m.bias))
        cached = getattr(self, "_step_embedding_cache", None)
        if cached is None or cached[0] != signature:
            W = torch.block_diag(*(m.weight.detach() for m in parts))  # (3H, act_dim + 1 + state_dim)
            bias = torch.cat([m.bias.detach() for m in parts])  # (3H,)
            cached = self._step_embedding_cache = (signature, W, bias)
        return cached[1], cached[2]


__all__ = ["S4DecisionModel", "S4DecisionOutput", "S4DecisionCache", "S4DecisionPreTrainedModel"]
