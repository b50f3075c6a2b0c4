"""The evaluation protocols as commands: `hf-s4dm evaluate CHECKPOINT...` and `hf-s4dm report RUNS...`.

`evaluate` rolls out saved checkpoints (a run folder's `checkpoint-*` folders = its training iterations, or
single model folders; `checkpoints.py`) with `rollout.evaluate` for every target return and writes one JSON file:

    {"format": "hf_s4dm.evaluate/1", "settings": {...},
     "results": [{"checkpoint", "run", "step", "epoch", "env_id", "model_type", "target", "target_return",
                  "context", "max_episode_steps", "wall_time_s", "aggregates", "episodes": [...]}, ...]}

one result per (checkpoint, target). The MuJoCo protocol (seed 000) is `--targets high,low --episodes 10` over
every checkpoint of each seed's run; the Fetch protocol (seed 001) is `--episodes 100 --max-episode-steps 100`
(success at 50 and at 100 steps from the same rollouts). `report` turns run folders and these files into
markdown tables and plots (`report.py`).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from .checkpoints import evaluate_checkpoints
from .report import write_report
from .rollout import EvaluationFaulted


def run_protocol(
    argv: Sequence[str] | None,
    description: str,
    runs_help: str,
    episodes: int,
    targets: str,
    max_episode_steps: int | None,
    out: str,
) -> Path:
    """A seed protocol as a script: evaluate every checkpoint of the runs, save results.json, write the report.

    The defaults are the protocol (MuJoCo: examples/evaluate_mujoco.py, Fetch: examples/evaluate_fetch.py);
    every one can be overridden on the command line. Returns the report's path.
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("runs", nargs="+", help=runs_help)
    parser.add_argument(
        "--episodes", type=int, default=episodes, help=f"episodes per checkpoint and target ({episodes})"
    )
    parser.add_argument(
        "--targets", default=targets, help=f"target returns: high, low or numbers ({targets})"
    )
    parser.add_argument("--seed", type=int, default=10_000, help="episode i uses seed + i")
    parser.add_argument(
        "--max-episode-steps", type=int, default=max_episode_steps, help="horizon (default: the env's)"
    )
    parser.add_argument("--out", default=out, help="folder for results.json and report/")
    args = parser.parse_args(argv)
    folder = Path(args.out)
    evaluate_checkpoints(
        args.runs,
        n_episodes=args.episodes,
        targets=args.targets,
        seed=args.seed,
        max_episode_steps=args.max_episode_steps,
        out=folder / "results.json",
    )
    report = write_report([folder / "results.json"], folder / "report")
    print(f"wrote {folder / 'results.json'} and {report}")
    return report


def _context(value: str) -> str | int:
    if value in ("auto", "recurrent"):
        return value
    if value.isdigit() and int(value) > 0:
        return int(value)
    raise argparse.ArgumentTypeError(f"expected auto, recurrent or a positive integer K, got {value!r}")


def _evaluate(args: argparse.Namespace) -> int:
    try:
        doc = evaluate_checkpoints(
            args.checkpoints,
            n_episodes=args.episodes,
            targets=args.targets,
            seed=args.seed,
            context=args.context,
            max_episode_steps=args.max_episode_steps,
            env_id=args.env_id,
            out=args.out,
            progress=not args.no_progress,
        )
    except EvaluationFaulted as e:  # not a usage error (cli.main answers those): the environment failed
        raise SystemExit(f"hf-s4dm evaluate: {e}") from None
    for r in doc["results"]:
        agg = r["aggregates"]
        extra = "".join(
            f"  {k} {agg[k]:.3g}"
            for k in ("normalized_score", "success_rate_50", "success_rate_100")
            if agg.get(k) is not None
        )
        print(
            f"{r['checkpoint']}  {r['model_type']} {r['env_id']} target {r['target']} ({r['target_return']:g}): "
            f"return {agg['return_mean']:.1f} ± {agg['return_sem']:.1f} (s.e., {agg['episodes']} episodes)"
            f"{extra}  faults {agg['faults']}"
        )
    print(f"wrote {args.out}")
    return 0


def _report(args: argparse.Namespace) -> int:
    path = write_report(args.runs, args.out)
    print(f"wrote {path} and its plots")
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register `evaluate` and `report` with the `hf-s4dm` parser."""
    p = subparsers.add_parser(
        "evaluate",
        help="roll out checkpoints in their simulator and save records + aggregates as JSON",
        description=(__doc__ or "").split("\n\n")[1],
    )
    p.add_argument("checkpoints", nargs="+", metavar="CHECKPOINT", help="run folders or model folders")
    p.add_argument(
        "--episodes", type=int, default=10, help="episodes per checkpoint and target (seed 000: 10)"
    )
    p.add_argument("--targets", default="high,low", help="high, low and/or numbers, comma-separated")
    p.add_argument("--seed", type=int, default=10_000, help="episode i uses seed + i (train.py's eval_seed)")
    p.add_argument(
        "--context", type=_context, default="auto", help="auto | recurrent | K (window of K steps)"
    )
    p.add_argument("--max-episode-steps", type=int, default=None, help="horizon (Fetch protocol: 100)")
    p.add_argument("--env-id", default=None, help="default: each checkpoint's config.env_id")
    p.add_argument("--out", default="results.json", help="the JSON file to write")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_evaluate)

    r = subparsers.add_parser(
        "report",
        help="markdown tables and plots (seed 000 Tables 1-2, Figures 1-4; seed 001 Tables 1-2) from runs",
        description="Reads run folders (rollouts.jsonl, log.jsonl, config.json) and `hf-s4dm evaluate` JSON files.",
    )
    r.add_argument(
        "runs", nargs="+", metavar="RUN", help="run folders of hf-s4dm train or evaluate JSONs"
    )
    r.add_argument("--out", required=True, help="folder for report.md and the PNGs")
    r.set_defaults(func=_report)
