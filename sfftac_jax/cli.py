"""The command line: one subcommand per module in `COMMANDS`.

Every command module provides `add_parser(subparsers)` and `run(args) -> int`. Bad input raises
`UsageError` (or GainsError / OutputError / ValueError from the library) before anything is
written; `main` turns it into one line on stderr and exit code 2.
"""

import argparse
import importlib
import math
import re
import sys

from . import interrupts
from .controllers import controller_names, get_controller, load_params
from .digital import DigitalError
from .gains import GainsError, SFFTACGains
from .io import OutputError, release_out_dirs
from .uncertainty import check_spread, parse_payload

COMMANDS = ("simulate", "reproduce", "montecarlo", "envelope", "bound")
"""Submodules of sfftac_jax.commands, in --help order."""


class UsageError(ValueError):
    """Bad input from the command line: reported in one line, exit code 2, nothing written."""


class RolloutError(RuntimeError):
    """A solve that failed or went non-finite: reported with the time reached, exit code 2."""


def add_controller_argument(p: argparse.ArgumentParser, *, required: bool = True, extra: tuple[str, ...] = (),
                            default: str | None = None) -> None:
    """--controller NAME from the registry (sfftac_jax.controllers), plus `extra` choices (e.g. 'both')."""
    names = (*controller_names(), *extra)
    labels = "; ".join(f"{n}: {get_controller(n).label}" for n in controller_names())
    p.add_argument("--controller", choices=names, required=required, default=default,
                   help=f"the controller ({labels}; docs/controllers.md)")


def controller_list(text: str) -> tuple[str, ...]:
    """--controller for commands that run several: a registered name, NAME,NAME,..., 'both' (SFFTAC and
    NSFTSMC, the paper's comparison) or 'all' (every registered controller)."""
    names = controller_names()
    if text == "both":
        return ("sfftac", "nsftsmc")
    if text == "all":
        return names
    chosen = tuple(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    unknown = [c for c in chosen if c not in names]
    if unknown or not chosen:
        raise argparse.ArgumentTypeError(f"unknown controller(s) {', '.join(unknown) or repr(text)}; choose from "
                                         f"{', '.join(names)}, a comma-separated list, 'both' or 'all'")
    return chosen


def gains_for(path: str | None, controllers: tuple[str, ...]) -> tuple[SFFTACGains, dict]:
    """(the SFFTAC gains, {controller: its parameters, another's (which lend only u_max), or None for its
    defaults}) from --gains FILE: a file of SFFTAC gains also lends its u_max to the others, a file that names
    another controller sets that one's parameters and lends its u_max, so one comparison has one torque limit."""
    if path is None:
        return SFFTACGains(), {c: None for c in controllers}
    name, params = load_params(path)
    if name == "sfftac":
        return params, {c: params for c in controllers}
    if name not in controllers:
        raise GainsError(f"gains file {path!r} holds {name} parameters, not {' or '.join(controllers)}'s")
    shared = SFFTACGains(u_max=params.u_max)  # the others: their defaults at the file's torque limit
    return shared, {c: params if c == name else shared for c in controllers}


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


INT_MAX = 2**53
"""The largest count any flag accepts: past it a float64 no longer holds every integer, and a count of 10^400
(an OverflowError in the memory estimates) means a typo, not a run."""


def _short_text(text: str, limit: int = 40) -> str:
    """An argument as shown in a message: a 400-digit number cut to `limit` characters."""
    return text if len(text) <= limit else f"{text[:limit - 3]}... ({len(text)} characters)"


def int_in(text: str, lo: int, hi: int, accepted: str | None = None) -> int:
    """The one integer check of the command lines: `text` as an int in [lo, hi], else one ArgumentTypeError
    saying "must be an integer <accepted>" (default "in [lo, hi]")."""
    try:
        x = int(text.strip()) if isinstance(text, str) else int(text)
    except (ValueError, TypeError):  # int() also refuses more than 4300 digits with a ValueError
        raise argparse.ArgumentTypeError(f"{_short_text(str(text))!r} is not an integer") from None
    if not lo <= x <= hi:
        accepted = accepted or f"in [{lo}, {hi}]"
        raise argparse.ArgumentTypeError(f"must be an integer {accepted}, got {_short_text(str(text))}")
    return x


def int_type(lo: int, hi: int, accepted: str | None = None):
    """An argparse type: an integer in [lo, hi] (`int_in`)."""

    def parse(text: str) -> int:
        return int_in(text, lo, hi, accepted)

    parse.__name__ = "integer"
    return parse


def positive_int(text: str) -> int:
    """A count: an integer in [1, 2^53]."""
    return int_in(text, 1, INT_MAX, ">= 1 (at most 2^53)")


def nonnegative_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (x >= 0 and math.isfinite(x)):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return x


def tail_level(text: str) -> float:
    """A fraction in (0, 1] (the tuner's --tail-level)."""
    x = nonnegative_float(text)
    if not 0.0 < x <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1], got {text}")
    return x


