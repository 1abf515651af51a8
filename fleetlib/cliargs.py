"""Command-line arguments with the contract's exit status (docs/interfaces.md, "Exit status").

Every entry point is ``main(argv=None) -> int``; argparse would raise ``SystemExit`` instead.
"""

from __future__ import annotations

import argparse


def parse_args(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace | int:
    """``parser.parse_args(argv)``, or the exit status instead of raising SystemExit:
    0 after ``--help``, 2 for bad arguments (the contract's status for bad input)."""
    try:
        return parser.parse_args(argv)
    except SystemExit as e:
        return 2 if e.code else 0
