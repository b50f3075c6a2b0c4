"""S4DecisionModel through its public API: forward vs step, causality, padding, stability, checkpoints."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
import torch
from transformers import AutoConfig, AutoModel, DecisionTransformerConfig, DecisionTransformerModel

import hf_s4dm  # noqa: F401  (registers the Auto classes)
from hf_s4dm import S4DecisionConfig, S4DecisionModel

MODES = [("dplr", "legs"), ("diag", "lin")]


def small_model(mode="diag", init="lin", layout="interleaved", **kw) -> S4DecisionModel:
    torch.manual_seed(0)
    cfg = dict(state_dim=5, act_dim=2, hidden_size=16, n_layer=2, d_state=16, max_length=512, max_ep_len=4096)
    cfg.update(kw)
    return S4DecisionModel(S4DecisionConfig(mode=mode, init=init, token_layout=layout, **cfg)).eval()


def random_batch(model: S4DecisionModel, B: int, L: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    cfg = model.config
    return {
        "states": torch.randn(B, L, cfg.state_dim, generator=g),
        "actions": torch.rand(B, L, cfg.act_dim, generator=g) * 2 - 1,
        "rewards": torch.randn(B, L, 1, generator=g),
        "returns_to_go": torch.randn(B, L, 1, generator=g),
        "timesteps": torch.arange(L).clamp(max=cfg.max_ep_len - 1).repeat(B, 1),
        "attention_mask": torch.ones(B, L, dtype=torch.long),
    }


def run_steps(model: S4DecisionModel, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Recurrent actions for every step of `batch` (B, L, act_dim)."""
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


@pytest.mark.parametrize("mode,init", MODES)
@pytest.mark.parametrize("layout,steps", [("interleaved", 342), ("fused", 1024), ("interleaved", 2731)])
def test_forward_equals_recurrence(mode, init, layout, steps):
    """1024 and 8192 tokens (interleaved: 3 tokens a step) through the whole model, conv vs recurrence."""
    model = small_model(mode, init, layout, max_length=steps)
    batch = random_batch(model, B=2, L=steps)
    with torch.no_grad():
        conv = model(**batch).action_preds
    rec = run_steps(model, batch)
    assert conv.shape == rec.shape == (2, steps, 2)
    assert (conv - rec).abs().max().item() <= 1e-4


@pytest.mark.parametrize("layout", ["interleaved", "fused"])
def test_without_embedding_layer_norm_forward_equals_recurrence_and_roundtrips(tmp_path, layout):
    """embed_layer_norm=False with post-norm blocks: conv vs recurrence over 600 steps, and the flag survives
    save/load (the loaded model gives the same actions, and differs from one with the layer norm)."""
    model = small_model("diag", "inv", layout, max_length=600, embed_layer_norm=False, prenorm=False)
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in (model.embed_ln, model.final_ln))
    batch = random_batch(model, B=2, L=600)
    with torch.no_grad():
        conv = model(**batch).action_preds
    assert (conv - run_steps(model, batch)).abs().max().item() <= 1e-4
    model.save_pretrained(tmp_path)
    loaded = AutoModel.from_pretrained(tmp_path).eval()
    assert loaded.config.embed_layer_norm is False
    with torch.no_grad():
        assert torch.equal(loaded(**batch).action_preds, conv)
        with_ln = small_model("diag", "inv", layout, max_length=600, prenorm=False)
        assert (with_ln(**batch).action_preds - conv).abs().max().item() > 1e-3


