"""`hf-s4dm` command line: each layer of the package contributes its own sub-commands."""

from __future__ import annotations

import argparse
import importlib
import sys

# Each module exposes `add_commands(subparsers)`; a sub-command sets `func(args) -> int`.
_COMMAND_MODULES = (
    "hf_s4dm.demo",
    "hf_s4dm.data.cli",
    "hf_s4dm.envs.cli",
    "hf_s4dm.evaluation_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hf-s4dm",
        description="S4DM, Decision Transformer and BC for offline RL in the transformers ecosystem",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