def unit_fraction(text: str) -> float:
    """A fraction in [0, 1) (the tuner's --continuous-fraction)."""
    x = nonnegative_float(text)
    if not x < 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1), got {text}")
    return x


def nonnegative_int(text: str) -> int:
    """An integer in [0, 1000] (the tuner's --adversary)."""
    return int_in(text, 0, 1000)


def count_or_zero(text: str) -> int:
    """A count that may be 0 (off): an integer in [0, 2^53] (the tuner's --test)."""
    return int_in(text, 0, INT_MAX, ">= 0 (at most 2^53)")


def t_max_bound(text: str) -> float:
    """--max-t-max: a number > 0, or inf (no certificate)."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number (or inf)") from None
    if not x > 0:
        raise argparse.ArgumentTypeError(f"must be > 0 seconds (or inf to turn the certificate off), got {text}")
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


def rate_hz(text: str) -> int | None:
    """--rate: a whole number of Hz in [1, MAX_RATE], or 'continuous' (None)."""
    from .digital import MAX_RATE

    if text == "continuous":
        return None
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(x) and x == int(x) and 1 <= x <= MAX_RATE):
        raise argparse.ArgumentTypeError(f"must be a whole number of Hz in [1, {MAX_RATE}], got {text}")
    return int(x)


def noise_level(text: str) -> float:
    """--noise-q, --noise-qd, --quantization: a finite number in [0, 1]."""
    x = finite_float(text)
    if not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text}")
    return x


def velocity_mode(text: str) -> tuple[str, float]:
    """--velocity measured | diff:CUTOFF_HZ."""
    from .digital import DigitalError, parse_velocity

    try:
        return parse_velocity(text)
    except DigitalError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix(f"--velocity {text!r}: ")) from None


def seed_int(text: str) -> int:
    """A seed: an integer in [0, 2^32) (what jax.random.PRNGKey takes without wrapping around)."""
    return int_in(text, 0, 2**32 - 1, "in [0, 2^32)")


def host_port(text: str) -> str:
    """--coordinator HOST:PORT, PORT in [1, 65535] (an IPv6 host in brackets: [::1]:1234)."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port:
        raise argparse.ArgumentTypeError(f"{_short_text(str(text))!r}: expected HOST:PORT, e.g. localhost:1234")
    try:
        int_in(port, 1, 65535)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"{_short_text(str(text))!r}: the port must be an integer in [1, 65535]"
                                         ) from None
    return text