@pytest.mark.parametrize("layout", ["interleaved", "fused"])
def test_step_reproduces_forward_on_a_real_episode(layout):
    """200 real HalfCheetah-v5 steps chosen by `step`; one forward over the recorded episode gives the same actions."""
    env = gym.make("HalfCheetah-v5")
    sd, ad = env.observation_space.shape[0], env.action_space.shape[0]
    model = small_model("dplr", "legs", layout, state_dim=sd, act_dim=ad, max_length=256)
    obs, _ = env.reset(seed=0)
    rtg = torch.tensor([[6.0]])
    cache, action = None, None
    rec = {k: [] for k in ("states", "actions", "rewards", "returns_to_go", "timesteps", "step_actions")}
    for t in range(200):
        s = torch.as_tensor(obs, dtype=torch.float32)[None]
        action, cache = model.step(s, rtg, torch.tensor([t]), prev_actions=action, cache=cache)
        obs, reward, *_ = env.step(action[0].numpy().astype(np.float64))
        for k, v in (
            ("states", s),
            ("actions", action),
            ("returns_to_go", rtg),
            ("timesteps", torch.tensor([t])),
        ):
            rec[k].append(v)
        rec["rewards"].append(torch.tensor([[reward]], dtype=torch.float32))
        rtg = rtg - reward / 1000.0
    env.close()
    batch = {k: torch.stack(v, dim=1) for k, v in rec.items() if k != "step_actions"}
    with torch.no_grad():
        out = model(**batch)
    assert (out.action_preds - batch["actions"]).abs().max().item() <= 1e-4


@pytest.mark.parametrize("mode,init", MODES)
@pytest.mark.parametrize("layout", ["interleaved", "fused"])
def test_causality(mode, init, layout):
    """Changing step k changes nothing before k. FFT convolution mixes rounding noise across the sequence, so
    forward is held to float32 rounding (1e-6); the recurrence is held to bit-identity."""
    model = small_model(mode, init, layout)
    L, k = 64, 40
    a = random_batch(model, B=2, L=L)
    b = {key: v.clone() for key, v in a.items()}
    b["states"][:, k:] += 3.0
    b["returns_to_go"][:, k:] -= 2.0
    b["actions"][:, k - 1 if layout == "fused" else k :] *= -1  # fused: a_{k-1} enters step k's token
    with torch.no_grad():
        out_a, out_b = model(**a), model(**b)
    for field in ("action_preds", "state_preds", "return_preds"):
        before = (getattr(out_a, field)[:, :k] - getattr(out_b, field)[:, :k]).abs().max().item()
        assert before <= 1e-6, field
    assert (
        out_a.action_preds[:, k:] - out_b.action_preds[:, k:]
    ).abs().max().item() > 1e-3  # the change is seen
    assert torch.equal(run_steps(model, a)[:, :k], run_steps(model, b)[:, :k])


@pytest.mark.parametrize("mode,init", MODES)
@pytest.mark.parametrize("layout", ["interleaved", "fused"])
@pytest.mark.parametrize("side", ["left", "right"])
def test_padding_never_reaches_real_steps(mode, init, layout, side):
    model = small_model(mode, init, layout)
    L = 30
    batch = random_batch(model, B=2, L=L)
    with torch.no_grad():
        ref = model(**batch)
    for n_pad in (0, 5, 19):
        pad = {
            "states": torch.zeros(2, n_pad, 5),
            "actions": torch.full((2, n_pad, 2), -10.0),  # the DT reference's action padding
            "rewards": torch.zeros(2, n_pad, 1),
            "returns_to_go": torch.full((2, n_pad, 1), 7.0),
            "timesteps": torch.zeros(2, n_pad, dtype=torch.long),
            "attention_mask": torch.zeros(2, n_pad, dtype=torch.long),
        }
        cat = (lambda p, x: torch.cat([p, x], 1)) if side == "left" else (lambda p, x: torch.cat([x, p], 1))
        padded = {k: cat(pad[k], batch[k]) for k in batch}
        with torch.no_grad():
            out = model(**padded)
        real = slice(n_pad, n_pad + L) if side == "left" else slice(0, L)
        for field in ("action_preds", "state_preds", "return_preds"):
            diff = (getattr(out, field)[:, real] - getattr(ref, field)).abs().max().item()
            assert diff <= 1e-5, (field, n_pad)


