"""SSM initialisations: HiPPO-LegS in normal-plus-low-rank form, the S4D diagonal inits, and the step size Δ.

Everything here runs once at construction. The HiPPO algebra is done on the CPU in float64 whatever the
default device is (a model built on the meta device by `from_pretrained` must not need linalg kernels there);
`on_default_device` then moves the result where the module is being built.
"""

from __future__ import annotations

import math

import torch


def on_default_device(t: torch.Tensor) -> torch.Tensor:
    """t moved to the current default device (e.g. meta inside `with torch.device("meta")`)."""
    return t.to(torch.empty(0).device)


def hippo_legs(N: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The HiPPO-LegS transition: returns A (N, N) and B (N,), float64 on the CPU.

    A_nk = -sqrt(2n+1) sqrt(2k+1) for n > k, -(n+1) on the diagonal, 0 above; B_n = sqrt(2n+1).
    """
    q = torch.arange(N, dtype=torch.float64, device="cpu")
    r = torch.sqrt(2 * q + 1)  # (N,)
    A = -torch.tril(r[:, None] * r[None, :], diagonal=-1) - torch.diag(q + 1)  # (N, N)
    return A, r.clone()


def check_d_state(N: int) -> None:
    """The SSM state size: a positive even number, since the modes come in complex-conjugate pairs."""
    if isinstance(N, bool) or not isinstance(N, int) or N < 2 or N % 2:
        raise ValueError(f"d_state={N!r} must be a positive even number: the SSM modes come in complex-conjugate pairs")


def nplr_legs(N: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """HiPPO-LegS as A = V (Λ - P P*) V*, keeping one mode of each complex-conjugate pair.

    Returns (Λ, P, B, V): Λ, P, B of shape (N/2,) and V (N, N/2), complex128 on the CPU. In the conj-expanded
    basis [V, conj(V)] (unitary) the full A is diag(Λ, conj Λ) - p p* with p = (P, conj P), and B = (B, conj B).
    """
    check_d_state(N)
    A, B = hippo_legs(N)
    P = torch.sqrt(torch.arange(N, dtype=torch.float64, device="cpu") + 0.5)  # (N,) rank-1 correction of LegS
    AP = A + P[:, None] * P[None, :]  # (N, N) = -1/2 I + skew-symmetric
    # The normal part is -1/2 I plus a skew-symmetric S: diagonalise S through the Hermitian -iS with eigh,
    # which is exact in real arithmetic where eig on AP would be ill-conditioned.
    S = 0.5 * (AP - AP.T)  # (N, N)
    w_re = torch.diagonal(AP).mean()
    w_im, V = torch.linalg.eigh(-1j * S.to(torch.complex128))  # (N,), (N, N): S V = i w_im V
    order = torch.argsort(w_im)
    w_im, V = w_im[order], V[:, order]
    # Keep the half with negative imaginary part; its conjugates carry the same information.
    Lam = (w_re + 1j * w_im[: N // 2]).to(torch.complex128)  # (N/2,)
    V = V[:, : N // 2]  # (N, N/2)
    if w_im[N // 2 - 1] > -1e-4:
        raise ValueError(
            f"HiPPO-LegS with d_state={N} has a zero eigenvalue in its normal part; use another d_state"
        )
    Vh = V.conj().T  # (N/2, N)
    return Lam, Vh @ P.to(V.dtype), Vh @ B.to(V.dtype), V


def diag_init(N: int, init: str) -> tuple[torch.Tensor, torch.Tensor]:
    """S4D diagonal A (N/2,) and B (N/2,), complex128 on the CPU, for init in {"lin", "inv", "legs"}.

    lin: A_n = -1/2 + iπn (S4D-Lin); inv: A_n = -1/2 + i N/π (N/(2n+1) - 1) (S4D-Inv); legs: Λ and V*B of
    HiPPO-LegS's normal-plus-low-rank form (S4D-LegS). lin and inv take B = 1.
    """
    check_d_state(N)
    n = torch.arange(N // 2, dtype=torch.float64, device="cpu")
    if init == "legs":
        Lam, _, B, _ = nplr_legs(N)
        return Lam, B
    if init == "lin":
        imag = math.pi * n
    elif init == "inv":
        imag = N / math.pi * (N / (2 * n + 1) - 1)
    else:
        raise ValueError(f"unknown diag init {init!r}: choose one of 'lin', 'inv', 'legs'")
    return torch.complex(-0.5 * torch.ones_like(n), imag), torch.ones(
        N // 2, dtype=torch.complex128, device="cpu"
    )


def init_log_dt(H: int, dt_min: float, dt_max: float) -> torch.Tensor:
    """log Δ per channel (H,), log-uniform in [dt_min, dt_max] (float32, default device)."""
    return torch.rand(H) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)  # (H,)
