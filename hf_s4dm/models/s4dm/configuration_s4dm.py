"""S4DecisionConfig: every hyper-parameter of S4DM, and what a checkpoint needs to act without its dataset."""

from __future__ import annotations

from huggingface_hub.dataclasses import strict
from transformers import PreTrainedConfig

from .ssm import ACTIVATIONS as BLOCK_ACTIVATIONS
from .ssm import INITS, MODES

TOKEN_LAYOUTS = ("interleaved", "fused")
ACTIVATIONS = tuple(BLOCK_ACTIVATIONS)  # the S4 block's


@strict
class S4DecisionConfig(PreTrainedConfig):
    r"""
    Configuration of [`S4DecisionModel`]: the Decision Transformer with its GPT-2 stack replaced by S4 blocks.

    state_dim / act_dim (`int`): environment state and action sizes.
    hidden_size (`int`, defaults to 128): width H of the token embeddings and of every S4 block.
    n_layer (`int`, defaults to 3): number of S4 blocks.
    d_state (`int`, defaults to 64): SSM state size N (even: modes come in complex-conjugate pairs).
    mode (`str`, defaults to `"dplr"`): `"dplr"` = S4 (HiPPO-LegS, normal plus low rank, Cauchy kernel);
        `"diag"` = S4D.
    init (`str`, defaults to `"legs"`): A initialisation; `"legs"` for dplr, one of `lin`, `inv`, `legs` for diag.
    dropout (`float`, defaults to 0.2): dropout after the kernel activation and on the embeddings (seed 000).
    activation (`str`, defaults to `"gelu"`): activation after the S4 kernel.
    max_ep_len (`int`, defaults to 4096): size of the learned timestep embedding.
    max_length (`int`, defaults to 1024): longest context in environment steps that `forward` accepts; the
        dplr kernel is generated for `tokens_per_step * max_length` tokens (seed 000 uses 1024).
    action_tanh (`bool`, defaults to True): tanh on the action head (bounded action spaces).
    token_layout (`str`, defaults to `"interleaved"`): `"interleaved"` = (R̂_t, s_t, a_t) tokens as in DT and
        seed 000; `"fused"` = one token per step, R̂_t + s_t + a_{t-1}, as in Decision S4.
    dt_min / dt_max (`float`): range of the log-uniform initial step size Δ.
    prenorm (`bool`, defaults to True): layer norm before (True) or after (False) each block.
    embed_layer_norm (`bool`, defaults to True): layer norm on the token embeddings, as DT's GPT-2 (`embed_ln`).
        It scales every token to the same size, so a one-step cue is worth one step of a slow channel's sum;
        without it (and with `prenorm=False`) the first block's SSM sees the raw embeddings.
    bidirectional (`bool`, defaults to False): must stay False, a decision model may not see the future.
    ssm_lr (`float`, defaults to 1e-3): learning-rate cap of the SSM parameters' optimizer group.
    layer_norm_epsilon, initializer_range: as in GPT-2.
    state_mean / state_std (`list[float]`, *optional*): state normalisation written by the collator.
    return_scale (`float`, defaults to 1000.0): returns-to-go are divided by it.
    env_id (`str`, *optional*), target_returns (`list[float]`, *optional*): what the evaluator needs.
    """

    model_type = "s4_decision"
    attribute_map = {"num_hidden_layers": "n_layer"}

    state_dim: int = 17
    act_dim: int = 6
    hidden_size: int = 128
    n_layer: int = 3
    d_state: int = 64
    mode: str = "dplr"
    init: str = "legs"
    dropout: float | int = 0.2
    activation: str = "gelu"
    max_ep_len: int = 4096
    max_length: int = 1024
    action_tanh: bool = True
    token_layout: str = "interleaved"
    dt_min: float = 1e-3
    dt_max: float = 1e-1
    prenorm: bool = True
    embed_layer_norm: bool = True
    bidirectional: bool = False
    ssm_lr: float = 1e-3
    layer_norm_epsilon: float = 1e-5
    initializer_range: float = 0.02
    state_mean: list[float] | None = None
    state_std: list[float] | None = None
    return_scale: float | int = 1000.0
    env_id: str | None = None
    target_returns: list[float] | None = None

    def __post_init__(self, **kwargs):
        super().__post_init__(**kwargs)
        self._check()

    def _check(self) -> None:
        def bad(field: str, why: str) -> ValueError:
            return ValueError(f"S4DecisionConfig.{field}={getattr(self, field)!r}: {why}")

        for field in (
            "state_dim",
            "act_dim",
            "hidden_size",
            "n_layer",
            "d_state",
            "max_ep_len",
            "max_length",
        ):
            if getattr(self, field) <= 0:
                raise bad(field, "must be a positive integer")
        if self.mode not in MODES:
            raise bad("mode", f"unknown mode, choose one of {MODES}")
        if self.init not in INITS[self.mode]:
            raise bad("init", f"mode {self.mode!r} supports init in {INITS[self.mode]}")
        if self.d_state % 2:
            raise bad("d_state", "must be even: the SSM modes come in complex-conjugate pairs")
        if self.token_layout not in TOKEN_LAYOUTS:
            raise bad("token_layout", f"unknown layout, choose one of {TOKEN_LAYOUTS}")
        if self.activation not in ACTIVATIONS:
            raise bad("activation", f"choose one of {ACTIVATIONS}")
        if not 0.0 <= self.dropout < 1.0:
            raise bad("dropout", "must be in [0, 1)")
        if not 0.0 < self.dt_min < self.dt_max:
            raise bad("dt_min", f"need 0 < dt_min < dt_max (dt_max={self.dt_max})")
        for field in ("prenorm", "embed_layer_norm", "action_tanh"):
            if not isinstance(getattr(self, field), bool):
                raise bad(field, "must be True or False")
        if self.bidirectional:
            raise bad(
                "bidirectional", "S4DecisionModel needs a causal kernel; a bidirectional one leaks the future"
            )
        if self.ssm_lr <= 0:
            raise bad("ssm_lr", "must be positive")
        if self.return_scale <= 0:
            raise bad("return_scale", "must be positive")
        for field in ("state_mean", "state_std"):
            v = getattr(self, field)
            if v is not None and len(v) != self.state_dim:
                raise bad(field, f"has {len(v)} entries, state_dim is {self.state_dim}")
        if self.state_std is not None and min(self.state_std) <= 0:
            raise bad("state_std", "every entry must be positive")

    @property
    def tokens_per_step(self) -> int:
        return 3 if self.token_layout == "interleaved" else 1

    @classmethod
    def seed_preset(cls, **kwargs) -> S4DecisionConfig:
        """Seed 000's best grid point (Walker2d medium-replay): d_state 256, 16 layers, lr 6.1e-4."""
        return cls(**{"d_state": 256, "n_layer": 16, "mode": "dplr", "init": "legs", **kwargs})


__all__ = ["S4DecisionConfig"]
