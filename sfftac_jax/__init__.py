"""sfftac-jax: a differentiable simulator of SFFTAC and NSFTSMC for robot manipulators.

float64 is switched on at import: the paper's boundary layers (varpi = 1e-3) and the 1e-6 rad
accuracy target are below what float32 resolves.

A command line of the project (python -m sfftac_jax, tuning.*, benchmarks.*) gets the signal policy of
`sfftac_jax.interrupts` here, before JAX is imported, so that Ctrl-C or SIGTERM at any moment stops it cleanly.
"""

from . import interrupts

interrupts.install_for_entry_points()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from .closed_loop import ClosedLoop, paper_closed_loop  # noqa: E402
from .controllers import (  # noqa: E402
    NSFTSMC,
    SFFTAC,
    AbstractController,
    NSFTSMCParams,  # noqa: E402
)
from .disturbance import PaperDisturbance  # noqa: E402
from .gains import GainsError, SFFTACGains, load_gains  # noqa: E402
from .plant import AbstractManipulator, TwoLinkArm  # noqa: E402
from .reference import PaperReference  # noqa: E402
from .rosenbrock import Rodas4, Rodas5P  # noqa: E402
from .simulate import ACCURATE, FAST, STIFF, SolverConfig, Trajectory, simulate  # noqa: E402

PAPER_CASES = {1: (1.0, 0.5, 0.0, 0.0), 2: (0.8, 0.8, 0.0, 0.0)}
"""The paper's initial states [q1, q2, qd1, qd2] (Section IV)."""

__all__ = [
    "ACCURATE",
    "FAST",
    "PAPER_CASES",
    "STIFF",
    "AbstractController",
    "AbstractManipulator",
    "ClosedLoop",
    "GainsError",
    "NSFTSMC",
    "NSFTSMCParams",
    "PaperDisturbance",
    "PaperReference",
    "Rodas4",
    "Rodas5P",
    "SFFTAC",
    "SFFTACGains",
    "SolverConfig",
    "Trajectory",
    "TwoLinkArm",
    "load_gains",
    "paper_closed_loop",
    "simulate",
]