@pytest.mark.parametrize("d_state", [64, 256])
def test_stable_at_16384_tokens(d_state):
    model = small_model(
        "dplr", "legs", "fused", hidden_size=8, n_layer=1, d_state=d_state, max_length=16384, max_ep_len=16384
    )
    batch = random_batch(model, B=1, L=16384)
    with torch.no_grad():
        out = model(**batch, output_hidden_states=True)
    for h in out.hidden_states:
        assert torch.isfinite(h).all()
    assert torch.isfinite(out.action_preds).all() and torch.isfinite(out.state_preds).all()


def test_matches_decision_transformer_interface():
    """Same argument names, shapes and output fields as transformers.DecisionTransformerModel."""
    dt = DecisionTransformerModel(
        DecisionTransformerConfig(state_dim=5, act_dim=2, hidden_size=16, n_layer=1, n_head=1)
    ).eval()
    s4 = small_model()
    batch = random_batch(s4, B=3, L=7)
    with torch.no_grad():
        o_dt, o_s4 = dt(**batch), s4(**batch)
    for field in ("state_preds", "action_preds", "return_preds", "last_hidden_state"):
        assert getattr(o_dt, field).shape == getattr(o_s4, field).shape, field
    assert o_s4.action_preds.abs().max() <= 1.0  # action_tanh


def three_models():
    """S4DM, transformers' DT and BC of the same sizes."""
    torch.manual_seed(0)
    dt = DecisionTransformerModel(
        DecisionTransformerConfig(state_dim=5, act_dim=2, hidden_size=16, n_layer=1, n_head=1)
    )
    bc = hf_s4dm.BehaviorCloningModel(hf_s4dm.BehaviorCloningConfig(state_dim=5, act_dim=2, hidden_size=16))
    return {"s4dm": small_model(), "dt": dt.eval(), "bc": bc.eval()}


def test_tuple_outputs_share_one_order():
    """return_dict=False: (state_preds, action_preds, return_preds, ...) for all three models, so outputs[1] is
    the action prediction whichever model it is (BC, which predicts neither states nor returns, gives None)."""
    batch = random_batch(small_model(), B=2, L=6)
    for name, model in three_models().items():
        with torch.no_grad():
            named, plain = model(**batch), model(**batch, return_dict=False)
        assert torch.equal(plain[1], named.action_preds), name
        for i, field in ((0, "state_preds"), (2, "return_preds")):
            assert (plain[i] is None and getattr(named, field) is None) or torch.equal(plain[i], getattr(named, field))


def test_the_trainer_does_not_count_items_for_a_loss_the_models_do_not_compute(tmp_path):
    """The loss is DecisionTrainer's action MSE: no model takes num_items_in_batch, so the Trainer must not count
    (nor, under DDP, gather) it for every batch."""
    from transformers import TrainingArguments

    from hf_s4dm.training import DecisionTrainer

    batch = random_batch(small_model(), B=2, L=6) | {"labels": torch.zeros(2, 6, 2)}
    for name, model in three_models().items():
        args = TrainingArguments(output_dir=str(tmp_path / name), report_to="none", use_cpu=True)
        trainer = DecisionTrainer(model=model, args=args)
        _, num_items = trainer.get_batch_samples(iter([batch]), 1, torch.device("cpu"))
        assert num_items is None, name
    assert hf_s4dm.S4DecisionModel.accepts_loss_kwargs is False
    assert hf_s4dm.BehaviorCloningModel.accepts_loss_kwargs is False


