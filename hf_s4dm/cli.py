"""`hf-s4dm` command line: each layer of the package contributes its own sub-commands.

A mistake the user can fix (an unknown environment, a missing path, a bad value) is answered in one line on
stderr, `hf-s4dm COMMAND: what was wrong and what to do`, with exit code 2, as argparse answers a bad flag;
only a fault of the program itself shows a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterator

import gymnasium as gym

# Each module exposes `add_commands(subparsers)`; a sub-command sets `func(args) -> int`.
_COMMAND_MODULES = (
    "hf_s4dm.envs.cli",
    "hf_s4dm.data.cli",
    "hf_s4dm.evaluation.cli",
    "hf_s4dm.evaluation.demo",
)

# What a sub-command raises for a usage error: bad values (ValueError), missing or unreadable paths
# (OSError: FileNotFoundError, PermissionError, ...), gymnasium's unknown ids and bad env arguments.
USAGE_ERRORS = (ValueError, OSError, gym.error.Error)
USAGE_EXIT_CODE = 2  # argparse's, for a bad command line


def _version() -> str:
    import torch
    import transformers

    from . import __version__

    return f"hf-s4dm {__version__} (transformers {transformers.__version__}, torch {torch.__version__})"


def _parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """`parser` and every sub-command parser below it."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hf-s4dm",
        description="S4DM, Decision Transformer and BC for offline RL in the transformers ecosystem",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # `train` takes the Trainer's own flags (HfArgumentParser); `main` hands its arguments over unparsed
    sub.add_parser(
        "train",
        help="train S4DM, DT or BC with the Hugging Face Trainer (hf-s4dm train --help for its flags)",
        add_help=False,
    )
    for name in _COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    for p in _parsers(parser):  # the innermost parser's default wins: "hf-s4dm data info"
        p.set_defaults(_prog=p.prog)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train"]:
        return _train(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except USAGE_ERRORS as err:
        message = " ".join(str(err).split()) or type(err).__name__
        command = args._prog.split()[-1]
        message = message.removeprefix(f"{command}: ")  # library errors that already name it ("collect: ...")
        parser.exit(USAGE_EXIT_CODE, f"{args._prog}: {message}\n")


def _train(argv: list[str]) -> int:
    """`hf-s4dm train ARGS`: the training entry point (hf_s4dm/training/train.py) with its own parser; a usage
    error is answered in one line, as for every other command."""
    from .training.train import run

    try:
        run(argv)
    except USAGE_ERRORS as err:
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"hf-s4dm train: {message}", file=sys.stderr)
        return USAGE_EXIT_CODE
    return 0


if __name__ == "__main__":
    sys.exit(main())
