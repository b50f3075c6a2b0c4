"""Sub-commands of this layer for `hf-s4dm` (see hf_s4dm/cli.py): `collect` and `data info`."""

from __future__ import annotations

import argparse
import json


def _collect(args: argparse.Namespace) -> int:
    from .collect import collect
    from .minari_source import from_minari
    from .summary import summarize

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


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register `collect` and `data info`."""
    p = subparsers.add_parser("collect", help="record episodes from a real environment into a Minari dataset")
    p.add_argument("env_id", help="gymnasium id, e.g. Hopper-v5 or FetchPush-v4")
    p.add_argument("--policy", default="random", help="'random' or a mixture such as 'random:0.9,expert:0.1'")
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