def test_bad_inputs_say_what_is_wrong():
    model = small_model()
    batch = random_batch(model, B=2, L=6)
    with pytest.raises(ValueError, match="actions"):
        model(**{**batch, "actions": batch["actions"][:, :5]})
    with pytest.raises(ValueError, match="state_dim"):
        model(**{**batch, "states": torch.randn(2, 6, 4)})
    with pytest.raises(ValueError, match="max_length"):
        model(**random_batch(model, B=1, L=513))
    with pytest.raises(ValueError, match="prev_actions"):
        _, cache = model.step(batch["states"][:, 0], batch["returns_to_go"][:, 0], batch["timesteps"][:, 0])
        model.step(batch["states"][:, 1], batch["returns_to_go"][:, 1], batch["timesteps"][:, 1], cache=cache)


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"hidden_size": 0}, "hidden_size"),
        ({"n_layer": -1}, "n_layer"),
        ({"state_dim": 0}, "state_dim"),
        ({"d_state": 7}, "d_state"),
        ({"mode": "s5"}, "mode"),
        ({"mode": "dplr", "init": "lin"}, "init"),
        ({"dt_min": 0.5, "dt_max": 0.1}, "dt_min"),
        ({"token_layout": "stacked"}, "token_layout"),
        ({"bidirectional": True}, "bidirectional"),
        ({"dropout": 1.5}, "dropout"),
        ({"state_dim": 3, "state_mean": [0.0, 1.0]}, "state_mean"),
        ({"embed_layer_norm": "no"}, "embed_layer_norm"),
    ],
)
def test_bad_config_raises_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"S4DecisionConfig\.{field}="):
        S4DecisionConfig(**kwargs)


def test_seed_preset_is_the_papers_best_grid_point():
    cfg = S4DecisionConfig.seed_preset(state_dim=17, act_dim=6)
    assert (cfg.d_state, cfg.n_layer, cfg.mode, cfg.dropout, cfg.activation) == (256, 16, "dplr", 0.2, "gelu")


@pytest.mark.parametrize("mode,init", MODES)
def test_save_and_auto_model_roundtrip(tmp_path, mode, init):
    model = small_model(mode, init, state_mean=[0.5] * 5, state_std=[2.0] * 5, env_id="Hopper-v5")
    model.save_pretrained(tmp_path)
    assert (tmp_path / "config.json").exists() and (tmp_path / "model.safetensors").exists()
    assert isinstance(AutoConfig.from_pretrained(tmp_path), S4DecisionConfig)
    loaded = AutoModel.from_pretrained(tmp_path).eval()
    assert type(loaded) is S4DecisionModel
    assert loaded.config.state_mean == [0.5] * 5 and loaded.config.env_id == "Hopper-v5"
    sd_a, sd_b = model.state_dict(), loaded.state_dict()
    assert sd_a.keys() == sd_b.keys()
    for k in sd_a:
        assert torch.equal(sd_a[k], sd_b[k]), k
    batch = random_batch(model, B=2, L=20)
    with torch.no_grad():
        assert torch.equal(model(**batch).action_preds, loaded(**batch).action_preds)
    assert torch.equal(run_steps(model, batch), run_steps(loaded, batch))


def test_trust_remote_code_without_hf_s4dm(tmp_path):
    """A saved checkpoint loads in a process where `import hf_s4dm` fails."""
    model = small_model("dplr", "legs")
    model.save_pretrained(tmp_path / "ckpt")
    batch = random_batch(model, B=1, L=12)
    with torch.no_grad():
        expected = model(**batch).action_preds
    torch.save(batch, tmp_path / "batch.pt")
    torch.save(expected, tmp_path / "expected.pt")
    script = textwrap.dedent(
        f"""
        import importlib.abc, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name == "hf_s4dm" or name.startswith("hf_s4dm."):
                    raise ImportError("hf_s4dm is blocked in this process")
        sys.meta_path.insert(0, Block())
        try:
            import hf_s4dm
            raise SystemExit("hf_s4dm should not be importable here")
        except ImportError:
            pass
        import torch
        from transformers import AutoModel
        model = AutoModel.from_pretrained({str(tmp_path / "ckpt")!r}, trust_remote_code=True).eval()
        assert "hf_s4dm" not in type(model).__module__, type(model).__module__
        batch = torch.load({str(tmp_path / "batch.pt")!r})
        with torch.no_grad():
            got = model(**batch).action_preds
        diff = (got - torch.load({str(tmp_path / "expected.pt")!r})).abs().max().item()
        print("REMOTE_DIFF", diff, type(model).__name__)
        """
    )
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_MODULES_CACHE=str(tmp_path / "modules"))
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("REMOTE_DIFF")][0]
    _, diff, name = line.split()
    assert float(diff) == 0.0 and name == "S4DecisionModel"
    auto_map = json.loads((tmp_path / "ckpt" / "config.json").read_text())["auto_map"]
    assert auto_map["AutoModel"] == "modeling_s4dm.S4DecisionModel"


