"""Seed 001's Fetch protocol: every checkpoint of each run, 100 episodes of 100 steps, success within 0.05 of
the goal at horizons 50 and 100 (both read from the same rollouts) and the average return; then the report
(Tables 1-2). Seed 001 evaluates every 10 epochs from 10 to 100: train with `--save_strategy epoch` (or
matching `--save_steps`) and `--save_total_limit 10` to keep those checkpoints.

    python examples/evaluate_fetch.py runs/dt-fetchreach-expert --out results/fetchreach

Note: the average return here is over 100-step episodes; seed 001's Table 1 (and train.py's rollouts) use 50.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hf_s4dm.evaluation_cli import evaluate_checkpoints
from hf_s4dm.report import write_report


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders of examples/train.py on a Fetch dataset")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per checkpoint (seed 001: 100)")
    parser.add_argument("--targets", default="high", help="target returns (high, low or numbers)")
    parser.add_argument("--seed", type=int, default=10_000, help="episode i uses seed + i")
    parser.add_argument("--max-episode-steps", type=int, default=100, help="horizon; success at 50 and 100")
    parser.add_argument("--out", default="results/fetch", help="folder for results.json and report/")
    args = parser.parse_args(argv)
    out = Path(args.out)
    evaluate_checkpoints(
        args.runs,
        n_episodes=args.episodes,
        targets=args.targets,
        seed=args.seed,
        max_episode_steps=args.max_episode_steps,
        out=out / "results.json",
    )
    report = write_report([out / "results.json"], out / "report")
    print(f"wrote {out / 'results.json'} and {report}")
    return report


if __name__ == "__main__":
    main()
