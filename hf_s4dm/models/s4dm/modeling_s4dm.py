"""S4DecisionModel: the Decision Transformer with its GPT-2 stack replaced by S4 blocks (seed 000, sec. 4.3).

Inputs, outputs and token layout follow `transformers.DecisionTransformerModel`, so one collator and one loss
serve both. `forward` runs the S4 blocks as causal FFT convolutions; `step` runs the same blocks as recurrences,
one environment step per call with constant work, and reproduces `forward` over the whole prefix.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
from transformers import PreTrainedModel
from transformers import initialization as init
from transformers.utils import ModelOutput

from ..remote_code import RemoteCodeMixin
from .configuration_s4dm import S4DecisionConfig
from .ssm import RealRun, S4Block, compiled, run, zero_state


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
    """What `S4DecisionModel.step` carries from one call to the next, for one rollout: every block's SSM state
    (layer_states: n_layer tensors (2, H/bl, B, N/2, bl) in the model's dtype, the re and im planes of the modes,
    see ssm/ssm_step_real.py; one tensor a block, so that the compiled step writes each where its block ends), the previous call's timesteps and time embedding (the action token of step t-1
    carries step t-1's time), the weights the rollout acts with (read once, at its start) and the function that
    runs the step (compiled for this batch size, device and dtype, or eager)."""

    layer_states: tuple[torch.Tensor, ...]
    prev_timesteps: torch.LongTensor | None = None
    steps: int = 0
    prev_time: torch.Tensor | None = None
    weights: _StepWeights | None = None
    keep: tuple[torch.Tensor, torch.Tensor] | None = (
        None  # () 0 and 1: the first step's `keep`, the later ones'
    )
    run: Callable | None = None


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
        super().__init__(config)  # the config refuses bidirectional=True: S4Layer is causal only
        H = config.hidden_size
        self.hidden_size = H
        self.embed_timestep = nn.Embedding(config.max_ep_len, H)
        self.embed_return = nn.Linear(1, H)
        self.embed_state = nn.Linear(config.state_dim, H)
        self.embed_action = nn.Linear(config.act_dim, H)
        # DT's embedding layer norm; config.embed_layer_norm=False leaves the embeddings' sizes to the SSM
        self.embed_ln = (
            nn.LayerNorm(H, eps=config.layer_norm_epsilon) if config.embed_layer_norm else nn.Identity()
        )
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
        """The weights' precision, the inputs' dtype against it, and timesteps in [0, max_ep_len). Cheap: `step`
        runs it every environment step (module attributes, not `self.dtype` or the config's lookups)."""
        dtype = self.embed_state.weight.dtype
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
        bound = self.embed_timestep.num_embeddings  # config.max_ep_len
        if 0 < timesteps.numel() <= 1024 and timesteps.device.type == "cpu":  # a step's batch: ~1 µs, not ~8
            values = timesteps.reshape(-1).tolist()
            lo, hi = min(values), max(values)
        else:
            lo, hi = torch.stack(torch.aminmax(timesteps)).tolist()  # one pass, one device sync
        if lo < 0 or hi >= bound:
            raise ValueError(
                f"S4DecisionModel.{where}: timesteps must lie in [0, max_ep_len={bound}), got values in [{lo}, "
                f"{hi}]; the timestep embedding has max_ep_len rows. Clip them (as the evaluator does at "
                "max_ep_len - 1) or train with a larger max_ep_len"
            )

    # ------------------------------------------------------------------ recurrent inference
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
        if (
            torch.is_grad_enabled()
        ):  # no graph; under inference_mode (the evaluator) the no_grad switch is skipped
            with torch.no_grad():
                return self._step(states, returns_to_go, timesteps, prev_actions, cache)
        return self._step(states, returns_to_go, timesteps, prev_actions, cache)

    def _step(
        self,
        states: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: torch.Tensor,
        prev_actions: torch.Tensor | None,
        cache: S4DecisionCache | None,
    ) -> tuple[torch.Tensor, S4DecisionCache]:
        state_dim, act_dim = self.embed_state.in_features, self.embed_action.in_features  # the config's
        if states.dim() != 2 or states.shape[-1] != state_dim:
            raise ValueError(f"step: states must be (B, state_dim={state_dim}), got {tuple(states.shape)}")
        B = states.shape[0]
        if tuple(returns_to_go.shape) != (B, 1) or tuple(timesteps.shape) != (B,):
            raise ValueError(
                f"step: returns_to_go must be (B, 1) and timesteps (B,), got {tuple(returns_to_go.shape)} and "
                f"{tuple(timesteps.shape)} for B={B}"
            )
        if B == 0:
            raise ValueError("step: empty batch (B=0); pass the states of at least one rollout")
        self._check_dtypes_and_timesteps(
            "step",
            {"states": states, "returns_to_go": returns_to_go, "prev_actions": prev_actions},
            timesteps,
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
            cache = self._new_cache(B, states.device)  # a new rollout: the step matrices are rebuilt
        elif prev_actions is None:
            raise ValueError(
                "step: prev_actions (the action taken at the previous step) is required after step 0"
            )
        elif tuple(prev_actions.shape) != (B, act_dim):
            raise ValueError(
                f"step: prev_actions must be (B, act_dim={act_dim}), got {tuple(prev_actions.shape)}"
            )

        first = cache.prev_timesteps is None
        if first:  # no a_{-1} yet: a zero placeholder, which `keep` = 0 takes out of the sums and the SSMs
            prev_actions = states.new_zeros(B, act_dim)
        w = cache.weights
        # contiguous inputs: a compiled graph is specialised on strides too (a view of a batch would recompile it)
        args = (prev_actions.contiguous(), returns_to_go.contiguous(), states.contiguous(),
                timesteps.contiguous(), cache.prev_time, cache.keep[0 if first else 1], *cache.layer_states, w)  # fmt: skip
        if cache.run is None:  # compiled once per input signature (batch size, device, dtype), or eager
            cache.run = _STEP.specialise(states.device, args)
        action, cache.prev_time, *layer_states = cache.run(*args)
        cache.layer_states = tuple(layer_states)
        cache.prev_timesteps = timesteps
        cache.steps += 1
        return action, cache

    def _new_cache(self, batch_size: int, device: torch.device) -> S4DecisionCache:
        """A rollout's start: zero states, and the weights as they are now, every step matrix checked against
        them by value and rebuilt where they changed (fused AdamW and `param.data` writes leave `_version`
        alone; see ssm/ssm_step_cache.py)."""
        weights = _StepWeights.build(self)
        H, N = self.hidden_size, self.config.d_state
        zero = weights.head_w.new_zeros(())
        return S4DecisionCache(
            layer_states=tuple(zero_state(batch_size, H, N, device, zero.dtype) for _ in self.blocks),
            prev_time=zero.new_zeros(batch_size, H),
            weights=weights,
            keep=(zero, zero + 1),
        )


# ---------------------------------------------------------------------- the recurrent step as one graph
# The modes whose step takes its tokens one at a time, through the closed form of a 1-token run, instead of one
# closed form for the whole run. For dplr, Ā = diag + rank 1, so a run of c tokens carries rank c: its closed
# form holds 4c + 1 planes per layer (13 for 3 tokens) where a 1-token run's holds 5, but it reads the state once
# for its sums and writes it once, where c 1-token runs make 2c passes. So the closed form wins where a step finds
# the caches cold and loses where it finds them warm. Since each block's state is its own graph output (session
# 28) it was measured both ways on two machines (BENCHMARKS.md, `benchmarks/step_ab.py`, `eval_overhead.py`):
# after a DT call the closed form took 0.52-0.99x the time on one and 0.91-1.12x on the other, but back to back
# 0.89-0.95x and 1.23-1.24x, and in a Hopper evaluation (a simulator between steps keeps the caches warm) it was
# no faster on the first and up to 1.3x slower on the second. Token by token stays. Diag has no low-rank part:
# its closed form holds 2c + 1 planes and makes fewer passes over the state than c runs, and is the faster at
# batch >= 2. `benchmarks/step_latency.py --dplr-form closed` sets ().
TOKEN_BY_TOKEN_MODES = ("dplr",)


class _StepSpec(NamedTuple):
    """The architecture's constants that the step's graph is specialised on."""

    layout: str
    prenorm: bool
    activation: str
    action_tanh: bool
    eps: float


class _StepWeights(NamedTuple):
    """The weights one rollout acts with, taken at its start (`S4DecisionModel._new_cache`) and laid out as the
    graph reads them: the blocks' weights stacked along a leading n_layer dimension, so that the graph has few
    input tensors (Dynamo checks each one on every call). Model dtype unless noted."""

    embed_w: torch.Tensor  # (3H, act_dim + 1 + state_dim) the a, R and s embeddings as one block-diagonal map
    embed_b: torch.Tensor  # (3H,)
    time: torch.Tensor  # (max_ep_len, H) the timestep embedding (the parameter itself)
    embed_ln: torch.Tensor | None  # (2, H) embed_ln's weight and bias, None without it
    ssm: tuple[RealRun, ...]  # each S4 layer over this step's tokens (dplr: over one token) in closed form
    norm: torch.Tensor  # (n_layer, 2, H) each block's layer norm weight and bias
    out_w: torch.Tensor  # (n_layer, 2H, H) each block's output_linear, before the GLU
    out_b: torch.Tensor  # (n_layer, 2H)
    final_ln: torch.Tensor | None  # (2, H) final_ln's weight and bias, None without it
    head_w: torch.Tensor  # (act_dim, H) predict_action
    head_b: torch.Tensor  # (act_dim,)
    spec: _StepSpec

    @classmethod
    @torch.no_grad()
    def build(cls, model: S4DecisionModel) -> _StepWeights:
        cfg = model.config
        parts = (model.embed_action, model.embed_return, model.embed_state)
        blocks = model.blocks

        def ln(m: nn.Module) -> torch.Tensor | None:
            return torch.stack([m.weight, m.bias]) if isinstance(m, nn.LayerNorm) else None

        last = len(blocks) - 1
        c = 1 if cfg.mode in TOKEN_BY_TOKEN_MODES else cfg.tokens_per_step  # see TOKEN_BY_TOKEN_MODES
        dtype = model.embed_state.weight.dtype
        ssm = tuple(blk.layer.real_run(c, last_only=i == last, dtype=dtype) for i, blk in enumerate(blocks))
        head = model.predict_action[0]
        return cls(
            embed_w=torch.block_diag(*(m.weight for m in parts)),
            embed_b=torch.cat([m.bias for m in parts]),
            time=model.embed_timestep.weight.detach(),
            embed_ln=ln(model.embed_ln),
            ssm=ssm,
            norm=torch.stack([torch.stack([blk.norm.weight, blk.norm.bias]) for blk in blocks]),
            out_w=torch.stack([blk.output_linear.weight for blk in blocks]),
            out_b=torch.stack([blk.output_linear.bias for blk in blocks]),
            final_ln=ln(model.final_ln),
            head_w=head.weight.detach().clone(),
            head_b=head.bias.detach().clone(),
            spec=_StepSpec(
                cfg.token_layout, cfg.prenorm, cfg.activation, cfg.action_tanh, cfg.layer_norm_epsilon
            ),
        )


_ACTIVATIONS = {"gelu": F.gelu, "relu": F.relu, "silu": F.silu, "tanh": torch.tanh, "identity": lambda y: y}


def _layer_norm(x: torch.Tensor, ln: torch.Tensor | None, eps: float) -> torch.Tensor:
    """Layer norm over the last dimension with ln = (weight, bias) (2, H); identity for ln = None."""
    return x if ln is None else F.layer_norm(x, ln.shape[-1:], ln[0], ln[1], eps)


def recurrent_step(
    prev_actions: torch.Tensor,
    returns_to_go: torch.Tensor,
    states: torch.Tensor,
    timesteps: torch.LongTensor,
    prev_time: torch.Tensor,
    keep: torch.Tensor,
    *layer_states_and_weights: torch.Tensor | _StepWeights,
) -> tuple[torch.Tensor, ...]:
    """One environment step of S4DM as one graph: the embeddings, every block (its SSM over the step's tokens in
    the closed form of ssm/ssm_step_real.py) and the action head, in eval mode (no dropout). `forward` is its reference.

    prev_actions (B, act_dim) a_{t-1}, returns_to_go (B, 1), states (B, state_dim), timesteps (B,),
    prev_time (B, H) the previous step's time embedding; keep () is 0 at a rollout's first step (there is no
    a_{-1}) and 1 after; then each block's state (2, H/bl, B, N/2, bl), then w the rollout's weights. Returns
    (action_preds (B, act_dim), this step's time embedding (B, H), each block's new state). The states come and
    go one tensor a block: stacked, the kernel that writes the stack takes every block's last token update with
    it, and each block's state after its next-to-last token makes a round trip through memory (BENCHMARKS.md).
    """
    *layer_states, w = layer_states_and_weights
    B, spec = states.shape[0], w.spec
    inputs = torch.cat([prev_actions, returns_to_go, states], dim=-1)  # (B, act_dim + 1 + state_dim)
    E = F.linear(inputs, w.embed_w, w.embed_b).view(B, 3, -1)  # (B, {a_{t-1}, R_t, s_t}, H)
    time = F.embedding(timesteps, w.time)  # (B, H)
    if spec.layout == "interleaved":
        # (a_{t-1}, R_t, s_t): a_{t-1} closes step t-1 and carries t-1's time
        x = E + torch.stack([prev_time, time, time], dim=1)  # (B, 3, H)
        # At a rollout's first step the a_{-1} token feeds zeros into every SSM: from the zero state a zero
        # input changes neither the state nor the later tokens' outputs, so this is the run (R_0, s_0).
        token_keep = torch.stack([keep, torch.ones_like(keep), torch.ones_like(keep)])[:, None]  # (3, 1)
    else:  # fused: R_t + s_t + a_{t-1} with one time embedding; no a_{-1} (not even its bias) at step 0
        x = (E[:, 0] * keep + E[:, 1] + E[:, 2] + time)[:, None]  # (B, 1, H)
        token_keep = None
    x = _layer_norm(x, w.embed_ln, spec.eps)  # (B, c, H)

    last = len(w.ssm) - 1
    new_states = []
    for i in range(last + 1):
        z = _layer_norm(x, w.norm[i], spec.eps) if spec.prenorm else x  # (B, c, H)
        if token_keep is not None:
            z = z * token_keep
        # (B, c_out, H): the last block reads out only its last token, s_t (interleaved) or the fused one
        y, state = _ssm_tokens(w.ssm[i], z, layer_states[i], last_only=i == last)
        new_states.append(state)
        y = _ACTIVATIONS[spec.activation](y)  # (B, c_out, H)
        y = F.glu(F.linear(y, w.out_w[i], w.out_b[i]), dim=-1)  # (B, c_out, 2H) -> (B, c_out, H)
        x = y + (x[:, -1:] if i == last else x)  # residual
        if not spec.prenorm:
            x = _layer_norm(x, w.norm[i], spec.eps)
    x = _layer_norm(x[:, -1], w.final_ln, spec.eps)  # (B, H)
    action = F.linear(x, w.head_w, w.head_b)  # (B, act_dim)
    return (torch.tanh(action) if spec.action_tanh else action), time, *new_states


def _ssm_tokens(
    r: RealRun, z: torch.Tensor, state: torch.Tensor, last_only: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """One layer's SSM over the step's tokens z (B, c, H): in one closed form when `r` is built for c tokens,
    else token by token through the 1-token form. Returns (y (B, c_out, H), the new state); c_out = 1 with
    `last_only` (the last block, whose earlier readouts feed nothing: the compiler drops them)."""
    if r.T.shape[1] == z.shape[1]:
        return run(r, z, state)
    ys = []
    for k in range(z.shape[1]):
        y, state = run(r, z[:, k : k + 1], state)
        ys.append(y)
    return (ys[-1] if last_only else torch.cat(ys, dim=1)), state


_STEP = compiled(recurrent_step, "S4DecisionModel.step")


__all__ = ["S4DecisionModel", "S4DecisionOutput", "S4DecisionCache", "S4DecisionPreTrainedModel"]
