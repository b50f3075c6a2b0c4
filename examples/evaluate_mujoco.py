"""Seed 000's MuJoCo protocol: every checkpoint (training iteration) of each run (seed), at the high and the low
target return, 10 episodes each; then the report (Tables 1-2, Figures 1-4).

    python examples/evaluate_mujoco.py runs/s4dm-hopper-seed0 runs/s4dm-hopper-seed1 runs/dt-hopper-seed0 \
        --out results/hopper

writes results/hopper/results.json (records + aggregates per checkpoint and target) and results/hopper/report/.
"""

from __future__ import annotations

import sys

from hf_s4dm.evaluation.cli import run_protocol


def main(argv: list[str] | None = None):
    return run_protocol(
        argv,
        description=__doc__.split("\n\n")[0],
        runs_help="run folders of examples/train.py (one per seed and model)",
        episodes=10,
        targets="high,low",
        max_episode_steps=None,
        out="results/mujoco",
    )


if __name__ == "__main__":
    main(sys.argv[1:])
