"""The command line: one subcommand per module in `COMMANDS`.

Every command module provides `add_parser(subparsers)` and `run(args) -> int`. Bad input raises
`UsageError` (or GainsError / OutputError / ValueError from the library) before anything is
written; `main` turns it into one line on stderr and exit code 2.
"""

import argparse
import importlib
import sys

from .gains import GainsError
from .io import OutputError

COMMANDS = ("simulate", "reproduce", "montecarlo", "bound")
"""Submodules of sfftac_jax.commands, in --help order."""


class UsageError(ValueError):
    """Bad input from the command line: reported in one line, exit code 2, nothing written."""


class RolloutError(RuntimeError):
    """A solve that failed or went non-finite: reported with the time reached, exit code 2."""


def positive_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return x


def positive_int(text: str) -> int:
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if x < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return x


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sfftac_jax",
        description="Simulate SFFTAC and NSFTSMC on the paper's two-link manipulator.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"sfftac_jax.commands.{name}").add_parser(sub)
    return parser


def run_reporting_errors(run, args) -> int:
    """run(args), with every bad-input error as one line on stderr and exit code 2 (130 on Ctrl-C).
    Shared by every command line of the project (this one and `python -m tuning.optimize_gains`)."""
    try:
        return run(args)
    except (UsageError, GainsError, OutputError, RolloutError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_reporting_errors(args.run, args)
