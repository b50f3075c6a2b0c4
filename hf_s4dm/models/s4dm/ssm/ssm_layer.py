"""S4Layer: an SSM kernel applied as a causal FFT convolution, plus the D skip term, and its recurrence."""

from __future__ import annotations

import torch
from torch import nn

from .ssm_init import check_d_state
from .ssm_kernel_diag import S4DKernel
from .ssm_kernel_dplr import S4DPLRKernel
from .ssm_step_cache import StepCache
from .ssm_step_closed_form import build_closed_form, run_closed_form
from .ssm_step_real import RealRun, real_run

MODES = ("dplr", "diag")
INITS = {"dplr": ("legs",), "diag": ("lin", "inv", "legs")}


class S4Layer(nn.Module):
    """y = K * u + D u per channel, K from an S4 kernel (`mode="dplr"`: S4, `"diag"`: S4D).

    Causal: output t sees inputs up to t only (state-spaces/s4's bidirectional variant, whose second kernel runs
    backwards in time, has no place in a decision model and is not here). `l_max` bounds the sequence length
    for dplr (its C̃ is tied to it); diag has no bound.
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 64,
        mode: str = "diag",
        init: str = "legs",
        dt_min: float = 1e-3,
        dt_max: float = 1e-1,
        l_max: int = 1024,
        lr: float = 1e-3,
    ):
        super().__init__()
        if d_model < 1:
            raise ValueError(f"S4Layer: d_model must be >= 1, got {d_model}")
        check_d_state(d_state)
        if mode not in MODES:
            raise ValueError(f"S4Layer: unknown mode {mode!r}, choose one of {MODES}")
        if init not in INITS[mode]:
            raise ValueError(f"S4Layer: mode {mode!r} supports init in {INITS[mode]}, got {init!r}")
        if not 0 < dt_min < dt_max:
            raise ValueError(f"S4Layer: need 0 < dt_min < dt_max, got dt_min={dt_min}, dt_max={dt_max}")
        self.d_model, self.d_state, self.mode = d_model, d_state, mode
        common = {
            "d_model": d_model,
            "d_state": d_state,
            "init": init,
            "dt_min": dt_min,
            "dt_max": dt_max,
            "lr": lr,
        }
        self.kernel = S4DPLRKernel(l_max=l_max, **common) if mode == "dplr" else S4DKernel(**common)
        self.D = nn.Parameter(torch.randn(d_model))  # (H,)
        self._runs = StepCache(recurse=True)  # run length -> ClosedForm, rebuilt after any parameter change

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """u (B, L, H) -> y (B, L, H), same dtype as u (the convolution runs in float32)."""
        if u.dim() != 3 or u.shape[-1] != self.d_model:
            raise ValueError(
                f"S4Layer: input must be (batch, length, d_model={self.d_model}), got {tuple(u.shape)}"
            )
        L = u.shape[1]
        k = self.kernel(L)  # (H, L)
        x = u.transpose(1, 2).float()  # (B, H, L)
        # n = 2L: zero padding turns the circular FFT convolution into a linear (causal) one.
        k_f = torch.fft.rfft(k, n=2 * L)  # (H, L+1)
        x_f = torch.fft.rfft(x, n=2 * L)  # (B, H, L+1)
        y = torch.fft.irfft(x_f * k_f, n=2 * L)[..., :L]  # (B, H, L)
        y = y + x * self.D[:, None]  # (B, H, L)
        return y.transpose(1, 2).to(u.dtype)  # (B, L, H)

    # ------------------------------------------------------------------ recurrence
    def setup_step(self, force: bool = False) -> None:
        """Discretise the kernel for `step`; `default_state` forces it at the start of every rollout.

        Without `force` it is a no-op while the parameter signature is unchanged (the mid-rollout fast path).
        """
        self.kernel.setup_step(force)
        if force or not self._runs.fresh(self):
            self._runs.store(self)  # closed forms per run length, built on first use

    def default_state(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        """Zero recurrent state (H, B, N/2), complex128: channel-major, one mode of each conjugate pair.

        A rollout starts here, so this also rebuilds the step matrices from the parameters as they are now
        (see ssm_step_cache: the rule that keeps them from outliving a weight change).
        """
        self.setup_step(force=True)
        return self.kernel.default_state(batch_size, device)

    @torch.no_grad()
    def step(self, u: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One token u (B, H), or a run of consecutive tokens (B, c, H) -> (y of the same shape, new state);
        equals `forward` position by position. Inference only."""
        single = u.dim() == 2
        if single:
            u = u[:, None]  # (B, 1, H)
        if u.dim() != 3 or u.shape[-1] != self.d_model:
            raise ValueError(
                f"S4Layer.step: input must be (batch, d_model={self.d_model}) or (batch, tokens, d_model), "
                f"got {tuple(u.shape)}"
            )
        expected = (self.d_model, u.shape[0], self.d_state // 2)  # (H, B, N/2)
        if state.shape != expected or state.dtype != torch.complex128 or not state.is_contiguous():
            raise ValueError(
                f"S4Layer.step: state must be a contiguous {expected} complex128 tensor "
                f"(from default_state), got {tuple(state.shape)} {state.dtype}"
            )
        y, state = self._step(u, state)  # (B, c, H)
        y = y.to(u.dtype)  # (B, c, H)
        return (y[:, 0] if single else y), state

    def _step(
        self, u: torch.Tensor, state: torch.Tensor, last_only: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The unchecked hot path of `step`: u (B, c, H), state (H, B, N/2) complex128 -> (y (B, c, H) in u's
        dtype, or (B, 1, H) for the last token only with `last_only`; the state after the run)."""
        if not self._runs.fresh(self):  # never set up, or changed mid-rollout through a visible in-place write
            self.setup_step()
        runs = self._runs.tensors
        key = (u.shape[1], last_only)
        cf = runs.get(key)
        if cf is None:
            cf = runs[key] = build_closed_form(self.kernel.transition(self.D), *key)
        return run_closed_form(cf, u, state)

    @torch.no_grad()
    def real_run(self, c: int, last_only: bool = False, dtype: torch.dtype = torch.float32) -> RealRun:
        """The closed form of a run of `c` tokens (only the last one's output with `last_only`) in the real
        layout of the compiled step (ssm_step_real), rounded to `dtype`, checked against the parameters as they are
        now (rebuilt if they changed): call it at a rollout's start."""
        self.kernel.setup_step(force=True)
        return real_run(build_closed_form(self.kernel.transition(self.D), c, last_only), dtype)
