"""The closed form of a run of tokens (ssm_step_closed_form) in real arithmetic: the SSM part of the compiled step.

The complex state x (M = N/2 modes per channel, one of each conjugate pair) is held as two real planes, re and
im, so that every product is an elementwise product or a sum over the modes, which Inductor can compile (it has
no complex code generation):

    <v, x> = Σ_m Re v_m · Re x_m + Im v_m · Im x_m
    d ⊙ x  = (Re d · Re x - Im d · Im x,  Re d · Im x + Im d · Re x)

A run of c tokens u_0..u_{c-1} through one layer, from state x_0, is then (ssm_step_closed_form for the algebra)

    y_j = <R_j, x_0> + Σ_k T_jk u_k                              (the readouts R_j = (Āᵀ)^(j+1) c)
    x_c = d^c ⊙ x_0 + Σ_i <V_i, x_0> U_i + Σ_k u_k B_k            (Ā^c = d^c + U Vᵀ, B_k = Ā^(c-1-k) b)

one pass of sums over x_0 and one elementwise pass that writes x_c: the state is read and written once, with no
intermediate states.

Layout: the H channels are split into blocks of `block` (16 where H allows), block-major, and a block's
channels are the last dimension: (H/bl, B, M, bl). Sums over the modes are vector additions across rows, not a
horizontal reduction per channel, and a block's precomputed matrices stay in cache across the batch.

Precision: the closed form is built in complex128 / float64 (ssm_step_closed_form) and rounded once, to the
step's dtype: float32 for a float32 model. The state then accumulates in float32. Measured against the FFT
convolution over 8193 tokens (`python benchmarks/step_precision.py`: hidden 128, N = 64, unit-variance inputs,
outputs of std 1.3), the errors are:
- dplr: 4.8e-5 in float32 against 4.7e-5 in float64 (the convolution's own error dominates);
- diag: 2.4e-5 (runs of 1 token) and 9e-6 (3 tokens) against 3.5e-6.

The 1e-4 contract holds with room. Float32 halves what a step reads and writes and doubles the lanes of each
vector op, and it keeps every kernel in one dtype. Mixed float32 / float64 code ran 1.3-1.6x slower than float64
alone.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .ssm_step_closed_form import ClosedForm


def channel_block(d_model: int) -> int:
    """Channels per block: 16 (two AVX2 float32 vectors, one AVX-512) where d_model allows, else the largest power of two
    that divides it."""
    return next(b for b in (16, 8, 4, 2, 1) if d_model % b == 0)


def _blocked(z: torch.Tensor) -> torch.Tensor:
    """(..., H, M) -> (..., H/bl, M, bl)."""
    *lead, H, M = z.shape
    block = channel_block(H)
    return z.reshape(*lead, H // block, block, M).transpose(-1, -2).contiguous()


class RealRun(NamedTuple):
    """A run of c tokens through one layer, in the step's dtype (r = low-rank terms of Ā^c): planes
    (2r + 1 + c_out + c, 2, H/bl, M, bl) = [V, d^c, U, R, B] as (re, im) planes: Ā^c = d^c + U Vᵀ, the readouts
    R and the input vectors B; T (c_out, c, H) the direct taps <c, Ā^(j-k) b> with D on the diagonal."""

    planes: torch.Tensor
    T: torch.Tensor


def real_run(cf: ClosedForm, dtype: torch.dtype = torch.float32) -> RealRun:
    """`cf` (interleaved real views, channel-major matmuls, float64) in the planes layout of `run`, rounded once
    to `dtype` (the model's: float32, or float64 for a float64 model)."""
    H, rows, _ = cf.M1.shape
    M, r, c_out = cf.dc.shape[-1], cf.rank, cf.c_out
    c = rows - 2 * M
    # M1's rows: the interleaved (re, im) state, then the c inputs; its columns: the c_out readouts, the r
    # low-rank functionals V, then an identity block that passes u on (not needed here). M2's rows: U, then B.
    sums = cf.M1[:, : 2 * M, : c_out + r].reshape(H, M, 2, c_out + r).permute(3, 2, 0, 1)  # (c_out + r, 2, H, M)
    d = torch.view_as_real(cf.dc[:, 0]).permute(2, 0, 1)[None]  # (1, 2, H, M)
    W = cf.M2.reshape(H, r + c, M, 2).permute(1, 3, 0, 2)  # (r + c, 2, H, M)
    T = cf.M1[:, 2 * M :, :c_out].permute(2, 1, 0)  # (c_out, c, H)
    planes = torch.cat([sums[c_out:], d, W[:r], sums[:c_out], W[r:]])  # V, d^c, U, R, B
    return RealRun(planes=_blocked(planes).to(dtype), T=T.to(dtype).contiguous())


def zero_state(
    batch_size: int,
    d_model: int,
    d_state: int,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Zero recurrent state (2, H/bl, B, N/2, bl) in `dtype` (the step's, as its `RealRun`): the re and im
    planes of one mode of each conjugate pair, in `channel_block(d_model)` channel blocks."""
    block = channel_block(d_model)
    shape = (2, d_model // block, batch_size, d_state // 2, block)
    return torch.zeros(shape, dtype=dtype, device=device)


def run(r: RealRun, u: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A run of tokens u (B, c, H) from state x (2, H/bl, B, M, bl), both in `r`'s dtype -> (y (B, c_out, H),
    the state after the run)."""
    c_out, c, _ = r.T.shape
    rank = (r.planes.shape[0] - 1 - c_out - c) // 2
    planes = r.planes[:, :, :, None]  # (..., 2, H/bl, 1, M, bl): broadcast over the batch
    V, d, U = planes[:rank], planes[rank], planes[rank + 1 : 2 * rank + 1]
    R, Bk = planes[2 * rank + 1 : 2 * rank + 1 + c_out], planes[2 * rank + 1 + c_out :]
    _, n_blocks, B, _, block = x.shape
    xr, xi = x[0], x[1]  # (H/bl, B, M, bl)
    uu = u.reshape(B, c, n_blocks, 1, block).permute(1, 2, 0, 3, 4)  # (c, H/bl, B, 1, bl)

    def inner(v: torch.Tensor) -> torch.Tensor:  # <v, x_0> for a functional v (2, H/bl, 1, M, bl)
        return (xr * v[0] + xi * v[1]).sum(2, keepdim=True)  # (H/bl, B, 1, bl)

    new_r = d[0] * xr - d[1] * xi  # d^c ⊙ x_0
    new_i = d[0] * xi + d[1] * xr
    for i in range(rank):  # + Σ_i <V_i, x_0> U_i
        g = inner(V[i])
        new_r, new_i = new_r + g * U[i, 0], new_i + g * U[i, 1]
    for k in range(c):  # + Σ_k u_k B_k
        new_r, new_i = new_r + uu[k] * Bk[k, 0], new_i + uu[k] * Bk[k, 1]
    T = r.T.reshape(c_out, c, n_blocks, 1, 1, block)
    ys = [inner(R[j]) + sum(T[j, k] * uu[k] for k in range(c)) for j in range(c_out)]  # (H/bl, B, 1, bl) each
    y = torch.stack(ys).reshape(c_out, n_blocks, B, block).permute(2, 0, 1, 3).reshape(B, c_out, -1)
    return y, torch.stack([new_r, new_i])
