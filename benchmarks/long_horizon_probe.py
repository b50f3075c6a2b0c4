"""Why S4DM stalls on the one-step cue at T = 1000: a factorial probe of the plateau.

    python benchmarks/long_horizon_probe.py                      # T = 1000, the 4 cells below, 400 steps each
    python benchmarks/long_horizon_probe.py --horizon 100 --steps 300
    python benchmarks/long_horizon_probe.py --cells ln-all noln-answer --seed 1

`benchmarks/long_horizon.py` trains S4DM on DelayedCredit-T1000-v0 (cue at t = 0 only) with the Trainer; its
answer loss sits at the chance floor for thousands of steps. This script trains the same model (hidden 64,
2 layers, S4D-Inv, fused tokens, lr 1e-2 with the SSM group at 1e-3, whole episodes from the same Minari
dataset through the same collator) with a plain AdamW loop, switching two things on and off:

    ln / noln      the embedding layer norm and pre-norm blocks (the default S4DecisionConfig), or neither
                   (`embed_layer_norm=False, prenorm=False`: the first SSM sees the raw embeddings)
    all / answer   the Trainer's loss (mean squared error over every step's action), or the answer step's only

Every 50 steps it measures, teacher-forced on 64 fresh episodes recorded from the env with a behaviour that
always answers right (so return-to-go 1, the evaluation target), how often the answer step's argmax is the
cue (chance 0.25). It prints one table: the accuracy by step and the first step at >= 0.9 for each cell.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import hf_s4dm  # noqa: F401  (registers the envs)
from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.data import DecisionTrajectoryCollator, from_minari
from hf_s4dm.data.long_horizon import DELAYED_CREDIT_EPISODES, behavior_dataset
from hf_s4dm.envs.delayed_credit import delayed_credit_id
from hf_s4dm.models.s4dm.ssm import ssm_parameter_groups
from hf_s4dm.training import action_loss

CELLS = ("ln-all", "ln-answer", "noln-all", "noln-answer")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--horizon", type=int, default=1000, help="T of DelayedCredit-T{T}-v0 (default 1000)")
    p.add_argument("--cells", nargs="+", default=list(CELLS), choices=CELLS, help="which cells to run")
    p.add_argument("--steps", type=int, default=400, help="optimizer steps per cell (default 400)")
    p.add_argument("--batch-size", type=int, default=16, help="episodes per step (default 16, as long_horizon)")
    p.add_argument("--d-state", type=int, default=64, help="SSM state size N (default 64, as long_horizon)")
    p.add_argument("--lr", type=float, default=1e-2, help="dense-layer learning rate (default 1e-2)")
    p.add_argument("--seed", type=int, default=2, help="model and sampling seed (default 2)")
    p.add_argument("--eval-every", type=int, default=50, help="steps between accuracy checks (default 50)")
    p.add_argument("--episodes", type=int, default=None, help="dataset episodes (default: long_horizon.py's)")
    args = p.parse_args(argv)
    if args.horizon < 2 or (args.episodes is not None and args.episodes < 1) or args.steps < 1 or args.batch_size < 1 or args.eval_every < 1 or args.lr <= 0:
        p.error("--horizon must be >= 2 and --steps, --batch-size, --eval-every, --episodes, --lr positive")
    return args


def fresh_episodes(env_id: str, n: int, collator: DecisionTrajectoryCollator) -> tuple[dict, np.ndarray]:
    """n episodes recorded from the env with a behaviour that always answers right, normalised as training
    batches are; and their cues."""
    env = gym.make(env_id).unwrapped
    T = env.horizon
    states = np.zeros((n, T, env.observation_space.shape[0]), np.float32)
    actions = np.zeros((n, T, env.action_space.shape[0]), np.float32)
    cues = np.zeros(n, np.int64)
    for i in range(n):
        policy = env.make_behavior_policy(seed=10_000 + i, p_correct=1.0)
        obs, info = env.reset(seed=10_000 + i)
        cues[i] = info["cue"]
        for t in range(T):
            states[i, t] = obs
            actions[i, t] = policy(obs)
            obs, *_ = env.step(actions[i, t])
    env.close()
    mean, std = collator.state_mean.astype(np.float32), collator.state_std.astype(np.float32)
    batch = {
        "states": torch.from_numpy((states - mean) / std),
        "actions": torch.from_numpy(actions),
        "returns_to_go": torch.ones(n, T, 1),  # every episode succeeds: return-to-go 1 throughout
        "timesteps": torch.arange(T).repeat(n, 1),
        "attention_mask": torch.ones(n, T, dtype=torch.long),
    }
    return batch, cues


def run_cell(cell: str, collator, fresh, cues, args, T: int) -> dict:
    norm, loss_kind = cell.split("-")
    torch.manual_seed(args.seed)
    config = S4DecisionConfig(
        state_dim=collator.state_dim, act_dim=collator.act_dim, hidden_size=64, n_layer=2, d_state=args.d_state,
        mode="diag", init="inv", token_layout="fused", dropout=0.0, dt_min=min(1e-3, 0.1 / T),
        max_ep_len=T, max_length=T, return_scale=1.0,
        embed_layer_norm=norm == "ln", prenorm=norm == "ln",
    )  # fmt: skip
    model = S4DecisionModel(config)
    optimizer = torch.optim.AdamW(ssm_parameter_groups(model, args.lr, 0.0))
    rows = collator.segments(args.steps * args.batch_size, seed=args.seed)
    curve, start = [], time.perf_counter()
    for step in range(1, args.steps + 1):
        model.train()
        batch = collator([rows[k] for k in range((step - 1) * args.batch_size, step * args.batch_size)])
        labels = batch.pop("labels")
        batch.pop("rewards")
        preds = model(**batch).action_preds
        mask = batch["attention_mask"]
        if loss_kind == "answer":  # the last real step of each episode only
            last = torch.zeros_like(mask)
            last[torch.arange(len(mask)), mask.sum(1) - 1] = 1
            mask = last
        loss = action_loss(preds, labels, mask)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)  # the Trainer's max_grad_norm
        optimizer.step()
        if step % args.eval_every == 0 or step == args.steps:
            model.eval()
            with torch.no_grad():
                answer = model(**fresh).action_preds[:, -1].argmax(-1).numpy()
            curve.append((step, float((answer == cues).mean())))
            print(f"  {cell} step {step}: loss {loss.item():.2e}, answer accuracy {curve[-1][1]:.2f}", flush=True)
    reached = next((s for s, acc in curve if acc >= 0.9), None)
    return {"cell": cell, "curve": curve, "reached": reached, "wall_s": time.perf_counter() - start}


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    T = args.horizon
    env_id = delayed_credit_id(T)
    dataset_id = behavior_dataset(env_id, args.episodes or DELAYED_CREDIT_EPISODES.get(T, 1000))
    collator = DecisionTrajectoryCollator(
        from_minari(dataset_id), context_length=None, return_scale=1.0, max_ep_len=T, seed=args.seed
    )
    fresh, cues = fresh_episodes(env_id, 64, collator)
    results = []
    for cell in args.cells:
        print(f"{env_id}: cell {cell}", flush=True)
        results.append(run_cell(cell, collator, fresh, cues, args, T))
    steps = [s for s, _ in results[0]["curve"]]
    print(f"\n{env_id}, seed {args.seed}, d_state {args.d_state}, batch {args.batch_size}, lr {args.lr:g}: answer")
    print("accuracy on 64 fresh episodes at return-to-go 1 (chance 0.25)\n")
    print("| cell | " + " | ".join(str(s) for s in steps) + " | first step >= 0.9 | time (s) |")
    print("|---|" + "---|" * len(steps) + "---|---|")
    for r in results:
        accs = " | ".join(f"{a:.2f}" for _, a in r["curve"])
        print(f"| {r['cell']} | {accs} | {r['reached'] or '—'} | {r['wall_s']:.0f} |")
    return results


if __name__ == "__main__":
    main()
