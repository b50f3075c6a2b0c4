"""Does an S4DM trained at horizon T / s still hold the delayed-credit cue at T? A linear read-out, per Δ scale.

    python benchmarks/long_horizon_decode.py --horizon 10000 \\
        --checkpoints results/long_horizon/runs/DelayedCredit-T1000-v0-s4dm-n256-noln-s{0,1,2}

Each checkpoint is warm-started to the longer horizon exactly as `hf-s4dm train --init_from` does
(`hf_s4dm.training.warm_start_model`: grown timestep embedding, the checkpoint's state normalisation), with
its S4 step sizes Δ divided by each `--scales` value (`--init_time_scale`). On the first `--episodes`
episodes of the DelayedCredit-T{horizon}-v0 dataset, teacher-forced at return-to-go 1, it reports

    answer right   how often the model's own answer-step action names the cue (no training at all)
    cue decodable  the held-out accuracy of a linear classifier (multinomial logistic regression, fitted on
                   the first 3/4 of the episodes) from every block's answer-step hidden state to the cue

Chance is 1/4 for both. "cue decodable" near 1 with "answer right" at chance means the memory is there and only
the read-out is off, which a few training steps at the new horizon can fix; near chance, the cue is gone.
Writes `<out>` (markdown) and prints the table.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

ROOT = Path(__file__).resolve().parents[1]


def answer_states(model, collator, n: int, batch_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features, answers, cues): every block's hidden state at the answer step, concatenated, the argmax of
    the answer-step action, and the cue shown at t = 0, for each of the first n episodes of `collator`,
    teacher-forced at return-to-go 1."""
    feats, answers, cues = [], [], []
    n_cues = model.config.act_dim
    for start in tqdm(range(0, n, batch_size), desc="forward", leave=False):
        rows = [{"episode": i, "start": 0} for i in range(start, min(start + batch_size, n))]
        batch = collator(rows)
        batch.pop("labels")
        batch["returns_to_go"] = torch.ones_like(batch["returns_to_go"])  # the success-conditioned answer
        last = batch["attention_mask"].sum(1).long() - 1  # right after the real steps (no padding here)
        with torch.no_grad():
            out = model(**batch, output_hidden_states=True)
        idx = torch.arange(len(rows))
        feats.append(torch.cat([h[idx, last] for h in out.hidden_states], -1).numpy())
        answers.append(out.action_preds[idx, last].argmax(-1).numpy())
        cues.append(batch["states"][:, 0, :n_cues].argmax(-1).numpy())  # the one-hot cue block, normalised
    return np.concatenate(feats), np.concatenate(answers), np.concatenate(cues)


def linear_readout(x: np.ndarray, y: np.ndarray, n_fit: int, n_classes: int, seed: int = 0) -> float:
    """Held-out accuracy of multinomial logistic regression (L-BFGS, small L2) fitted on the first n_fit rows."""
    torch.manual_seed(seed)
    X = torch.tensor(x, dtype=torch.float64)
    X = (X - X[:n_fit].mean(0)) / (X[:n_fit].std(0) + 1e-6)
    Y = torch.tensor(y)
    lin = torch.nn.Linear(X.shape[1], n_classes, dtype=torch.float64)
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=500, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(lin(X[:n_fit]), Y[:n_fit]) + 1e-3 * lin.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return float((lin(X[n_fit:]).argmax(-1) == Y[n_fit:]).double().mean())


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--checkpoints", type=Path, nargs="+", required=True, help="S4DM run folders (trained at a shorter T)"
    )
    parser.add_argument("--horizon", type=int, default=10_000, help="the longer horizon T (100, 1000, 10000)")
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 3.0, 10.0], help="Δ divisors")
    parser.add_argument("--episodes", type=int, default=200, help="dataset episodes (3/4 fit, 1/4 held out)")
    parser.add_argument(
        "--dataset-episodes", type=int, default=None,
        help="size of the dataset to read (default: benchmarks/long_horizon.py's for that horizon)",
    )  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "long_horizon" / "decode.md")
    args = parser.parse_args(argv)
    if args.episodes < 8:
        parser.error("--episodes must be >= 8 (a quarter of them is the held-out set)")
    if any(not (math.isfinite(s) and s > 0) for s in args.scales):
        parser.error(f"--scales must be positive numbers, got {args.scales}")

    from hf_s4dm.data import DecisionTrajectoryCollator, from_minari
    from hf_s4dm.data.long_horizon import DELAYED_CREDIT_EPISODES, behavior_dataset
    from hf_s4dm.envs.delayed_credit import HORIZONS, delayed_credit_id
    from hf_s4dm.training import load_warm_start_config, warm_start_model

    if args.horizon not in HORIZONS:
        parser.error(f"--horizon must be one of {HORIZONS}, got {args.horizon}")
    configs = []
    for ckpt in args.checkpoints:
        try:
            configs.append(load_warm_start_config(ckpt, "s4dm"))
        except (FileNotFoundError, ValueError) as e:
            parser.error(str(e).replace("--init_from", "--checkpoints"))
    env_id = delayed_credit_id(args.horizon)
    dataset = behavior_dataset(env_id, args.dataset_episodes or DELAYED_CREDIT_EPISODES[args.horizon])
    episodes = from_minari(dataset)
    if len(episodes) < args.episodes:
        parser.error(f"{dataset} has {len(episodes)} episodes, fewer than --episodes {args.episodes}")
    episodes = episodes.select(range(args.episodes))
    n_fit = args.episodes * 3 // 4
    results = []
    for ckpt, config in zip(args.checkpoints, configs):
        collator = DecisionTrajectoryCollator(
            episodes, context_length=None, state_mean=config.state_mean, state_std=config.state_std,
            return_scale=config.return_scale, max_ep_len=args.horizon, env_id=env_id,
        )  # fmt: skip
        for scale in args.scales:
            model = warm_start_model(
                ckpt, "s4dm", max_ep_len=args.horizon, max_length=args.horizon, time_scale=scale
            ).eval()
            feats, answers, cues = answer_states(model, collator, args.episodes, args.batch_size)
            results.append({
                "checkpoint": ckpt.name, "trained_at": config.max_ep_len, "scale": scale,
                "answer_right": float(np.mean(answers == cues)),
                "decodable": linear_readout(feats, cues, n_fit, config.act_dim),
            })  # fmt: skip
            r = results[-1]
            print(f"{ckpt.name} Δ / {scale:g}: answer right {r['answer_right']:.2f}, "
                  f"cue decodable {r['decodable']:.2f}", flush=True)  # fmt: skip

    lines = [
        f"# Cue read-out at T = {args.horizon} from S4DM checkpoints trained at shorter horizons",
        "",
        f"`python benchmarks/long_horizon_decode.py --horizon {args.horizon} --checkpoints "
        f"{' '.join(str(c) for c in args.checkpoints)}`",
        "",
        f"{args.episodes} episodes of `{dataset}`, teacher-forced at return-to-go 1; the linear read-out is fitted "
        f"on {n_fit} and scored on {args.episodes - n_fit}; chance 0.25.",
        "",
        "| checkpoint | trained at T | Δ divided by | answer right (no training) | cue decodable (linear, held out) |",
        "|---|---|---|---|---|",
    ] + [
        f"| {r['checkpoint']} | {r['trained_at']} | {r['scale']:g} | {r['answer_right']:.2f} | {r['decodable']:.2f} |"
        for r in results
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return results


if __name__ == "__main__":
    main()
