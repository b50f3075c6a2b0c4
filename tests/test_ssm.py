"""The S4 layer (hf_s4dm/ssm): kernels against their recurrences, causality, masking, stability, optimizer groups."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from hf_s4dm.models.s4dm.ssm import S4Block, S4DKernel, S4DPLRKernel, S4Layer, ssm_parameter_groups
from hf_s4dm.models.s4dm.ssm.ssm_cauchy import cauchy_conj
from hf_s4dm.models.s4dm.ssm.ssm_init import hippo_legs, nplr_legs

MODES = [("dplr", "legs"), ("diag", "legs"), ("diag", "lin"), ("diag", "inv")]
SSM_NAMES = {"log_dt", "log_A_real", "A_imag", "B", "P"}


@pytest.fixture(autouse=True)
def one_thread():
    # Token-by-token recurrences run thousands of tiny ops; on the shared 2-core machine a second OpenMP thread
    # that is descheduled makes each tiny float32 op wait a whole time slice (GELU: ~15 ms instead of ~10 us).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def run_steps(module: nn.Module, u: torch.Tensor) -> torch.Tensor:
    """Feed u (B, L, H) through module.step token by token; returns (B, L, H)."""
    module.setup_step()
    state = module.default_state(u.shape[0], u.device)
    ys = []
    for t in range(u.shape[1]):
        y, state = module.step(u[:, t], state)  # (B, H)
        ys.append(y)
    return torch.stack(ys, dim=1)  # (B, L, H)


@pytest.mark.parametrize("L", [1024, 8192])
@pytest.mark.parametrize("mode,init", MODES[:2])
def test_layer_convolution_equals_recurrence(mode: str, init: str, L: int) -> None:
    torch.manual_seed(0)
    layer = S4Layer(8, d_state=64, mode=mode, init=init, l_max=L)
    u = torch.randn(1, L, 8)
    with torch.no_grad():
        y_conv = layer(u)  # (1, L, 8)
    y_rec = run_steps(layer, u)
    assert y_conv.abs().max() > 1.0  # the comparison is between non-trivial outputs
    assert (y_conv - y_rec).abs().max().item() <= 1e-4


@pytest.mark.parametrize("L,prenorm", [(1024, True), (8192, False)])
@pytest.mark.parametrize("mode,init", MODES[:2])
def test_block_convolution_equals_recurrence(mode: str, init: str, L: int, prenorm: bool) -> None:
    torch.manual_seed(1)
    block = S4Block(8, d_state=64, mode=mode, init=init, prenorm=prenorm, l_max=L).eval()
    x = torch.randn(1, L, 8)
    with torch.no_grad():
        y_conv = block(x)  # (1, L, 8)
    y_rec = run_steps(block, x)
    assert (y_conv - y_rec).abs().max().item() <= 1e-4


@pytest.mark.parametrize("mode,init", MODES)
def test_kernel_is_impulse_response_of_recurrence(mode: str, init: str) -> None:
    torch.manual_seed(2)
    L = 512
    layer = S4Layer(4, d_state=32, mode=mode, init=init, l_max=L)
    impulse = torch.zeros(1, L, 4)
    impulse[:, 0] = 1.0
    response = run_steps(layer, impulse)[0].T  # (H, L)
    response[:, 0] -= layer.D.detach()  # the skip term D u_t acts at t = 0 only
    with torch.no_grad():
        K = layer.kernel(L)  # (H, L)
    assert K.shape == (4, L) and K.dtype == torch.float32
    assert K.abs().max() > 1e-2
    assert (K - response).abs().max().item() <= 1e-5 * max(1.0, K.abs().max().item())


def test_dplr_kernel_is_a_prefix_of_the_l_max_kernel() -> None:
    torch.manual_seed(3)
    kernel = S4DPLRKernel(4, d_state=32, l_max=1000)
    with torch.no_grad():
        assert torch.allclose(kernel(1000)[:, :333], kernel(333), atol=0, rtol=0)


def test_nplr_of_legs_reconstructs_hippo() -> None:
    N = 16
    A, B = hippo_legs(N)
    Lam, P, Bt, V = nplr_legs(N)
    Vf = torch.cat([V, V.conj()], dim=1)  # (N, N) unitary
    Lf, Pf, Bf = (torch.cat([z, z.conj()]) for z in (Lam, P, Bt))
    A_rec = Vf @ (torch.diag(Lf) - Pf[:, None] * Pf.conj()[None, :]) @ Vf.conj().T
    assert torch.allclose(Vf.conj().T @ Vf, torch.eye(N, dtype=Vf.dtype), atol=1e-10)
    assert torch.allclose(A_rec.real, A, atol=1e-9) and A_rec.imag.abs().max() < 1e-9
    assert torch.allclose((Vf @ Bf).real, B, atol=1e-9)
    assert torch.allclose(Lam.real, torch.full_like(Lam.real, -0.5))


@pytest.mark.parametrize("mode,init", MODES[:2])
def test_causality(mode: str, init: str) -> None:
    torch.manual_seed(4)
    L, k = 300, 157
    layer = S4Layer(6, d_state=32, mode=mode, init=init, l_max=L)
    u = torch.randn(2, L, 6)
    v = u.clone()
    v[:, k] += 5.0
    # The recurrence is causal bit for bit.
    y_u, y_v = run_steps(layer, u), run_steps(layer, v)
    assert torch.equal(y_u[:, :k], y_v[:, :k])
    assert not torch.equal(y_u[:, k], y_v[:, k])
    # The FFT convolution mixes every input into every output at rounding level (1e-7), never more: the past
    # moves by less than a millionth of the change at and after k.
    with torch.no_grad():
        d = (layer(v) - layer(u)).abs()  # (2, L, 6)
    assert d[:, k:].max() > 0.1
    assert d[:, :k].max() <= 1e-6 * d[:, k:].max()


def test_causality_check_catches_a_layer_that_sees_the_future() -> None:
    """The check above can fail: the same layer run backwards in time (output t reads inputs t..L) is caught."""
    torch.manual_seed(5)
    L, k = 300, 157
    layer = S4Layer(6, d_state=32, mode="diag")

    def backwards(u: torch.Tensor) -> torch.Tensor:
        return layer(u.flip(1)).flip(1)

    u = torch.randn(2, L, 6)
    v = u.clone()
    v[:, k] += 5.0
    with torch.no_grad():
        d = (backwards(v) - backwards(u)).abs()
    assert d[:, :k].max() > 1e-3 * d[:, k:].max()
    assert not hasattr(layer, "bidirectional")  # the backward kernel is gone: S4Layer is causal only


@pytest.mark.parametrize("d_state", [64, 256])
@pytest.mark.parametrize("mode", ["dplr", "diag"])
def test_long_kernels_stay_finite(mode: str, d_state: int) -> None:
    torch.manual_seed(6)
    L = 16384
    layer = S4Layer(4, d_state=d_state, mode=mode, l_max=L)
    with torch.no_grad():
        K = layer.kernel(L)  # (4, L)
        y = layer(torch.randn(1, L, 4))  # (1, L, 4)
    assert torch.isfinite(K).all() and torch.isfinite(y).all()
    assert K.abs().max() < 1e3 and y.abs().max() < 1e4


@pytest.mark.parametrize("mode,init", MODES[:2])
def test_left_padding_is_masked_out(mode: str, init: str) -> None:
    torch.manual_seed(7)
    L, pad = 200, 37
    block = S4Block(8, d_state=32, mode=mode, init=init, l_max=L + pad).eval()
    x = torch.randn(2, L, 8)
    garbage = 10 * torch.randn(2, pad, 8)  # whatever sits in padded slots must not matter
    x_padded = torch.cat([garbage, x], dim=1)  # (2, pad + L, 8)
    mask = torch.cat([torch.zeros(2, pad), torch.ones(2, L)], dim=1)  # (2, pad + L)
    with torch.no_grad():
        y = block(x)
        y_padded = block(x_padded, mask=mask)
        y_unmasked = block(x_padded)
    assert (y_padded[:, pad:] - y).abs().max().item() <= 1e-5
    assert (y_unmasked[:, pad:] - y).abs().max().item() > 1e-2  # without the mask the padding does leak


def test_parameter_groups() -> None:
    torch.manual_seed(8)
    model = nn.ModuleDict(
        {
            "embed": nn.Embedding(10, 8),
            "dplr": S4Block(8, d_state=16, mode="dplr", l_max=64),  # SSM lr 1e-3 (default)
            "diag": S4Block(8, d_state=16, mode="diag", init="lin", lr=5e-4),
            "head": nn.Linear(8, 3),
        }
    )
    model["head"].bias.requires_grad_(False)  # frozen: in no group
    marked_lr = {"dplr": 1e-3, "diag": 5e-4}
    for lr in (6.1e-4, 1e-2):
        groups = ssm_parameter_groups(model, lr=lr, weight_decay=0.1)
        names = {id(p): n for n, p in model.named_parameters() if p.requires_grad}
        ids = [id(p) for g in groups for p in g["params"]]
        assert sorted(ids) == sorted(names) and len(ids) == len(set(ids))  # every trainable one exactly once
        for g in groups:
            group_names = [names[id(p)] for p in g["params"]]
            if any(n.split(".")[-1] in SSM_NAMES for n in group_names):
                assert all(n.split(".")[-1] in SSM_NAMES for n in group_names), group_names
                assert g["weight_decay"] == 0.0 and g["lr"] <= 1e-3
                assert all(g["lr"] == min(lr, marked_lr[n.split(".")[0]]) for n in group_names)
            elif g["weight_decay"] > 0:
                assert g["lr"] == lr and "head.weight" in group_names and "dplr.layer.kernel.C" in group_names
                assert not any(
                    n.endswith("bias") or "norm" in n or n.startswith("embed") for n in group_names
                )
            else:
                assert set(group_names) >= {"embed.weight", "dplr.norm.weight", "diag.output_linear.bias"}
        ssm_count = sum(n.split(".")[-1] in SSM_NAMES for n in names.values())
        assert ssm_count == 9  # dplr: log_dt, log_A_real, A_imag, P, B; diag: the same less P
    torch.optim.AdamW(ssm_parameter_groups(model, lr=1e-2, weight_decay=0.1))  # torch accepts the groups


def test_parameter_groups_survive_replaced_parameters() -> None:
    # Loaders (meta-device init, from_pretrained) may swap parameter objects, dropping attributes set on them.
    block = S4Block(8, d_state=16, mode="dplr", l_max=64)
    for module in block.modules():
        for name, p in list(module.named_parameters(recurse=False)):
            setattr(module, name, nn.Parameter(p.detach().clone()))
    groups = ssm_parameter_groups(block, lr=1e-2, weight_decay=0.1)
    ssm = [g for g in groups if g["lr"] == 1e-3]
    assert len(ssm) == 1 and len(ssm[0]["params"]) == 5 and ssm[0]["weight_decay"] == 0.0


@pytest.mark.parametrize("mode,init", MODES[:2])
def test_gradients_reach_every_parameter(mode: str, init: str) -> None:
    torch.manual_seed(9)
    block = S4Block(8, d_state=16, mode=mode, init=init, dropout=0.0, l_max=128)
    x = torch.randn(2, 100, 8)
    block(x, mask=torch.ones(2, 100)).square().mean().backward()
    for name, p in block.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all() and p.grad.abs().max() > 0, name


def test_chunked_cauchy_equals_one_chunk_with_gradients() -> None:
    torch.manual_seed(10)
    v = torch.randn(4, 3, 8, dtype=torch.complex64, requires_grad=True)
    lam = torch.complex(-torch.rand(3, 8), torch.randn(3, 8)).requires_grad_(True)
    a = torch.randn(3, 50, dtype=torch.complex64)
    b = torch.randn(50, dtype=torch.complex64)
    whole = cauchy_conj(v, lam, a, b)
    chunked = cauchy_conj(v, lam, a, b, max_elements=3 * 16 * 7)  # 8 chunks of 7 frequencies
    assert torch.allclose(whole, chunked, atol=1e-5)
    g_whole = torch.autograd.grad(whole.abs().sum(), (v, lam))
    g_chunked = torch.autograd.grad(chunked.abs().sum(), (v, lam))
    for g1, g2 in zip(g_whole, g_chunked):
        assert torch.allclose(g1, g2, atol=1e-4)


def test_cauchy_backward_by_hand_matches_autograd_of_the_plain_sum() -> None:
    """The hand-written backward of the Cauchy sum against autograd through the plain broadcast formula."""
    torch.manual_seed(12)
    v = torch.randn(4, 3, 8, dtype=torch.complex128, requires_grad=True)
    lam = torch.complex(-torch.rand(3, 8, dtype=torch.float64) - 0.1, torch.randn(3, 8, dtype=torch.float64))
    lam.requires_grad_(True)
    a = torch.randn(3, 11, dtype=torch.complex128, requires_grad=True)
    b = torch.randn(11, dtype=torch.complex128)
    assert torch.autograd.gradcheck(lambda v, lam, a: cauchy_conj(v, lam, a, b), (v, lam, a))
    lam2, v2 = torch.cat([lam, lam.conj()], -1), torch.cat([v, v.conj()], -1)
    plain = torch.einsum(
        "vhn,hnf->vhf", v2, (a[:, None, :] - b[None, None, :] * lam2[:, :, None]).reciprocal()
    )
    fast = cauchy_conj(v, lam, a, b)
    assert torch.allclose(fast, plain, atol=1e-12)
    w = torch.randn_like(plain)
    g_plain = torch.autograd.grad((plain * w).real.sum(), (v, lam, a))
    g_fast = torch.autograd.grad((fast * w).real.sum(), (v, lam, a))
    for name, g1, g2 in zip(("v", "lam", "a"), g_plain, g_fast):
        assert torch.allclose(g1, g2, atol=1e-10), name


@pytest.mark.parametrize("mode,init", MODES[:2])
def test_step_follows_parameter_updates(mode: str, init: str) -> None:
    torch.manual_seed(11)
    layer = S4Layer(4, d_state=16, mode=mode, init=init, l_max=64)
    u = torch.randn(1, 64, 4)
    layer.setup_step()
    optimizer = torch.optim.SGD(layer.parameters(), lr=0.05)
    layer(u).square().sum().backward()
    optimizer.step()  # parameters change in place after setup_step
    state, ys = layer.default_state(1, "cpu"), []
    for t in range(64):  # no setup_step() here: step must notice the new parameters itself
        y, state = layer.step(u[:, t], state)
        ys.append(y)
    y_rec = torch.stack(ys, dim=1)  # (1, 64, 4)
    with torch.no_grad():
        y_conv = layer(u)
    assert (y_rec - y_conv).abs().max().item() <= 1e-4


def test_dplr_refuses_lengths_beyond_l_max() -> None:
    layer = S4Layer(4, d_state=16, mode="dplr", l_max=64)
    with pytest.raises(ValueError, match="l_max=64"):
        layer(torch.randn(1, 65, 4))
    S4Layer(4, d_state=16, mode="diag", l_max=64)(torch.randn(1, 65, 4))  # diag has no such bound


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"mode": "zoh"}, "mode"),
        ({"mode": "dplr", "init": "lin"}, "init"),
        ({"d_state": 15}, "even"),
        ({"dt_min": 0.2}, "dt_min"),
        ({"lr": 0.0}, "lr"),
    ],
)
def test_bad_arguments_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        S4Layer(4, **kwargs)


def test_bad_shapes_raise() -> None:
    block = S4Block(4, d_state=16, mode="diag")
    with pytest.raises(ValueError, match="d_model=4"):
        block(torch.randn(2, 10, 5))
    with pytest.raises(ValueError, match="mask"):
        block(torch.randn(2, 10, 4), mask=torch.ones(2, 9))
    with pytest.raises(ValueError, match="state"):
        block.layer.step(torch.randn(2, 4), torch.zeros(3, 4, 8, dtype=torch.complex128))


@pytest.mark.parametrize("mode", ["dplr", "diag"])
def test_builds_on_the_meta_device(mode: str) -> None:
    # from_pretrained builds models on the meta device before loading weights.
    with torch.device("meta"):
        block = S4Block(8, d_state=16, mode=mode, l_max=64)
    assert all(p.device.type == "meta" for p in block.parameters())


def test_kernel_classes_shapes() -> None:
    torch.manual_seed(12)
    with torch.no_grad():
        assert S4DKernel(5, d_state=8, init="inv")(33).shape == (5, 33)
        assert S4DPLRKernel(5, d_state=8, l_max=33)(33).shape == (5, 33)


def test_dplr_setup_with_large_state_and_two_threads() -> None:
    # No batched LU in setup_step: threaded LAPACK getrf fails for N > 128 on this CPU build (oneMKL DLASWP).
    torch.manual_seed(13)
    torch.set_num_threads(2)
    layer = S4Layer(2, d_state=256, mode="dplr", l_max=256)
    u = torch.randn(1, 256, 2)
    with torch.no_grad():
        y_conv = layer(u)
    assert (y_conv - run_steps(layer, u)).abs().max().item() <= 1e-4


@pytest.mark.parametrize("mode,init", MODES[:2])
def test_a_run_of_tokens_equals_single_token_steps(mode: str, init: str) -> None:
    """`step` on c consecutive tokens (the closed form: powers of the transition, low rank for dplr) gives the
    outputs and state of c one-token steps, for c = 1..4 and for the last-token-only readout."""
    torch.manual_seed(14)
    layer = S4Layer(6, d_state=32, mode=mode, init=init, l_max=256)
    u = torch.randn(3, 40, 6)
    state = layer.default_state(3) + torch.randn(6, 3, 16, dtype=torch.complex128)  # a non-trivial start
    ys, ref = [], state
    for t in range(40):
        y, ref = layer.step(u[:, t], ref)
        ys.append(y)
    y_ref = torch.stack(ys, dim=1)  # (3, 40, 6)
    for c in (1, 2, 3, 4):
        s, outs, lasts = state, [], []
        for start in range(0, 40, c):
            run = u[:, start : start + c]
            _, s_last = layer._step(run, s, last_only=True)
            y, s_next = layer.step(run, s)
            assert torch.equal(torch.view_as_real(s_last), torch.view_as_real(s_next))
            lasts.append(layer._step(run, s, last_only=True)[0])
            outs.append(y)
            s = s_next
        assert (torch.cat(outs, dim=1) - y_ref).abs().max().item() <= 1e-5
        last_ref = y_ref[:, [min(start + c, 40) - 1 for start in range(0, 40, c)]]
        assert (torch.cat(lasts, dim=1) - last_ref).abs().max().item() <= 1e-5
        assert (s - ref).abs().max().item() <= 1e-10 * max(1.0, ref.abs().max().item())


@pytest.mark.parametrize("mode,init", MODES[:2])
def test_a_rollout_start_rebuilds_the_step_only_after_a_change(mode: str, init: str) -> None:
    """`default_state` compares the parameters' values with those the step matrices were built from: unchanged
    weights keep them (the dplr discretisation costs ~1 s a layer at H = 128), a `.data` write, which no
    version counter sees, rebuilds them."""
    torch.manual_seed(15)
    layer = S4Layer(4, d_state=16, mode=mode, init=init, l_max=64)
    layer.default_state(1)
    built = layer.kernel._step.tensors
    layer.default_state(1)
    assert layer.kernel._step.tensors is built
    version = layer.kernel.log_dt._version
    layer.kernel.log_dt.data[0] += 1e-3
    assert layer.kernel.log_dt._version == version  # invisible to the signature
    layer.default_state(1)
    assert layer.kernel._step.tensors is not built
    u = torch.randn(1, 64, 4)
    with torch.no_grad():
        assert (run_steps(layer, u) - layer(u)).abs().max().item() <= 1e-4