def add_digital_arguments(
    p: argparse.ArgumentParser, rate: int | None = None, noise_q: float = 0.0, noise_qd: float = 0.0
) -> None:
    """The digital loop (sfftac_jax/digital.py, docs/digital.md): off unless --rate is given (or `rate` is the
    command's default)."""
    from .digital import ADAPTIVE_UPDATES

    loop = "continuous, exact measurements" if rate is None else f"{rate} Hz"
    g = p.add_argument_group(f"digital controller (default: {loop}; docs/digital.md)")
    g.add_argument("--rate", type=rate_hz, default=rate, metavar="HZ",
                   help="sample the controller at HZ (a whole number), holding u between samples; 'continuous': "
                        f"the continuous loop with exact measurements (default {rate or 'continuous'})")
    g.add_argument("--delay", type=int, choices=(0, 1), default=0, help="samples of computation delay (default 0)")
    g.add_argument("--noise-q", type=noise_level, default=noise_q, metavar="RAD",
                   help=f"std of the Gaussian noise on each measured q_i, per sample (default {noise_q:g})")
    g.add_argument("--noise-qd", type=noise_level, default=noise_qd, metavar="RAD_PER_S",
                   help=f"std of the Gaussian noise on each measured qd_i, per sample (default {noise_qd:g})")
    g.add_argument("--noise-seed", type=seed_int, default=0, help="seed of the sensor noise (default 0)")
    g.add_argument("--quantization", type=noise_level, default=0.0, metavar="RAD",
                   help="encoder resolution: measured q rounded to a multiple of RAD (default 0: none)")
    g.add_argument("--velocity", type=velocity_mode, default=("measured", 0.0), metavar="measured|diff:HZ",
                   help="measured: the noisy qd; diff:HZ: finite difference of the measured q through a "
                        "first-order low-pass with cutoff HZ (default measured)")
    g.add_argument("--adaptive-update", choices=ADAPTIVE_UPDATES, default="euler",
                   help="discretisation of the adaptive states: euler (the definition) or exact (eta's linear "
                        "decay integrated exactly over a sample)")


def digital_loop(args: argparse.Namespace):
    """The DigitalLoop that the options name, or None for the continuous loop. Digital options without
    --rate are refused: they would be silently ignored. With --plant mujoco the loop is digital, at
    mujoco_plant.RATE unless --rate says otherwise."""
    from .digital import DigitalLoop

    if args.rate is None and getattr(args, "plant", "own") == "mujoco":
        from .mujoco_plant import RATE

        args.rate = RATE
    if args.rate is None:
        given = [flag for flag, value, default in (
            ("--delay", args.delay, 0), ("--noise-q", args.noise_q, 0.0), ("--noise-qd", args.noise_qd, 0.0),
            ("--quantization", args.quantization, 0.0), ("--velocity", args.velocity, ("measured", 0.0)),
            ("--adaptive-update", args.adaptive_update, "euler")) if value != default]
        if given:
            raise UsageError(f"{', '.join(given)}: only with --rate HZ (the continuous loop has no samples)")
        return None
    velocity, cutoff = args.velocity
    return DigitalLoop(rate=args.rate, delay=args.delay, noise_q=args.noise_q, noise_qd=args.noise_qd,
                       quantization=args.quantization, velocity=velocity, cutoff=cutoff,
                       adaptive=args.adaptive_update)


EFFECTS = ("armature", "damping", "frictionloss", "limits")
"""What --mujoco-without can switch off in the MuJoCo plant (sfftac_jax/mujoco_plant.MuJoCoSettings)."""


def effect_list(text: str) -> tuple[str, ...]:
    """--mujoco-without EFFECT[,EFFECT...]."""
    chosen = tuple(dict.fromkeys(t.strip() for t in str(text).split(",") if t.strip()))
    unknown = [e for e in chosen if e not in EFFECTS]
    if unknown or not chosen:
        raise argparse.ArgumentTypeError(f"unknown effect(s) {', '.join(unknown) or repr(text)}; choose from "
                                         f"{', '.join(EFFECTS)}, comma-separated")
    return chosen


def timestep_s(text: str) -> float:
    """--mujoco-timestep: seconds in (0, 0.1]."""
    x = positive_float(text)
    if x > 0.1:
        raise argparse.ArgumentTypeError(f"must be at most 0.1 s, got {text}")
    return x


