"""S4 proper: the HiPPO-LegS kernel in diagonal-plus-low-rank form, through the Cauchy kernel and Woodbury."""

from __future__ import annotations

import math

import torch
from torch import nn

from .ssm_cauchy import MAX_CHUNK_ELEMENTS, cauchy_conj
from .ssm_init import init_log_dt, nplr_legs, on_default_device
from .ssm_optim import register_ssm_parameter
from .ssm_step_cache import StepCache
from .ssm_step_closed_form import Transition


class S4DPLRKernel(nn.Module):
    """S4 kernel with A = Λ - P P* (HiPPO-LegS normal plus rank 1), bilinear discretisation, learned C̃.

    Per channel (H of them): Λ = -exp(log_A_real) + i A_imag, P, B, C̃ complex, N/2 modes, one of each
    conjugate pair. Tying Q = P keeps A + A* = 2 Re Λ - 2 P P* negative definite, so A stays stable.

    The kernel of length l_max is the inverse FFT of the truncated generating function at the l_max roots of
    unity ω (only l_max//2 + 1 of them, the kernel is real): with the bilinear transform,
        K̂(ω) = C̃ (I - dA ω)^-1 dB = 2 C̃ [2(1-ω)/Δ - (1+ω) A]^-1 B,
    a Cauchy sum over the diagonal Λ plus a Woodbury correction for the rank-1 P P*. C̃ = C (I - dA^l_max)
    absorbs the truncation, so C̃ is tied to `l_max`: `forward(L)` returns the first L entries for L <= l_max.
    The identity needs the bilinear transform, whose dA is a Möbius function of A, so (I - dA ω)^-1 is a
    resolvent of A itself. Zero-order hold gives dA = exp(ΔA), which for a non-diagonal A has no such
    resolvent form (exp of a DPLR matrix is not DPLR), hence no Cauchy kernel: this class is bilinear only.
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 64,
        init: str = "legs",
        dt_min: float = 1e-3,
        dt_max: float = 1e-1,
        l_max: int = 1024,
        lr: float = 1e-3,
    ):
        super().__init__()
        if init != "legs":
            raise ValueError(f"S4DPLRKernel: init={init!r} is not supported, dplr is HiPPO-LegS ('legs')")
        if l_max < 1:
            raise ValueError(f"S4DPLRKernel: l_max must be >= 1, got {l_max}")
        H, N = d_model, d_state
        self.H, self.N, self.l_max = H, N, int(l_max)
        Lam, P, B = (on_default_device(t) for t in nplr_legs(N)[:3])  # (N/2,) each, complex128

        def per_channel(z: torch.Tensor) -> torch.Tensor:
            return torch.view_as_real(z.to(torch.complex64)).repeat(H, 1, 1)  # (H, N/2, 2)

        register_ssm_parameter(self, "log_dt", init_log_dt(H, dt_min, dt_max), lr)  # (H,)
        register_ssm_parameter(self, "log_A_real", torch.log(-Lam.real).float().repeat(H, 1), lr)  # (H, N/2)
        register_ssm_parameter(self, "A_imag", Lam.imag.float().repeat(H, 1), lr)  # (H, N/2)
        register_ssm_parameter(self, "P", per_channel(P), lr)  # (H, N/2, 2)
        register_ssm_parameter(self, "B", per_channel(B), lr)  # (H, N/2, 2)
        # C̃ ("C tilde" of state-spaces/s4) for length l_max; complex normal, stored as real pairs.
        self.C = nn.Parameter(
            torch.view_as_real(torch.randn(H, N // 2, dtype=torch.complex64))
        )  # (H, N/2, 2)
        self._step = StepCache()

    def _ssm(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(Δ (H,), Λ, P, B, C̃ (H, N/2) complex64)."""
        Lam = torch.complex(-torch.exp(self.log_A_real), self.A_imag)  # (H, N/2), Re Λ < 0
        parts = (torch.view_as_complex(t) for t in (self.P, self.B, self.C))
        return (torch.exp(self.log_dt), Lam, *parts)

    def forward(self, L: int) -> torch.Tensor:
        """The convolution kernel K (H, L), float32: the first L entries of the length-l_max kernel."""
        if not 1 <= L <= self.l_max:
            raise ValueError(
                f"S4DPLRKernel: kernel length L={L} is outside [1, l_max={self.l_max}]; C̃ is tied to l_max. "
                "Build the model with a larger max_length (l_max = tokens_per_step * max_length) or feed shorter sequences."
            )
        dt, Lam, P, B, C = self._ssm()
        Lk = self.l_max
        k = torch.arange(Lk // 2 + 1, device=dt.device, dtype=torch.float64)  # (F,)
        # 1 - ω and 1 + ω for ω = exp(-2πik/l_max) in closed form (accurate near ω = ±1), float64 then cast.
        half_angle = torch.exp(-1j * math.pi * k / Lk)  # (F,)
        one_minus = (2j * torch.sin(math.pi * k / Lk) * half_angle).to(torch.complex64)  # (F,)
        b = (2 * torch.cos(math.pi * k / Lk) * half_angle).to(torch.complex64)  # (F,) 1 + ω
        a = 2 * one_minus[None, :] / dt[:, None]  # (H, F) 2(1-ω)/Δ
        v = torch.stack([C * B, C * P, P.conj() * B, (P.abs() ** 2).to(P.dtype)])  # (4, H, N/2)
        r = cauchy_conj(v, Lam, a, b)  # (4, H, F)
        r_CB, r_CP, r_QB, r_QP = r.unbind(0)  # (H, F) each
        k_f = 2 * (r_CB - b * r_CP * r_QB / (1 + b * r_QP))  # (H, F) Woodbury for the rank-1 term
        return torch.fft.irfft(k_f, n=Lk)[..., :L]  # (H, L)

    # ------------------------------------------------------------------ recurrence
    def _true_C(self, dt: torch.Tensor, Lam: torch.Tensor, P: torch.Tensor, Ct: torch.Tensor) -> torch.Tensor:
        """C = C̃ (I - dA^l_max)^-1 (H, N/2), complex128, without forming dA.

        (I - dA^L)^-1 = Σ_j dA^(jL) = (1/L) Σ_k (I - dA ω_k)^-1 over all L roots of unity ω_k (the powers that
        are not multiples of L cancel), and (I - dA ω)^-1 = T(ω)^-1 (I - Δ/2 A) with the DPLR matrix
        T(ω) = (1-ω) I - (1+ω) Δ/2 A, inverted by Woodbury. So C costs O(H·N·L) like the kernel, no dense
        (H, N, N) algebra (no LU: batched LAPACK getrf for N > 128 fails on some threaded CPU builds).
        """
        L = self.l_max
        lam, p, ct = (torch.cat([z, z.conj()], dim=-1) for z in (Lam, P, Ct))  # (H, N) conj-expanded
        h = (dt / 2)[:, None, None]  # (H, 1, 1)
        H, N = lam.shape
        S = torch.zeros(H, N, dtype=lam.dtype, device=lam.device)  # Σ_k c̃ T(ω_k)^-1
        chunk = max(1, (MAX_CHUNK_ELEMENTS // 2) // (H * N))
        for start in range(0, L, chunk):  # chunks of the L frequencies, bounded memory
            k = torch.arange(start, min(L, start + chunk), dtype=torch.float64, device=lam.device)  # (Lc,)
            half_angle = torch.exp(-1j * math.pi * k / L)  # (Lc,)
            one_minus, one_plus = (
                2j * torch.sin(math.pi * k / L) * half_angle,
                2 * torch.cos(math.pi * k / L) * half_angle,
            )
            inv_D = (one_minus - one_plus * h * lam[:, :, None]).reciprocal()  # (H, N, Lc) diagonal of T^-1
            q = torch.einsum("hn,hnk->hk", p.abs() ** 2 + 0j, inv_D)  # (H, Lc) p* D^-1 p
            gamma = one_plus * h[:, :, 0] / (1 + one_plus * h[:, :, 0] * q)  # (H, Lc)
            beta = torch.einsum("hn,hnk->hk", ct * p, inv_D)  # (H, Lc) c̃ D^-1 p
            S += ct * inv_D.sum(-1) - p.conj() * torch.einsum("hk,hnk->hn", beta * gamma, inv_D)  # (H, N)
        # Right factor (I - Δ/2 A) = I - Δ/2 diag(λ) + Δ/2 p p*, applied to the row vector S.
        sp = (S * p).sum(-1, keepdim=True)  # (H, 1)
        C = (S * (1 - h[:, :, 0] * lam) + h[:, :, 0] * sp * p.conj()) / L  # (H, N)
        return C[:, : N // 2]  # (H, N/2) one of each conjugate pair

    @torch.no_grad()
    def setup_step(self, force: bool = False) -> None:
        """Discretise once for `step`: the bilinear step as diagonal plus rank 1, and the true C (complex128).

        Does nothing when the parameter signature is unchanged since the last call; with `force` (every rollout's
        start, see ssm_step_cache) only when the parameters' values are unchanged too.
        """
        if self._step.fresh(self) and (not force or self._step.same_values(self)):
            return
        dt, Lam, P, B, Ct = (t.to(torch.complex128) for t in self._ssm())
        dt = dt.real  # (H,)
        C = self._true_C(dt, Lam, P, Ct)  # (H, N/2)

        # Bilinear step x_t = (I - Δ/2 A)^-1 [(I + Δ/2 A) x_{t-1} + Δ B u_t] with A = Λ - P P*:
        # the inverse by Woodbury, (G + Δ/2 P P*)^-1 = G^-1 - G^-1 P coef P* G^-1, G = I - Δ/2 Λ diagonal.
        # Over conj pairs, P* x = 2 Re Σ_half conj(P) x is real, so the state keeps N/2 modes.
        dt_ = dt[:, None]  # (H, 1)
        E = 1 + dt_ / 2 * Lam  # (H, N/2)
        Dg = 1 / (1 - dt_ / 2 * Lam)  # (H, N/2) G^-1
        s = 2 * (P.abs() ** 2 * Dg.real).sum(-1)  # (H,) P* G^-1 P
        coef = (dt / 2) / (1 + dt / 2 * s)  # (H,)
        DPcoef = Dg * P * coef[:, None]  # (H, N/2)
        z = Dg * dt_ * B  # (H, N/2)
        dB = z - DPcoef * 2 * (P.conj() * z).sum(-1).real[:, None]  # (H, N/2) (I - Δ/2 A)^-1 Δ B
        # The bilinear step is rank 1 off its diagonal: (I + Δ/2 A) = 2I - (I - Δ/2 A), so
        # Ā = (I - Δ/2 A)^-1 (I + Δ/2 A) = 2 (I - Δ/2 A)^-1 - I = (2 G^-1 - I) - 2 DPcoef P* G^-1.
        # In the real view (f = 2P, fᵀx = <f, x> = P* x over both halves of each conjugate pair):
        # Ā = d + U Vᵀ with d = 2 G^-1 - 1 = G^-1 E, U = -2 DPcoef, V = conj(G^-1) f. One low-rank term per
        # token, so a run of c tokens (ssm_step_closed_form) carries rank c, not 2c.
        d = Dg * E  # (H, N/2)
        U = (-2 * DPcoef)[:, None]  # (H, 1, N/2)
        V = (Dg.conj() * 2 * P)[:, None]  # (H, 1, N/2)
        # y = 2 Re(C x) = <2 conj(C), x>. Everything stays complex128: long episodes do not drift.
        self._step.store(self, d=d, U=U, V=V, b=dB, c=2 * C.conj().resolve_conj())

    def transition(self, D: torch.Tensor) -> Transition:
        """The per-token transition (complex128) with the skip term D (H,), set up first if stale."""
        if not self._step.fresh(self):
            self.setup_step()
        return Transition(D=D.detach().to(torch.complex128), **self._step.tensors)

    def default_state(self, batch_size: int, device: torch.device | str | None = None) -> torch.Tensor:
        """Zero state x (H, B, N/2), complex128 (one mode of each conjugate pair; channel-major)."""
        return torch.zeros(self.H, batch_size, self.N // 2, dtype=torch.complex128, device=device)
