"""Nothing lost, nothing silently wrong (issue 21): bad inputs, bad arguments, crashes, concurrent runs.

Each test reproduces one way a user's work or results were lost or silently wrong, against the real parts
(simulators, Minari datasets written by Minari, examples/train.py and the Trainer, safetensors checkpoints).
"""

from __future__ import annotations

import pytest
import torch

import hf_s4dm
from hf_s4dm import S4DecisionConfig, S4DecisionModel

# ------------------------------------------------------------------ the model: clear errors, float64 step


def _s4dm(**kw) -> S4DecisionModel:
    cfg = dict(state_dim=3, act_dim=2, hidden_size=16, n_layer=2, d_state=8, max_ep_len=50, max_length=20)
    return S4DecisionModel(S4DecisionConfig(**{**cfg, **kw})).eval()


def _inputs(B=2, L=5, dtype=torch.float32, timesteps=None):
    g = torch.Generator().manual_seed(0)
    return dict(
        states=torch.randn(B, L, 3, generator=g).to(dtype),
        actions=torch.randn(B, L, 2, generator=g).to(dtype),
        rewards=torch.zeros(B, L, 1, dtype=dtype),
        returns_to_go=torch.randn(B, L, 1, generator=g).to(dtype),
        timesteps=torch.arange(L).repeat(B, 1) if timesteps is None else timesteps,
        attention_mask=torch.ones(B, L, dtype=torch.long),
    )


def _rollout(model, x, T):
    """step over the first T steps of x; the actions of every step (B, T, act_dim)."""
    cache, out = None, []
    for t in range(T):
        a, cache = model.step(
            x["states"][:, t], x["returns_to_go"][:, t], x["timesteps"][:, t],
            prev_actions=None if t == 0 else x["actions"][:, t - 1], cache=cache,
        )  # fmt: skip
        out.append(a)
    return torch.stack(out, dim=1)


@pytest.mark.parametrize("mode", ["dplr", "diag"])
def test_step_works_in_float64_like_forward(mode):
    model = _s4dm(mode=mode, init="legs").double()
    x = _inputs(dtype=torch.float64)
    with torch.no_grad():
        full = model(**x).action_preds  # (B, L, act_dim) float64
    stepped = _rollout(model, x, 5)
    assert stepped.dtype == torch.float64
    torch.testing.assert_close(stepped, full, rtol=0, atol=1e-6)  # forward convolves in float32


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_weights_are_refused_with_a_message(dtype):
    model = _s4dm().to(dtype)
    x = _inputs(dtype=dtype)
    for call in (lambda: model(**x), lambda: model.step(x["states"][:, 0], x["returns_to_go"][:, 0],
                                                        x["timesteps"][:, 0])):  # fmt: skip
        with pytest.raises(ValueError, match=r"weights are torch\.(bfloat16|float16).*float32 or float64.*autocast"):
            call()


def test_autocast_bf16_runs_forward_and_step():
    """The mixed-precision route the refusal points to: float32 weights under torch.autocast."""
    model = _s4dm()
    x = _inputs()
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        full = model(**x).action_preds
        stepped = _rollout(model, x, 3)
    torch.testing.assert_close(stepped.float(), full[:, :3].float(), rtol=0, atol=2e-2)


@pytest.mark.parametrize(
    "case, match",
    [
        ("float64 inputs", r"forward: states is torch\.float64 but the model's weights are torch\.float32"),
        ("timesteps too large", r"timesteps must lie in \[0, max_ep_len=50\), got values in \[50, 50\]"),
        ("negative timesteps", r"timesteps must lie in \[0, max_ep_len=50\), got values in \[-1, -1\]"),
        ("float timesteps", r"timesteps must be integers"),
        ("batch 0", r"empty input \(batch B=0, length L=5\)"),
    ],
)
def test_forward_bad_inputs_name_the_bound(case, match):
    model = _s4dm()
    x = {
        "float64 inputs": lambda: _inputs(dtype=torch.float64),
        "timesteps too large": lambda: _inputs(timesteps=torch.full((2, 5), 50)),
        "negative timesteps": lambda: _inputs(timesteps=torch.full((2, 5), -1)),
        "float timesteps": lambda: _inputs(timesteps=torch.zeros(2, 5)),
        "batch 0": lambda: _inputs(B=0),
    }[case]()
    with pytest.raises(ValueError, match=match):
        model(**x)


def test_step_bad_inputs_name_the_bound():
    model = _s4dm()
    s, r = torch.randn(2, 3), torch.randn(2, 1)
    with pytest.raises(ValueError, match=r"step: timesteps must lie in \[0, max_ep_len=50\), got values in \[0, 50\]"):
        model.step(s, r, torch.tensor([0, 50]))
    with pytest.raises(ValueError, match=r"step: empty batch \(B=0\)"):
        model.step(torch.randn(0, 3), torch.randn(0, 1), torch.zeros(0, dtype=torch.long))
    with pytest.raises(ValueError, match=r"step: states is torch\.float64"):
        model.step(s.double(), r, torch.zeros(2, dtype=torch.long))


@pytest.mark.parametrize("model_type", ["s4dm", "bc"])
def test_step_batch_size_change_is_a_clear_error(model_type):
    if model_type == "s4dm":
        model = _s4dm()
    else:
        model = hf_s4dm.BehaviorCloningModel(hf_s4dm.BehaviorCloningConfig(state_dim=3, act_dim=2, hidden_size=8))
    a, cache = model.step(torch.randn(2, 3), torch.randn(2, 1), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match=r"cache holds 2 rollouts but this call has B=3.*cache=None"):
        model.step(torch.randn(3, 3), torch.randn(3, 1), torch.ones(3, dtype=torch.long),
                   prev_actions=torch.zeros(3, 2), cache=cache)  # fmt: skip
