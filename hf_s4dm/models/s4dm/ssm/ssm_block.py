"""S4Block: the residual block of S4DM, layer norm, S4 layer, activation, dropout, GLU projection."""

from __future__ import annotations

import torch
from torch import nn

from .ssm_layer import S4Layer

ACTIVATIONS = {"gelu": nn.GELU, "relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh, "identity": nn.Identity}


class S4Block(nn.Module):
    """x + Dropout(GLU(Linear(Dropout(act(S4(LN(x))))))), with the layer norm before (prenorm) or after."""

    def __init__(
        self,
        d_model: int,
        d_state: int = 64,
        mode: str = "diag",
        init: str = "legs",
        dropout: float = 0.2,
        activation: str = "gelu",
        prenorm: bool = True,
        dt_min: float = 1e-3,
        dt_max: float = 1e-1,
        l_max: int = 1024,
        lr: float = 1e-3,
        layer_norm_epsilon: float = 1e-5,
    ):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"S4Block: unknown activation {activation!r}, choose one of {tuple(ACTIVATIONS)}"
            )
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"S4Block: dropout must be in [0, 1), got {dropout}")
        self.d_model, self.prenorm = d_model, prenorm
        self.norm = nn.LayerNorm(d_model, eps=layer_norm_epsilon)
        self.layer = S4Layer(d_model, d_state, mode, init, dt_min, dt_max, l_max, lr)
        self.activation = ACTIVATIONS[activation]()
        self.dropout = nn.Dropout(dropout)
        self.output_linear = nn.Linear(d_model, 2 * d_model)
        self.glu = nn.GLU(dim=-1)

    def _after_ssm(self, y: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        y = self.dropout(self.activation(y))  # (..., H)
        y = self.dropout(self.glu(self.output_linear(y)))  # (..., 2H) -> (..., H)
        y = y + residual  # (..., H)
        return y if self.prenorm else self.norm(y)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, L, H), mask (B, L) with 1 at real steps -> (B, L, H).

        Masked positions feed zeros into the convolution, so a left-padded prefix cannot reach real steps.
        """
        if x.dim() != 3 or x.shape[-1] != self.d_model:
            raise ValueError(
                f"S4Block: input must be (batch, length, d_model={self.d_model}), got {tuple(x.shape)}"
            )
        z = self.norm(x) if self.prenorm else x  # (B, L, H)
        if mask is not None:
            if mask.shape != x.shape[:2]:
                raise ValueError(
                    f"S4Block: mask must be (batch, length)={tuple(x.shape[:2])}, got {tuple(mask.shape)}"
                )
            z = z * mask[..., None].to(z.dtype)  # (B, L, H)
        return self._after_ssm(self.layer(z), x)  # (B, L, H)

    def setup_step(self, force: bool = False) -> None:
        """Discretise the S4 layer once for `step` (a no-op while its parameters are unchanged, unless `force`)."""
        self.layer.setup_step(force)

    def default_state(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        """Zero recurrent state of the S4 layer (H, B, N/2), complex128."""
        return self.layer.default_state(batch_size, device)

    @torch.no_grad()
    def step(self, x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One token x (B, H), or a run of consecutive tokens (B, c, H) -> (y of the same shape, new state);
        equals `forward` position by position in eval mode. The position-wise work of a run is done at once.

        Inference only (no autograd), and without dropout: call `eval()` first so that `forward` agrees. The
        obvious step, sharing `forward`'s tail: the fast one is the model's compiled `recurrent_step`.
        """
        single = x.dim() == 2
        if x.dim() not in (2, 3) or x.shape[-1] != self.d_model:
            raise ValueError(
                f"S4Block.step: input must be (batch, d_model={self.d_model}) or (batch, tokens, d_model), "
                f"got {tuple(x.shape)}"
            )
        z = self.norm(x) if self.prenorm else x  # (B, [c,] H)
        y, state = self.layer.step(z, state)  # (B, [c,] H)
        y = y[:, None] if single else y  # (B, c, H)
        out = self._after_ssm(y, x[:, None] if single else x)  # (B, c, H), the tail `forward` runs
        return (out[:, 0] if single else out), state
