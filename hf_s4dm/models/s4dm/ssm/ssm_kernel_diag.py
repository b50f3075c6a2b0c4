"""S4D: the diagonal SSM kernel (zero-order hold) and its recurrence."""

from __future__ import annotations

import math

import torch
from torch import nn

from .ssm_init import diag_init, init_log_dt, on_default_device
from .ssm_optim import register_ssm_parameter
from .ssm_step_cache import StepCache
from .ssm_step_closed_form import Transition


class S4DKernel(nn.Module):
    """Diagonal state space (S4D) per channel: A = -exp(log_A_real) + i A_imag, B, C complex of size N/2 each.

    Zero-order hold with step Δ = exp(log_dt): dA = exp(ΔA), dB = (exp(ΔA) - 1)/A · B. The kernel is
    K_l = 2 Re Σ_n C_n dB_n dA_n^l (conjugate pairs summed as twice the real part), computed as a
    Vandermonde product in factorised form (memory O(H·N·sqrt(L)) besides K); any length L works.
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 64,
        init: str = "legs",
        dt_min: float = 1e-3,
        dt_max: float = 1e-1,
        lr: float = 1e-3,
    ):
        super().__init__()
        H, N = d_model, d_state
        self.H, self.N = H, N
        A, B = (on_default_device(t) for t in diag_init(N, init))  # (N/2,) each, complex128
        register_ssm_parameter(self, "log_dt", init_log_dt(H, dt_min, dt_max), lr)  # (H,)
        register_ssm_parameter(self, "log_A_real", torch.log(-A.real).float().repeat(H, 1), lr)  # (H, N/2)
        register_ssm_parameter(self, "A_imag", A.imag.float().repeat(H, 1), lr)  # (H, N/2)
        register_ssm_parameter(
            self, "B", torch.view_as_real(B.to(torch.complex64)).repeat(H, 1, 1), lr
        )  # (H, N/2, 2)
        # C is complex normal as in s4d.py; stored as real pairs so safetensors and every optimizer take it.
        self.C = nn.Parameter(
            torch.view_as_real(torch.randn(H, N // 2, dtype=torch.complex64))
        )  # (H, N/2, 2)
        self._step = StepCache()

    def _discrete(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Zero-order hold: (ΔA, dA = exp(ΔA), dB = (exp(ΔA) - 1)/A · B), each (H, N/2) complex128.

        Done in double precision (it is only H·N/2 numbers): exp(ΔA) - 1 cancels for small Δ, and the phase
        Im(ΔA)·l reaches thousands of radians at long lengths, beyond float32's resolution.
        """
        dt = torch.exp(self.log_dt.double())  # (H,)
        A = torch.complex(-torch.exp(self.log_A_real.double()), self.A_imag.double())  # (H, N/2), Re A < 0
        dtA = A * dt[:, None]  # (H, N/2)
        dA = torch.exp(dtA)  # (H, N/2)
        dB = (dA - 1.0) / A * torch.view_as_complex(self.B).to(A.dtype)  # (H, N/2)
        return dtA, dA, dB

    def forward(self, L: int) -> torch.Tensor:
        """The convolution kernel K (H, L), float32."""
        if L < 1:
            raise ValueError(f"S4DKernel: kernel length must be >= 1, got L={L}")
        dtA, _, dB = self._discrete()  # (H, N/2) each, complex128
        CdB = torch.view_as_complex(self.C).to(dB.dtype) * dB  # (H, N/2)
        # The Vandermonde matrix dA^l, factorised with l = J·b + j: dA^l = dA^(J b) · dA^j. Two small tables
        # (exact, from exp in double precision) and one batched matmul over the modes give the whole kernel
        # without materialising the (H, N/2, L) matrix and without a loop over N or L.
        J = math.isqrt(L - 1) + 1  # J·J >= L
        n_blocks = -(-L // J)
        j = torch.arange(J, device=dtA.device, dtype=torch.float64)  # (J,)
        block = torch.arange(n_blocks, device=dtA.device, dtype=torch.float64) * J  # (n_blocks,)
        inner = torch.exp(dtA[:, :, None] * j).to(torch.complex64)  # (H, N/2, J)
        outer = (CdB[:, :, None] * torch.exp(dtA[:, :, None] * block)).to(
            torch.complex64
        )  # (H, N/2, n_blocks)
        K = 2 * torch.einsum("hnb,hnj->hbj", outer, inner).real  # (H, n_blocks, J)
        return K.reshape(self.H, n_blocks * J)[:, :L]  # (H, L)

    # ------------------------------------------------------------------ recurrence
    @torch.no_grad()
    def setup_step(self, force: bool = False) -> None:
        """Discretise once for `step`: the per-token transition x_t = dA x_{t-1} + dB u_t, y_t = 2 Re(C x_t).

        Kept in complex128: its O(H·N) numbers are few, and rounding dA to complex64 would drift the phase of
        dA^t by t·1e-7 over long episodes. Does nothing when the parameter signature is unchanged since the
        last call; with `force` (every rollout's start, see ssm_step_cache) only when the parameters' values are
        unchanged too.
        """
        if self._step.fresh(self) and (not force or self._step.same_values(self)):
            return
        _, dA, dB = self._discrete()  # (H, N/2) each
        C = torch.view_as_complex(self.C).to(torch.complex128)  # (H, N/2)
        no_rank = dA.new_zeros(self.H, 0, self.N // 2)  # (H, 0, N/2) the transition is diagonal
        # y = 2 Re(C x) = <2 conj(C), x> with <v, x> = Re Σ conj(v) x (see ssm_step_closed_form)
        self._step.store(self, d=dA, U=no_rank, V=no_rank, b=dB, c=2 * C.conj().resolve_conj())

    def transition(self, D: torch.Tensor) -> Transition:
        """The per-token transition (complex128) with the skip term D (H,), set up first if stale."""
        if not self._step.fresh(self):
            self.setup_step()
        return Transition(D=D.detach().to(torch.complex128), **self._step.tensors)

    def default_state(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        """Zero state x (H, B, N/2), complex128 (channel-major, see `run_closed_form`)."""
        return torch.zeros(self.H, batch_size, self.N // 2, dtype=torch.complex128, device=device)
