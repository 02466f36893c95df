"""The command line: one subcommand per module in `COMMANDS`.

Every command module provides `add_parser(subparsers)` and `run(args) -> int`. Bad input raises
`UsageError` (or GainsError / OutputError / ValueError from the library) before anything is
written; `main` turns it into one line on stderr and exit code 2.
"""

import argparse
import importlib
import math
import sys

from .gains import GainsError
from .io import OutputError
from .uncertainty import check_spread, parse_payload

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


def finite_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return x


def zeta_type(text: str) -> float:
    x = finite_float(text)
    if not 0.0 < x < 1.0:
        raise argparse.ArgumentTypeError(f"zeta must lie in (0, 1), got {text}")
    return x


def positive_int(text: str) -> int:
    try:
        x = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if x < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return x


def plant_spread(text: str) -> float:
    """--plant-spread: a number in [0, 1)."""
    try:
        return check_spread(float(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--plant-spread ")) from None


def payload_range(text: str) -> tuple[float, float]:
    """--payload LO:HI in kg."""
    try:
        return parse_payload(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_plant_arguments(p: argparse.ArgumentParser, spread: float = 0.0, payload: str = "0:0") -> None:
    """--plant-spread and --payload: the distribution of the true plant (sfftac_jax/uncertainty.py)."""
    g = p.add_argument_group("plant uncertainty (the controller's nominal model stays fixed: two-link m1 = 1.2, "
                             "m2 = 0.4 kg; other robots 0.8 of every link)")
    g.add_argument("--plant-spread", type=plant_spread, default=spread, metavar="S",
                   help="scale the true plant by U[1 - S, 1 + S] factors, S in [0, 1): two-link m1, m2, J1, J2 each; "
                        f"other robots every link's inertia (default {spread:g})")
    g.add_argument("--payload", type=payload_range, default=parse_payload(payload), metavar="LO:HI",
                   help="a payload drawn from U[LO, HI] kg: two-link added to m2 at the tip; other robots a point "
                        f"mass at the last link's frame origin (default {payload})")


def add_robot_argument(p: argparse.ArgumentParser) -> None:
    """--robot NAME|FILE.urdf (sfftac_jax/robots, docs/robots.md)."""
    from .robots import NAMES

    p.add_argument("--robot", default="two-link", metavar="NAME|FILE.urdf",
                   help=f"the arm: {', '.join(NAMES)} or a fixed-base serial URDF (default two-link, the paper's; "
                        "docs/robots.md)")


def resolve_robot(args: argparse.Namespace):
    """The Robot that --robot names; a bad name or description raises a one-line RobotDescriptionError."""
    from .robots import get_robot

    return get_robot(args.robot)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sfftac_jax",
        description="Simulate SFFTAC and NSFTSMC on the paper's two-link manipulator or an n-joint arm (--robot).",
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
