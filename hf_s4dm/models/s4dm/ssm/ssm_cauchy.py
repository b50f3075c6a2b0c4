"""The Cauchy kernel of S4: resolvent sums of a diagonal matrix at many points, in bounded-memory chunks."""

from __future__ import annotations

import functools

import torch
from torch.utils.checkpoint import checkpoint

# Bound on the complex elements of one chunk of the Cauchy matrix (about 128 MiB in complex64).
MAX_CHUNK_ELEMENTS = 2**24


class _CauchySum(torch.autograd.Function):
    """r[i, h, f] = Σ_n v[i,h,n] R[h,n,f] with R = 1 / (a[h,f] - b[f] λ[h,n]), and its backward by hand.

    Left to autograd, the sum costs ~15 elementwise passes over the (H, N, F) matrix R (the broadcast, the
    reciprocal and its backward, the products' backwards, copies), each memory-bound. Written out it is 2
    passes forward (a - b λ as one baddbmm, then an in-place reciprocal) and 1 backward (R², as ∂R/∂λ = b R² and
    ∂R/∂a = -R²); everything else is a batched matmul. b is a constant (no gradient).

    Gradients follow PyTorch's convention for complex inputs (conjugate Wirtinger): for a holomorphic
    map, grad_input = conj(∂out/∂input) · grad_output.
    """

    @staticmethod
    def forward(ctx, v: torch.Tensor, lam: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        # a - b λ as a batched outer product added to a (one pass, ~2x faster than a broadcast addcmul),
        # then the reciprocal in place: (H, N, Fc)
        H, Fc = a.shape
        R = torch.baddbmm(a[:, None, :], lam[:, :, None], (-b).expand(H, 1, Fc)).reciprocal_()
        ctx.save_for_backward(v, R, b)
        return torch.matmul(v.transpose(0, 1), R).transpose(0, 1)  # (H, V, N) @ (H, N, Fc) -> (V, H, Fc)

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        v, R, b = ctx.saved_tensors
        # Σ_f conj(X_f) g_f = conj(Σ_f X_f conj(g_f)): conjugate the small operands, never the (H, N, Fc) ones
        gc = g.transpose(0, 1).conj()  # (H, V, Fc)
        grad_v = grad_lam = grad_a = None
        if ctx.needs_input_grad[0]:
            grad_v = torch.matmul(gc, R.transpose(1, 2)).conj().transpose(0, 1)  # (V, H, N)
        if ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            R2 = R * R  # (H, N, Fc)
            if ctx.needs_input_grad[1]:  # Σ_i conj(v_ihn) Σ_f conj(b_f R²_hnf) g_ihf
                t = torch.matmul(gc * b, R2.transpose(1, 2))  # (H, V, N), conjugated
                grad_lam = (v.transpose(0, 1) * t).sum(1).conj()  # (H, N)
            if ctx.needs_input_grad[2]:  # -Σ_i g_ihf conj(Σ_n v_ihn R²_hnf)
                grad_a = -(gc * torch.matmul(v.transpose(0, 1), R2)).sum(1).conj()  # (H, Fc)
        return grad_v, grad_lam, grad_a, None


def _cauchy_chunk(v: torch.Tensor, lam: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(V, H, Fc): the Cauchy sums of one chunk of frequencies, in the inputs' widest dtype (batched matmuls take one
    dtype; a float64 model passes complex128 λ and a beside complex64 points b)."""
    dtype = functools.reduce(torch.promote_types, (v.dtype, lam.dtype, a.dtype, b.dtype))
    return _CauchySum.apply(v.to(dtype), lam.to(dtype), a.to(dtype), b.to(dtype))


def cauchy_conj(
    v: torch.Tensor,
    lam: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    max_elements: int = MAX_CHUNK_ELEMENTS,
) -> torch.Tensor:
    """r[i, h, f] = Σ_n v[i,h,n] / (a[h,f] - b[f] λ[h,n]) + conj(v[i,h,n]) / (a[h,f] - b[f] conj(λ[h,n])).

    v (V, H, N/2), lam (H, N/2), a (H, F), b (F,) complex. Returns r (V, H, F). Only one of each conjugate
    pair is passed in; both are summed. The points are written as a/b (not as one z) so that z = ∞ (b = 0)
    stays finite. Chunks over F hold at most `max_elements` Cauchy entries; with autograd on, each chunk is
    recomputed in the backward pass instead of stored, so the backward memory is bounded the same way.
    """
    v = torch.cat([v, v.conj()], dim=-1)  # (V, H, N)
    lam = torch.cat([lam, lam.conj()], dim=-1)  # (H, N)
    H, N = lam.shape
    F = a.shape[-1]
    chunk = max(1, max_elements // (H * N))
    if chunk >= F:
        return _cauchy_chunk(v, lam, a, b)  # (V, H, F)
    store = not (torch.is_grad_enabled() and (v.requires_grad or lam.requires_grad or a.requires_grad))
    pieces = []
    for start in range(0, F, chunk):
        a_c, b_c = a[:, start : start + chunk], b[start : start + chunk]  # (H, Fc), (Fc,)
        if store:
            pieces.append(_cauchy_chunk(v, lam, a_c, b_c))
        else:
            pieces.append(checkpoint(_cauchy_chunk, v, lam, a_c, b_c, use_reentrant=False))
    return torch.cat(pieces, dim=-1)  # (V, H, F)
