"""S4DecisionModel.step compiled by torch.compile (Inductor) against the same step run eagerly, and the compile
behaviour: once per batch size, never again as t grows, an eager fallback that says why.

The rest of the suite runs the step eagerly (tests/conftest.py sets HF_S4DM_COMPILE=0): compiling costs seconds
per model shape and batch size. Every test here builds its model from `SHAPE`, so the compiled graphs (one per
mode, layout and batch size) are made once and reused by the tests that follow.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch._dynamo.utils import counters

import hf_s4dm.models.s4dm.modeling_s4dm as modeling
from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.models.s4dm.ssm.ssm_compile import AOTI_ENV_VAR, ENV_VAR, CompiledFunction, _why_eager

MODES = [("dplr", "legs"), ("diag", "lin")]
# Hopper-v5's sizes; one timestep table for every test (its shape is part of the graph's signature)
SHAPE = dict(state_dim=11, act_dim=3, hidden_size=16, n_layer=2, d_state=16, max_ep_len=8192)


_CANNOT_COMPILE = _why_eager("cpu")
needs_compiler = pytest.mark.skipif(
    _CANNOT_COMPILE is not None, reason=f"torch.compile cannot run here: {_CANNOT_COMPILE}"
)


@pytest.fixture
def compile_on(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "1")


def model_for(mode: str, init: str, layout: str, max_length: int = 1024) -> S4DecisionModel:
    torch.manual_seed(0)
    cfg = S4DecisionConfig(mode=mode, init=init, token_layout=layout, max_length=max_length, **SHAPE)
    return S4DecisionModel(cfg).eval()


def rollout(model: S4DecisionModel, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """`step` over every step of `batch` (teacher-forced actions) -> action_preds (B, L, act_dim)."""
    cache, preds = None, []
    for t in range(batch["states"].shape[1]):
        a, cache = model.step(
            batch["states"][:, t],
            batch["returns_to_go"][:, t],
            batch["timesteps"][:, t],
            prev_actions=None if t == 0 else batch["actions"][:, t - 1],
            cache=cache,
        )
        preds.append(a)
    return torch.stack(preds, dim=1)


def random_batch(B: int, L: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "states": torch.randn(B, L, SHAPE["state_dim"], generator=g),
        "actions": torch.rand(B, L, SHAPE["act_dim"], generator=g) * 2 - 1,
        "rewards": torch.zeros(B, L, 1),
        "returns_to_go": torch.randn(B, L, 1, generator=g),
        "timesteps": torch.arange(L).repeat(B, 1),
        "attention_mask": torch.ones(B, L, dtype=torch.long),
    }


def hopper_episode(model: S4DecisionModel, steps: int) -> dict[str, torch.Tensor]:
    """`steps` real Hopper-v5 steps driven by `model.step` (no early termination, so one rollout spans them
    all); returns the inputs it saw and the actions it chose, each (1, steps, ...)."""
    env = gym.make("Hopper-v5", terminate_when_unhealthy=False, max_episode_steps=steps)
    obs, _ = env.reset(seed=0)
    rtg = torch.tensor([[3.6]])
    cache, action = None, None
    rec = {k: [] for k in ("states", "returns_to_go", "timesteps", "actions")}
    for t in range(steps):
        s = torch.as_tensor(obs, dtype=torch.float32)[None]
        timestep = torch.tensor([t])
        action, cache = model.step(s, rtg, timestep, prev_actions=action, cache=cache)
        for k, v in zip(rec, (s, rtg, timestep, action)):
            rec[k].append(v)
        obs, reward, *_ = env.step(action[0].numpy().astype(np.float64))
        rtg = rtg - reward / 1000.0
    env.close()
    return {k: torch.stack(v, dim=1) for k, v in rec.items()}


@needs_compiler
@pytest.mark.parametrize("mode,init", MODES)
def test_compiled_and_eager_steps_act_alike_over_1000_real_hopper_steps(monkeypatch, mode, init):
    """The compiled step drives 1000 Hopper-v5 steps; the eager step, fed the same observations and actions,
    chooses the same actions within 1e-5, and so does one `forward` over the whole episode (within 1e-4)."""
    model = model_for(mode, init, "interleaved")
    monkeypatch.setenv(ENV_VAR, "1")
    graphs = counters["stats"]["unique_graphs"]
    episode = hopper_episode(model, 1000)
    assert counters["stats"]["unique_graphs"] - graphs <= 1  # compiled here, or reused from an earlier test
    compiled = episode["actions"]
    monkeypatch.setenv(ENV_VAR, "0")
    eager = rollout(model, episode)
    assert (compiled - eager).abs().max().item() <= 1e-5
    with torch.no_grad():
        conv = model(**episode, rewards=torch.zeros(1, 1000, 1)).action_preds
    assert (conv - compiled).abs().max().item() <= 1e-4
    assert compiled.std(dim=1).min() > 1e-3  # the policy did act differently along the episode


@needs_compiler
@pytest.mark.parametrize("mode,init", MODES)
@pytest.mark.parametrize("layout,steps", [("interleaved", 2731), ("fused", 8192)])
def test_compiled_step_equals_forward_at_8192_tokens(compile_on, mode, init, layout, steps):
    model = model_for(mode, init, layout, max_length=steps)
    batch = random_batch(1, steps)
    with torch.no_grad():
        conv = model(**batch).action_preds
    rec = rollout(model, batch)
    assert (conv - rec).abs().max().item() <= 1e-4


@needs_compiler
def test_compiles_once_per_batch_size_and_never_as_t_grows(compile_on):
    """One graph per batch size (an AOTInductor package on the CPU, built or loaded from disk), none as t grows,
    and no Dynamo graph on the way (the package is called without it)."""
    model = model_for("diag", "lin", "fused")
    batch = random_batch(3, 60)
    rollout(model, {k: v[:1, :5] for k, v in batch.items()})  # the batch-1 graph exists (here or before)
    builds, graphs = modeling._STEP.builds, counters["stats"]["unique_graphs"]
    rollout(model, {k: v[:1] for k, v in batch.items()})  # a new rollout, t = 0..59
    assert modeling._STEP.builds == builds
    rollout(model, batch)  # batch size 3: one new graph, for all 60 steps
    assert modeling._STEP.builds == builds + 1
    rollout(model, batch)
    assert modeling._STEP.builds == builds + 1
    assert counters["stats"]["unique_graphs"] == graphs


@needs_compiler
def test_the_torch_compile_route_acts_like_the_package(monkeypatch):
    """HF_S4DM_AOTI=0 compiles the step with torch.compile instead: the same actions within 1e-5, and one Dynamo
    graph per batch size that t never adds to."""
    model = model_for("dplr", "legs", "interleaved")
    batch = random_batch(2, 40)
    monkeypatch.setenv(ENV_VAR, "1")
    package = rollout(model, batch)
    monkeypatch.setenv(AOTI_ENV_VAR, "0")
    monkeypatch.setattr(modeling._STEP, "_by_signature", {})
    graphs = counters["stats"]["unique_graphs"]
    dynamo = rollout(model, batch)
    assert counters["stats"]["unique_graphs"] - graphs <= 1  # compiled here, or reused from Dynamo's cache
    assert (package - dynamo).abs().max().item() <= 1e-5
    after = counters["stats"]["unique_graphs"]
    rollout(model, batch)  # a new rollout through the same Dynamo graph
    assert counters["stats"]["unique_graphs"] == after


@needs_compiler
def test_compiled_step_acts_with_the_weights_after_a_fused_adamw_step(compile_on):
    """Fused AdamW does not bump `_version`: the next rollout must still act with the new weights."""
    model = model_for("dplr", "legs", "fused")
    batch = random_batch(1, 30)
    before = rollout(model, batch)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.05, fused=True)
    model(**batch).action_preds.square().sum().backward()
    optimizer.step()
    model.eval()
    with torch.no_grad():
        conv = model(**batch).action_preds
    assert (conv - before).abs().max().item() > 1e-3
    assert (conv - rollout(model, batch)).abs().max().item() <= 1e-4


def test_switched_off_the_step_runs_eagerly_and_says_so_once(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "0")
    monkeypatch.setattr(modeling._STEP, "_said", set())
    model = model_for("diag", "lin", "fused")
    batch = random_batch(1, 8)
    graphs = counters["stats"]["unique_graphs"]
    with pytest.warns(RuntimeWarning, match=f"runs eagerly.*{ENV_VAR}=0"):
        first = rollout(model, batch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = rollout(model, batch)  # said once: no second warning
    assert torch.equal(first, second)
    assert counters["stats"]["unique_graphs"] == graphs  # nothing was compiled


def test_without_a_cpp_compiler_the_step_runs_eagerly(monkeypatch):
    monkeypatch.setenv(ENV_VAR, "1")
    f = CompiledFunction(lambda x: x + 1, "probe")
    x = torch.ones(2)
    with torch._inductor.config.patch({"cpp.cxx": (None, "/nonexistent/g++")}):
        with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
            run = f.specialise(torch.device("cpu"), (x,))
    assert torch.equal(run(x), x + 1)


@needs_compiler
def test_a_function_that_cannot_compile_falls_back_with_the_same_numbers(compile_on):
    def needs_python(x):  # `.item()` in a branch: no single graph (fullgraph=True refuses it)
        return x + 1 if x.sum().item() > 0 else x - 1

    f = CompiledFunction(needs_python, "probe")
    x = torch.ones(3)
    run = f.specialise(torch.device("cpu"), (x,))
    with pytest.warns(RuntimeWarning, match="compiling failed"):
        assert torch.equal(run(x), x + 1)
    assert torch.equal(run(-x), -x - 1)  # eager from now on
    assert f.eager_reason(torch.device("cpu")).startswith("compiling failed")