def test_parameter_count_script_prints_the_three_models(capsys):
    """benchmarks/param_counts.py prints the seed preset, a DT-sized S4DM and DecisionTransformerModel."""
    from benchmarks import param_counts

    param_counts.main([])
    stdout = capsys.readouterr().out
    dt = DecisionTransformerModel(
        DecisionTransformerConfig(
            state_dim=17, act_dim=6, hidden_size=128, n_layer=3, n_head=1, max_ep_len=4096
        )
    )
    s4 = S4DecisionModel(S4DecisionConfig(state_dim=17, act_dim=6, hidden_size=128, n_layer=3))
    assert f"{sum(p.numel() for p in dt.parameters()):,}" in stdout
    assert f"{sum(p.numel() for p in s4.parameters()):,}" in stdout


def _change_weights(model: S4DecisionModel, how: str, batch: dict[str, torch.Tensor]) -> None:
    """Change every parameter of `model` in place, the way `how` does it in real use."""
    if how in ("sgd", "adamw_fused"):  # the Trainer's default in transformers 5 is fused AdamW
        model.train()
        optimizer = (
            torch.optim.SGD(model.parameters(), lr=0.5)
            if how == "sgd"
            else torch.optim.AdamW(model.parameters(), lr=0.05, fused=True)
        )
        model(**batch).action_preds.square().sum().backward()
        optimizer.step()
        model.eval()
        return
    torch.manual_seed(1)
    other = S4DecisionModel(model.config).eval()  # the same architecture, other weights
    if how == "load_state_dict":
        model.load_state_dict(other.state_dict())
    else:  # writes through .data: no version counter sees them
        with torch.no_grad():
            for p, q in zip(model.parameters(), other.parameters()):
                p.data.copy_(q.data)


@pytest.mark.parametrize("mode,init", MODES)
@pytest.mark.parametrize("how", ["sgd", "adamw_fused", "load_state_dict", "param_data_copy"])
def test_step_follows_every_weight_change(mode, init, how):
    """`step` caches the fused a/R/s embedding and each layer's closed forms. After the parameters change in
    place, by any route (fused AdamW and `.data` writes leave `_version` alone), the next rollout must act with
    the new weights and still reproduce `forward`."""
    model = small_model(mode, init)
    batch = random_batch(model, B=2, L=30)
    before = run_steps(model, batch)  # fills the caches
    _change_weights(model, how, batch)
    with torch.no_grad():
        conv = model(**batch).action_preds
    after = run_steps(model, batch)
    assert (conv - before).abs().max().item() > 1e-3  # the change did change the policy
    assert (conv - after).abs().max().item() <= 1e-4


def test_the_stock_dt_config_loads_without_token_id_warnings(tmp_path, capsys):
    """transformers warns on every load of a DecisionTransformerConfig whose GPT-2 bos/eos id (50256) lies outside
    its vocabulary of 1; the project's DT config has no token ids, so a saved DT loads silently."""
    from transformers import DecisionTransformerModel

    from hf_s4dm.models.dt import dt_config

    config = dt_config(max_length=4, dropout=0.1, state_dim=3, act_dim=2, hidden_size=8, n_layer=1, n_head=1)
    DecisionTransformerModel(config).save_pretrained(tmp_path)
    capsys.readouterr()
    loaded = DecisionTransformerModel.from_pretrained(tmp_path)
    assert (loaded.config.bos_token_id, loaded.config.eos_token_id) == (None, None)
    assert "token_id" not in capsys.readouterr().err
