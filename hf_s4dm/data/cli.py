"""`hf-s4dm` sub-commands of this layer (hf_s4dm/cli.py): `collect`, `data info | build | table`."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def _collect(args: argparse.Namespace) -> int:
    import torch

    from . import reference  # noqa: F401  (registers the policies "medium", "medium-replay", "90-10")
    from .collect import collect
    from .minari_source import from_minari
    from .summary import summarize

    # Behaviour actors act on one observation per call: extra torch threads only contend for the cores.
    torch.set_num_threads(1)
    dataset = collect(
        args.env_id,
        policy=args.policy,
        n_episodes=args.episodes,
        dataset_id=args.dataset_id,
        seed=args.seed,
        max_episode_steps=args.max_episode_steps,
        progress=not args.quiet,
    )
    print(
        f"wrote Minari dataset {dataset.spec.dataset_id} ({dataset.total_episodes} episodes, "
        f"{dataset.total_steps} steps) to {dataset.spec.data_path}"
    )
    print(summarize(from_minari(dataset, progress=False)).format())
    return 0


def _info(args: argparse.Namespace) -> int:
    from .episodes import get_metadata
    from .load import load_episodes
    from .summary import summarize

    episodes = load_episodes(
        args.path_or_id, name=args.name, reward_type=args.reward_type, progress=not args.quiet
    )
    summary = summarize(episodes)
    metadata = get_metadata(episodes)
    if args.json:
        print(
            json.dumps(
                {"env_id": metadata.get("env_id"), "source": metadata.get("source"), **summary.to_dict()}
            )
        )
    else:
        print(f"source          {metadata.get('source', args.path_or_id)}")
        print(f"env_id          {metadata.get('env_id')}")
        print(summary.format())
    return 0


def _size(text: str) -> str | int:
    if text in ("small", "full"):
        return text
    try:
        episodes = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"size must be 'small', 'full' or a number of episodes, got {text!r}"
        ) from None
    if episodes < 1:
        raise argparse.ArgumentTypeError(f"size must be at least 1 episode, got {episodes}")
    return episodes


def _build(args: argparse.Namespace) -> int:
    from .minari_source import from_minari
    from .reference import build_reference_dataset, get_reference
    from .summary import summarize

    dataset = build_reference_dataset(args.name, size=args.size, seed=args.seed, progress=not args.quiet)
    print(
        f"Minari dataset {dataset.spec.dataset_id} ({dataset.total_episodes} episodes, "
        f"{dataset.total_steps} steps) at {dataset.spec.data_path}"
    )
    reward_type = get_reference(args.name).reward_type
    print(summarize(from_minari(dataset, reward_type=reward_type, progress=False)).format())
    return 0


def reference_statistics(
    name: str, size: str | int = "small", seed: int = 0, progress: bool = False
) -> dict[str, Any]:
    """Builds (or reuses) reference dataset `name`; returns its seed-000-Table-1 row.

    {"dataset", "env_id", "dataset_id", "episodes", "steps", "return_max", "return_mean", "success_rate"}; the
    success rate (Fetch only, else None) counts episodes within 0.05 of the goal after some step, read from
    the dense reward (minus the goal distance after the step), as the evaluator's success at 50 steps.
    """
    import numpy as np

    from ..envs.fetch import DISTANCE_THRESHOLD
    from .minari_source import from_minari
    from .reference import build_reference_dataset, get_reference
    from .summary import summarize

    entry = get_reference(name)
    dataset = build_reference_dataset(name, size=size, seed=seed, progress=progress)
    episodes = from_minari(dataset, reward_type=entry.reward_type, progress=False)
    summary = summarize(episodes)
    success = None
    if entry.reward_type == "dense":
        success = float(np.mean([-np.max(r) < DISTANCE_THRESHOLD for r in episodes["rewards"]]))
    return {
        "dataset": name,
        "env_id": entry.env_id,
        "dataset_id": dataset.spec.dataset_id,
        "episodes": summary.n_episodes,
        "steps": summary.n_steps,
        "return_max": summary.return_max,
        "return_mean": summary.return_mean,
        "success_rate": success,
    }


TABLE_NOTE = (
    "Fetch returns: the dense reward −‖achieved_goal − desired_goal‖ after each step, summed over "
    "the 50-step episode (seed 001 Table 1); success: within 0.05 of the goal after some step. "
    "MuJoCo: the env's reward."
)


def format_table(rows: list[dict[str, Any]], markdown: bool = False) -> str:
    """Rows of `reference_statistics` as an aligned text table or a Markdown table, with the reward note."""
    header = ["dataset", "env", "episodes", "steps", "return max", "return mean", "success"]
    cells = [
        [
            r["dataset"],
            r["env_id"],
            str(r["episodes"]),
            str(r["steps"]),
            f"{r['return_max']:.2f}",
            f"{r['return_mean']:.2f}",
            "—" if r["success_rate"] is None else f"{100 * r['success_rate']:.0f} %",
        ]
        for r in rows
    ]
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
    else:
        widths = [max(len(row[i]) for row in [header, *cells]) for i in range(len(header))]
        lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in [header, *cells]]
    return "\n".join(lines) + "\n\n" + TABLE_NOTE


def _table(args: argparse.Namespace) -> int:
    from .reference import REFERENCE_DATASETS, available_references

    names = args.names
    if not names:
        names = available_references()
        skipped = [n for n in REFERENCE_DATASETS if n not in names]
        if skipped:
            print(f"skipped (no behaviour-policy weights): {', '.join(skipped)}", file=sys.stderr)
    rows = []
    for name in names:
        rows.append(reference_statistics(name, size=args.size, seed=args.seed, progress=not args.quiet))
    print(format_table(rows, markdown=args.markdown))
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register `collect`, `data info`, `data build` and `data table`."""
    p = subparsers.add_parser("collect", help="record episodes from a real environment into a Minari dataset")
    p.add_argument("env_id", help="gymnasium id, e.g. Hopper-v5 or FetchPush-v4")
    p.add_argument(
        "--policy",
        default="random",
        help="random | expert (Fetch) | medium | medium-replay (MuJoCo SAC actors) | 90-10, "
        "or a mixture such as 'random:0.9,expert:0.1'",
    )
    p.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    p.add_argument("--dataset-id", default=None, help="Minari id (default hf_s4dm/<env>/<policy>-v0)")
    p.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i (default 0)")
    p.add_argument("--max-episode-steps", type=int, default=None, help="time limit (default: the env's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_collect)

    data = subparsers.add_parser("data", help="inspect trajectory datasets")
    data_sub = data.add_subparsers(dest="data_command", required=True, metavar="DATA_COMMAND")
    info = data_sub.add_parser("info", help="summary: episodes, steps, return max / mean / min")
    info.add_argument(
        "path_or_id", help="saved episode dataset, Minari id or folder, D4RL-layout file, hub id"
    )
    info.add_argument("--name", default=None, help="hub config, e.g. hopper-medium-v2")
    info.add_argument(
        "--reward-type",
        choices=("dense", "sparse"),
        default=None,
        help="relabel Minari Fetch rewards (dense = -goal distance, seed 001); default: as recorded",
    )
    info.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    info.add_argument("--quiet", action="store_true", help="no progress bar")
    info.set_defaults(func=_info)

    build = data_sub.add_parser("build", help="build (or reuse) a reference dataset from a real simulator")
    build.add_argument("name", help="e.g. hopper-medium, halfcheetah-medium-replay, fetchpush-90-10")
    build.add_argument("--size", type=_size, default="small", help="small | full | number of episodes")
    build.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i (default 0)")
    build.add_argument("--quiet", action="store_true", help="no progress bar")
    build.set_defaults(func=_build)

    table = data_sub.add_parser(
        "table", help="statistics of reference datasets (built or reused), like seed 000 Table 1"
    )
    table.add_argument(
        "names", nargs="*", help="reference datasets (default: all whose policies are present)"
    )
    table.add_argument("--size", type=_size, default="small", help="small | full | number of episodes")
    table.add_argument("--seed", type=int, default=0)
    table.add_argument("--markdown", action="store_true", help="print a Markdown table")
    table.add_argument("--quiet", action="store_true", help="no progress bar")
    table.set_defaults(func=_table)
