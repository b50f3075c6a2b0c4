"""Sub-commands of this layer for `hf-s4dm` (see hf_s4dm/cli.py)."""

from __future__ import annotations

import argparse


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register this layer's sub-commands."""
