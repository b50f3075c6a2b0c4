"""The SSM recurrence in real arithmetic, one token at a time: the SSM part of the compiled step.

Both kernels step their complex state x (M = N/2 modes per channel, one of each conjugate pair) with

    x_t = Ā x_{t-1} + b u_t,   Ā x = d ⊙ x + Σ_i U_i <V_i, x>,   y_t = <c, x_t> + D u_t

(ssm_step_closed_form.Transition; S4D: rank 0, S4 dplr: rank 2). Here x is held as two real planes, re and
im, so that every product is an elementwise product or a sum over the modes, which Inductor can compile (it has
no complex code generation):

    <v, x> = Σ_m Re v_m · Re x_m + Im v_m · Im x_m
    d ⊙ x  = (Re d · Re x - Im d · Im x,  Re d · Im x + Im d · Re x)

Layout: the H channels are split into blocks of `block` (16 where H allows) and the channels of a block are the
last dimension, (B, H / block, M, block). Sums over the modes are then vector additions across rows, not a
horizontal reduction per channel, and Inductor keeps one block through all the step's tokens in a single loop
over (batch, block). Float64 throughout: the 1e-4 forward/step contract at 8192 tokens needs d^t to hold its
phase (a float32 d drifts), and Inductor generates float64 code.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .ssm_step_closed_form import Transition


def channel_block(d_model: int) -> int:
    """Channels per block: 16 (two AVX-512 float64 vectors) where d_model allows, else the largest power of
    two that divides it."""
    return next(b for b in (16, 8, 4, 2, 1) if d_model % b == 0)


def _blocked(z: torch.Tensor, block: int) -> torch.Tensor:
    """(..., H, M) -> (..., H / block, M, block)."""
    *lead, H, M = z.shape
    return z.reshape(*lead, H // block, block, M).transpose(-1, -2).contiguous()


class RealTransition(NamedTuple):
    """The per-token transition as (re, im) planes, float64, blocked: d, b, c (2, H/bl, M, bl);
    U, V (2, r, H/bl, M, bl); D (H,)."""

    d: torch.Tensor
    U: torch.Tensor
    V: torch.Tensor
    b: torch.Tensor
    c: torch.Tensor
    D: torch.Tensor


def real_transition(tr: Transition) -> RealTransition:
    """`tr` (complex128: d, b, c (H, M); U, V (H, r, M)) in the layout of `recurrence`."""
    block = channel_block(tr.d.shape[0])

    def planes(z: torch.Tensor) -> torch.Tensor:  # (H, [r,] M) complex -> (2, [r,] H/bl, M, bl) float64
        z = torch.stack([z.real, z.imag])  # (2, H, [r,] M)
        if z.dim() == 4:
            z = z.transpose(1, 2)  # (2, r, H, M)
        return _blocked(z, block)

    d, U, V, b, c = (planes(t) for t in (tr.d, tr.U, tr.V, tr.b, tr.c))
    return RealTransition(d, U, V, b, c, D=tr.D.real.contiguous())


def zero_state(batch_size: int, d_model: int, d_state: int, device: torch.device | str | None = None):
    """Zero recurrent state: the re and im planes (B, H/bl, N/2, bl) float64 of one mode of each conjugate
    pair (bl = `channel_block(d_model)`)."""
    block = channel_block(d_model)
    shape = (batch_size, d_model // block, d_state // 2, block)
    return tuple(torch.zeros(shape, dtype=torch.float64, device=device) for _ in range(2))


def recurrence(
    tr: RealTransition, u: torch.Tensor, x: tuple[torch.Tensor, torch.Tensor], last_only: bool = False
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """A run of tokens u (B, c, H) from state x = (re, im) -> (y (B, c, H) in u's dtype, or (B, 1, H) for the
    last token only with `last_only`; the state after the run)."""
    xr, xi = x  # (B, H/bl, M, bl) each
    dr, di = tr.d[0], tr.d[1]  # (H/bl, M, bl)
    B, n_blocks, _, block = xr.shape
    c = u.shape[1]
    ys = []
    for k in range(c):
        uk = u[:, k].reshape(B, n_blocks, 1, block).to(torch.float64)  # (B, H/bl, 1, bl)
        new_r = dr * xr - di * xi + uk * tr.b[0]  # d ⊙ x + b u
        new_i = dr * xi + di * xr + uk * tr.b[1]
        for i in range(tr.U.shape[1]):  # + U_i <V_i, x>
            g = (xr * tr.V[0, i] + xi * tr.V[1, i]).sum(2, keepdim=True)  # (B, H/bl, 1, bl)
            new_r = new_r + g * tr.U[0, i]
            new_i = new_i + g * tr.U[1, i]
        xr, xi = new_r, new_i
        if not last_only or k == c - 1:
            y = (tr.c[0] * xr + tr.c[1] * xi).sum(2).reshape(B, -1)  # <c, x>  (B, H)
            ys.append(y + tr.D * u[:, k].to(torch.float64))  # + D u
    return torch.stack(ys, dim=1).to(u.dtype), (xr, xi)


def pack(transitions: list[RealTransition]) -> tuple[torch.Tensor, torch.Tensor]:
    """Several layers' transitions as two tensors (a compiled graph pays per input tensor): the planes
    (n_layer, 6 + 4r, H/bl, M, bl) = [d, U, V, b, c] and D (n_layer, H)."""
    planes = [torch.cat([t.d, t.U.flatten(0, 1), t.V.flatten(0, 1), t.b, t.c]) for t in transitions]
    return torch.stack(planes), torch.stack([t.D for t in transitions])


def unpack(planes: torch.Tensor, D: torch.Tensor) -> RealTransition:
    """One layer's transition from its rows of `pack`: planes (6 + 4r, H/bl, M, bl), D (H,)."""
    r = (planes.shape[0] - 6) // 4
    U, V = planes[2 : 2 + 2 * r], planes[2 + 2 * r : 2 + 4 * r]
    return RealTransition(
        d=planes[0:2],
        U=U.unflatten(0, (2, r)),
        V=V.unflatten(0, (2, r)),
        b=planes[2 + 4 * r : 4 + 4 * r],
        c=planes[4 + 4 * r :],
        D=D,
    )
