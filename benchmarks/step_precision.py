"""How far the compiled step's real closed form drifts from the FFT convolution, in float32 against float64.

    python benchmarks/step_precision.py [--tokens 8193] [--checkpoint RUN --env-id HalfCheetah-v5]

Part 1: one S4 layer (hidden 128, N = 64, its default init) over `--tokens` unit-variance inputs, run as the
convolution (`S4Layer.forward`) and as the step's closed form over runs of 1 and 3 tokens (ssm_step_real.run),
with the closed form rounded to float32 and kept in float64. Part 2 (with --checkpoint): a trained S4DM acts
through `step` over one real episode, and `forward` over the whole episode recomputes its actions.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from hf_s4dm.models.s4dm.ssm import S4Layer
from hf_s4dm.models.s4dm.ssm.ssm_step_closed_form import build_closed_form
from hf_s4dm.models.s4dm.ssm.ssm_step_real import real_run, run, zero_state


@torch.no_grad()
def layer_errors(mode: str, tokens: int, c: int, H: int = 128, N: int = 64) -> dict[str, float]:
    torch.manual_seed(0)
    init = "legs" if mode == "dplr" else "lin"
    layer = S4Layer(d_model=H, d_state=N, mode=mode, init=init, l_max=tokens).eval()
    u = torch.randn(1, tokens, H, generator=torch.Generator().manual_seed(1))
    y = layer(u)
    y = y[0] if isinstance(y, tuple) else y
    layer.kernel.setup_step(force=True)
    cf = build_closed_form(layer.kernel.transition(layer.D), c)
    out = {"y_std": y.std().item()}
    for dtype in (torch.float32, torch.float64):
        r, x = real_run(cf, dtype), zero_state(1, H, N, dtype=dtype)
        ys = []
        for t in range(0, tokens - tokens % c, c):
            yt, x = run(r, u[:, t : t + c].to(dtype), x)
            ys.append(yt)
        ys = torch.cat(ys, 1)
        out[str(dtype).removeprefix("torch.")] = (y[:, : ys.shape[1]].double() - ys.double()).abs().max().item()
    return out


@torch.no_grad()
def checkpoint_error(path: str, env_id: str, steps: int, target: float) -> str:
    import gymnasium as gym
    from transformers import AutoModel

    model = AutoModel.from_pretrained(path, max_length=steps).eval()  # forward's length bound only
    cfg = model.config
    mean = torch.tensor(cfg.state_mean, dtype=torch.float32)
    std = torch.tensor(cfg.state_std, dtype=torch.float32)
    scale = cfg.return_scale
    env = gym.make(env_id)
    obs, _ = env.reset(seed=10000)
    rtg = torch.tensor([[target / scale]])
    cache, action, rec, ret = None, None, {k: [] for k in ("states", "returns_to_go", "timesteps", "actions")}, 0.0
    for t in range(steps):
        s = ((torch.as_tensor(obs, dtype=torch.float32) - mean) / std)[None]
        ts = torch.tensor([t])
        action, cache = model.step(s, rtg, ts, prev_actions=action, cache=cache)
        for k, v in zip(rec, (s, rtg, ts, action)):
            rec[k].append(v)
        obs, reward, term, trunc, _ = env.step(action[0].numpy().astype(np.float64))
        ret, rtg = ret + reward, rtg - reward / scale
        if term or trunc:
            break
    ep = {k: torch.stack(v, 1) for k, v in rec.items()}
    L = ep["states"].shape[1]
    conv = model(**ep, rewards=torch.zeros(1, L, 1), attention_mask=torch.ones(1, L, dtype=torch.long)).action_preds
    err = (conv - ep["actions"]).abs()
    return (f"{path}: {cfg.mode}, {L} steps of {env_id}, return {ret:.1f}; step vs forward: max {err.max():.2e}, "
            f"mean {err.mean():.2e} (action std {ep['actions'].std():.3f}); state dtype "
            f"{cache.layer_states[0].dtype}")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tokens", type=int, default=8193)
    p.add_argument("--checkpoint")
    p.add_argument("--env-id", default="HalfCheetah-v5")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--target", type=float, default=6000.0)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"one S4 layer, hidden 128, N = 64, {args.tokens} unit-variance tokens: max |conv - closed form|")
    print(f"{'mode':<6}{'run':>5}{'output std':>12}{'float32':>11}{'float64':>11}")
    for mode in ("dplr", "diag"):
        for c in (1, 3):
            e = layer_errors(mode, args.tokens, c)
            print(f"{mode:<6}{c:>5}{e['y_std']:>12.3f}{e['float32']:>11.2e}{e['float64']:>11.2e}")
    if args.checkpoint:
        print(checkpoint_error(args.checkpoint, args.env_id, args.steps, args.target))


if __name__ == "__main__":
    main()
