"""The Cauchy kernel of S4: resolvent sums of a diagonal matrix at many points, in bounded-memory chunks."""

from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

# Bound on the complex elements of one chunk of the Cauchy matrix (about 128 MiB in complex64).
MAX_CHUNK_ELEMENTS = 2**24


def _cauchy_chunk(v: torch.Tensor, lam: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    R = (a[:, None, :] - b[None, None, :] * lam[:, :, None]).reciprocal()  # (H, N, Fc)
    return torch.einsum("vhn,hnf->vhf", v, R)  # (V, H, Fc)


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
