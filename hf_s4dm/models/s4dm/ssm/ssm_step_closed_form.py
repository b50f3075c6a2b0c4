"""The recurrence over a run of c tokens in closed form: two batched matmuls and one diagonal update.

Both kernels step their state x (N/2 complex modes per channel, one of each conjugate pair) with a per-token
transition that is a diagonal plus a low-rank map in the real view of x:

    x_t = Ā x_{t-1} + b u_t,   Ā x = d ⊙ x + Σ_i U_i <V_i, x>,   y_t = <c, x_t> + D u_t,

with <v, x> = Re Σ conj(v) x, the dot product of the real views (S4D: rank 0; S4 dplr: rank 1, from the
bilinear step's Woodbury inverse). Over c consecutive tokens

    y_j = <(Āᵀ)^(j+1) c, x_0> + Σ_(k<=j) <c, Ā^(j-k) b> u_k + D u_j,
    x_c = d^c ⊙ x_0 + U_c V_cᵀ x_0 + Σ_k Ā^(c-1-k) b u_k,   Ā^c = d^c + U_c V_cᵀ (rank r·c),

so one call is: the readouts and the low-rank coefficients as one batched matmul over [x_0, u], the input and
low-rank terms of the new state as a second, and the diagonal product d^c ⊙ x_0. Everything is precomputed
once per run length c in complex128 / float64 (H·N·c numbers), so the recurrence keeps its double precision
while a step costs a handful of kernel launches instead of ~10 per token.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Transition:
    """Per-token transition of one kernel, complex128: d (H, M), U / V (H, r, M), b (H, M), c (H, M), D (H,)
    (M = N/2 modes; `y = <c, x> + D u`)."""

    d: torch.Tensor
    U: torch.Tensor
    V: torch.Tensor
    b: torch.Tensor
    c: torch.Tensor
    D: torch.Tensor


@dataclass
class ClosedForm:
    """A run of `c` tokens: M1 (H, 2M + c, c_out + r_c + c) and M2 (H, r_c + c, 2M) float64, dc = d^c (H, 1, M)
    complex128; `c_out` = c, or 1 when only the last token's output is read."""

    M1: torch.Tensor
    M2: torch.Tensor
    dc: torch.Tensor
    c_out: int
    rank: int


def _inner(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """<a_k, b_l> = Re Σ_m conj(a_km) b_lm for a (H, k, M), b (H, l, M) -> (H, k, l) float64."""
    return torch.einsum("hkm,hlm->hkl", a.conj(), b).real


def _combine(coef: torch.Tensor, vecs: torch.Tensor) -> torch.Tensor:
    """Σ_i coef[h, i, k] vecs[h, i] for coef (H, r, k) real, vecs (H, r, M) -> (H, k, M)."""
    return torch.einsum("hik,him->hkm", coef.to(vecs.dtype), vecs)


def _real_view(z: torch.Tensor) -> torch.Tensor:
    """(H, k, M) complex -> (H, k, 2M) float64, the interleaved (re, im) layout of `view_as_real`."""
    return torch.view_as_real(z.resolve_conj()).reshape(z.shape[0], z.shape[1], -1)


@torch.no_grad()
def build_closed_form(tr: Transition, c: int, last_only: bool = False) -> ClosedForm:
    """Precompute a run of `c` tokens from the per-token transition `tr`. Returns the `ClosedForm`."""
    if c < 1:
        raise ValueError(f"build_closed_form: a run needs c >= 1 tokens, got c={c}")
    d, U, V, b, cvec = tr.d, tr.U, tr.V, tr.b, tr.c[:, None]  # (H, M), (H, r, M) x2, (H, M), (H, 1, M)
    H, M = d.shape

    def apply_A(X: torch.Tensor) -> torch.Tensor:  # Ā X for vectors X (H, k, M)
        return d[:, None] * X + _combine(_inner(V, X), U)

    def apply_At(F: torch.Tensor) -> torch.Tensor:  # Āᵀ F for functionals F (H, k, M)
        return d.conj()[:, None] * F + _combine(_inner(U, F), V)

    powers_b = [b[:, None]]  # Ā^m b, m = 0..c-1, each (H, 1, M)
    for _ in range(c - 1):
        powers_b.append(apply_A(powers_b[-1]))
    taps = torch.stack([_inner(cvec, p)[:, 0, 0] for p in powers_b], dim=-1)  # (H, c) <c, Ā^m b>
    readouts, f = [], cvec
    for _ in range(c):
        f = apply_At(f)
        readouts.append(f)  # (Āᵀ)^(j+1) c  (H, 1, M)
    outputs = [c - 1] if last_only else list(range(c))

    # Ā^c = d^c + U_c V_cᵀ: Ā^(k+1) = Ā^k Ā = d^(k+1) + [d^k U + U_k (V_kᵀ U), U_k] [V, dᵀ V_k]ᵀ.
    Uc, Vc, dk = U, V, d
    for _ in range(c - 1):
        Uc, Vc = (
            torch.cat([dk[:, None] * U + _combine(_inner(Vc, U), Uc), Uc], dim=1),
            torch.cat([V, d.conj()[:, None] * Vc], dim=1),
        )
        dk = dk * d
    rank, c_out = Uc.shape[1], len(outputs)

    # M1's columns: the c_out readouts, the rank_c low-rank coefficients, and u itself (an identity block), so
    # that the second matmul takes its coefficients [V_cᵀ x_0, u] as one slice of the first one's output.
    M1 = torch.zeros(H, 2 * M + c, c_out + rank + c, dtype=torch.float64, device=d.device)
    for col, j in enumerate(outputs):
        M1[:, : 2 * M, col] = _real_view(readouts[j])[:, 0]
        for k in range(j + 1):
            M1[:, 2 * M + k, col] = taps[:, j - k] + (tr.D.real if k == j else 0.0)
    if rank:
        M1[:, : 2 * M, c_out : c_out + rank] = _real_view(Vc).transpose(1, 2)
    M1[:, 2 * M :, c_out + rank :] = torch.eye(c, dtype=torch.float64, device=d.device)
    inputs = torch.cat([powers_b[c - 1 - k] for k in range(c)], dim=1)  # (H, c, M) Ā^(c-1-k) b
    M2 = _real_view(torch.cat([Uc, inputs], dim=1))  # (H, rank + c, 2M)
    return ClosedForm(
        M1=M1.contiguous(), M2=M2.contiguous(), dc=dk[:, None].contiguous(), c_out=c_out, rank=rank
    )


def run_closed_form(
    cf: ClosedForm, u: torch.Tensor, state: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """u (B, c, H) float, state (H, B, M) complex128 -> (y (B, c_out, H) in u's dtype, state after the run).

    The state is channel-major so that each channel's matrices meet its batch rows in one `bmm` without a
    copy. No argument checks: the public `S4Layer.step` checks shapes before calling this.
    """
    H, B, _ = state.shape
    xr = torch.view_as_real(state).view(H, B, -1)  # (H, B, 2M)
    out = torch.bmm(torch.cat([xr, u.permute(2, 0, 1)], dim=-1), cf.M1)  # (H, B, c_out + r_c + c), float64
    inp = torch.bmm(out[..., cf.c_out :], cf.M2)  # (H, B, 2M) input and low-rank terms of the new state
    new = state * cf.dc + torch.view_as_complex(inp.view(H, B, -1, 2))  # (H, B, M)
    y = out[..., : cf.c_out].permute(1, 2, 0).to(u.dtype, memory_format=torch.contiguous_format)
    return y, new  # (B, c_out, H)
