"""Seed 000's MuJoCo protocol: every checkpoint (training iteration) of each run (seed), at the high and the low
target return, 10 episodes each; then the report (Tables 1-2, Figures 1-4).

    python examples/evaluate_mujoco.py runs/s4dm-hopper-seed0 runs/s4dm-hopper-seed1 runs/dt-hopper-seed0 \
        --out results/hopper

writes results/hopper/results.json (records + aggregates per checkpoint and target) and results/hopper/report/.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hf_s4dm.evaluation_cli import evaluate_checkpoints
from hf_s4dm.report import write_report


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders of examples/train.py (one per seed and model)")
    parser.add_argument(
        "--episodes", type=int, default=10, help="episodes per checkpoint and target (seed 000)"
    )
    parser.add_argument("--targets", default="high,low", help="seed 000: high and low (= half)")
    parser.add_argument("--seed", type=int, default=10_000, help="episode i uses seed + i")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="default: 1000 (the env's)")
    parser.add_argument("--out", default="results/mujoco", help="folder for results.json and report/")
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
