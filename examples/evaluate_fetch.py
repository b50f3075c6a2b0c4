"""Seed 001's Fetch protocol: every checkpoint of each run, 100 episodes of 100 steps, success within 0.05 of
the goal at horizons 50 and 100 (both read from the same rollouts) and the average return; then the report
(Tables 1-2). Seed 001 evaluates every 10 epochs from 10 to 100: train with `--save_strategy epoch` (or
matching `--save_steps`) and `--save_total_limit 10` to keep those checkpoints.

    python examples/evaluate_fetch.py runs/dt-fetchreach-expert --out results/fetchreach

Note: the average return here is over 100-step episodes; seed 001's Table 1 (and train.py's rollouts) use 50.
"""

from __future__ import annotations

import sys

from hf_s4dm.evaluation.cli import run_protocol


def main(argv: list[str] | None = None):
    return run_protocol(
        argv,
        description=__doc__.split("\n\n")[0],
        runs_help="run folders of examples/train.py on a Fetch dataset",
        episodes=100,
        targets="high",
        max_episode_steps=100,
        out="results/fetch",
    )


if __name__ == "__main__":
    main(sys.argv[1:])