def add_plant_engine_arguments(p: argparse.ArgumentParser) -> None:
    """--plant own|mujoco and the MuJoCo plant's options (sfftac_jax/mujoco_plant.py, docs/mujoco.md)."""
    g = p.add_argument_group("true plant (docs/mujoco.md)")
    g.add_argument("--plant", choices=("own", "mujoco"), default="own",
                   help="own: the project's rigid-body equations (default); mujoco: the arm's MuJoCo model stepped "
                        "by MJX, with armature, damping, friction loss and joint limits (panda, ur5e; the digital "
                        "loop, 1000 Hz unless --rate; needs the mujoco extra)")
    g.add_argument("--mujoco-timestep", type=timestep_s, default=None, metavar="S",
                   help="MuJoCo's timestep, a divisor of the digital loop's tick (default: the largest divisor "
                        "<= 1 ms)")
    g.add_argument("--mujoco-integrator", choices=("implicitfast", "euler", "rk4"), default="implicitfast",
                   help="MuJoCo's integrator (default implicitfast)")
    g.add_argument("--mujoco-without", type=effect_list, default=(), metavar="EFFECT[,EFFECT]",
                   help=f"switch effects of the MuJoCo plant off: {', '.join(EFFECTS)} (default: all on)")


def true_plant(args: argparse.Namespace, robot, digital):
    """The robot with the true plant that --plant names: itself (own), or its MuJoCo plant in place of its
    true arm (--plant mujoco, for the digital loop `digital`). MuJoCo options without --plant mujoco, or a
    robot without a MuJoCo description, raise UsageError."""
    if getattr(args, "plant", "own") == "own":
        given = [flag for flag, value, default in (
            ("--mujoco-timestep", args.mujoco_timestep, None), ("--mujoco-integrator", args.mujoco_integrator,
            "implicitfast"), ("--mujoco-without", args.mujoco_without, ())) if value != default]
        if given:
            raise UsageError(f"{', '.join(given)}: only with --plant mujoco")
        return robot
    from .mujoco_plant import MuJoCoError, MuJoCoSettings, mujoco_arm

    try:
        settings = MuJoCoSettings(timestep=args.mujoco_timestep, integrator=args.mujoco_integrator,
                                  **{e: e not in args.mujoco_without for e in EFFECTS})
        arm = mujoco_arm(robot, settings, digital.tick)
    except MuJoCoError as e:
        raise UsageError(str(e)) from None
    return robot.with_true_arm(arm)


def digital_summary(digital, robot) -> dict:
    """The digital loop as written into summaries, its plant solver the MuJoCo plant's when that is the plant."""
    out = digital.describe()
    if robot.true_arm.integrates_itself:
        plant = robot.true_arm.describe()
        out["plant_solver"] = f"{plant['engine']}, {plant['integrator']}, timestep {plant['timestep_s']:g} s"
    return out


def plant_summary(robot) -> dict:
    """The true plant as written into summaries."""
    describe = getattr(robot.true_arm, "describe", None)
    return describe() if describe is not None else {"engine": "the project's rigid-body equations"}


def resolve_robot(args: argparse.Namespace):
    """The Robot that --robot names; a bad name or description raises a one-line RobotDescriptionError."""
    from .robots import get_robot

    return get_robot(args.robot)


_NUMBER = r"(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?|inf|infinity|nan"
NEGATIVE_NUMBER = re.compile(rf"^-({_NUMBER})(:[-+]?({_NUMBER}))?$", re.IGNORECASE)
"""A negative number as an argument, or a range LO:HI that starts with one. argparse's own pattern (Python <=
3.12) has no exponent, so that `--q-range -1e300 1e300` read -1e300 as an unknown option ("expected 2
arguments"), and `--payload -1:0` was "expected one argument" rather than the payload's own check."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse.ArgumentParser that also reads -1e3 (and -inf, which the types then refuse) as a negative number,
    not an option; its subparsers are of this class too."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = NEGATIVE_NUMBER  # argparse's (private) hook for this; none of ours looks so


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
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
    except BaseException as e:
        if interrupts.received() is not None:  # a compiler killed by the same Ctrl-C: the signal's exit, not this
            interrupts.stop(interrupts.received())
        if isinstance(e, (UsageError, GainsError, OutputError, RolloutError, DigitalError, ValueError, OSError)):
            # OSError: a file or folder the system refuses (permissions, a name too long), said in one line
            print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
            return 2
        if isinstance(e, KeyboardInterrupt):  # in-process callers; a command line stops through `interrupts`
            print("interrupted", file=sys.stderr)
            return 130
        raise
    finally:
        release_out_dirs()  # unlock --out, and remove it if this run created it and wrote nothing


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_reporting_errors(args.run, args)
