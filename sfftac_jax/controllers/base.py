"""What a controller declares and provides to the closed loop (sfftac_jax.closed_loop, sfftac_jax.digital).

A controller is one file: an equinox Module holding its parameters and the nominal model it sees, with
class-level declarations (its registry `name`, a `label` for tables and figures, its parameter class and
admissible ranges, the keys a tuner may change, whether it has a fixed-time certificate), its own state
(`state_size`: SFFTAC's theta_hat and eta, a PID's integral, none for a PD) and its control law.
`sfftac_jax.controllers.register_controller` makes it a choice of every command.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..parameters import GainsError, Range, check_ranges, read_json, values_from_dict
from ..plant import AbstractManipulator


class ControlOutput(eqx.Module):
    """One evaluation of a control law.

    v: (n,) commanded torque before saturation [N m]; state_dot: (m,) the derivative of the controller's
    own state (m = state_size(n), possibly 0); z2: (n,) the controller's second error signal, saved with
    every trajectory (SFFTAC: z2 of eq. 20; NSFTSMC: the sliding variable S; a PD: the velocity error).
    """

    v: Float[Array, " n"]
    state_dot: Float[Array, " m"]
    z2: Float[Array, " n"]


class AbstractController(eqx.Module):
    """A tracking controller that sees only the nominal model, the reference and the measured state.

    The closed-loop state is [q (n), qd (n), s (state_size(n))], s the controller's own state, zero at t = 0.
    """

    params: eqx.AbstractVar[eqx.Module]
    nominal: eqx.AbstractVar[AbstractManipulator]

    name: ClassVar[str]
    """Registry key: the value of --controller."""
    label: ClassVar[str]
    """Human name for tables, legends and reports."""
    params_class: ClassVar[type]
    """The parameter Module; its field defaults are the controller's defaults; a scalar leaf `u_max` [N m] is
    the actuator limit, which every controller of one comparison shares."""
    admissible: ClassVar[dict[str, Range]] = {}
    """{key: (low, low_inclusive, high, high_inclusive)}; a key not listed must be positive."""
    tunable: ClassVar[tuple[str, ...]] = ()
    """The keys `python -m tuning.optimize_gains --controller NAME` changes by default."""
    certified: ClassVar[bool] = False
    """Whether the controller has a fixed-time certificate (tuning.certificate; SFFTAC's T_max, eq. 54)."""

    @property
    def u_max(self) -> ArrayLike:
        """Actuator limit [N m], scalar or (n,)."""
        return self.params.u_max

    def state_size(self, n: int) -> int:
        """Size of the controller's own state for an n-joint arm."""
        return 0

    @abc.abstractmethod
    def __call__(
        self,
        t: Float[Array, ""],
        q: Float[Array, " n"],
        qd: Float[Array, " n"],
        s: Float[Array, " m"],
        ref: tuple[Array, Array, Array],
        saturation: bool,
    ) -> ControlOutput:
        """The control law at time t with own state s; `ref` is (q_d, qd_d, qdd_d); `saturation` says whether
        the actuator clips at u_max (a controller that compensates saturation needs to know)."""

    def adaptive_signals(self, s: Float[Array, " m"], n: int) -> tuple[Array, Array]:
        """(theta_hat (), eta (n,)) saved with every trajectory: SFFTAC's adaptive states; zeros for others."""
        return jnp.zeros((), jnp.float64), jnp.zeros(n, jnp.float64)

    def sampled_update(self, s, state_dot, ts: float, exact: bool):
        """The own state one sample Ts later in the digital loop: forward Euler (`exact` lets a controller
        integrate a linear part of its state equation exactly over the held sample; default: Euler too)."""
        return s + ts * state_dot

    @classmethod
    def check(cls, params: eqx.Module) -> eqx.Module:
        """GainsError naming the first key outside its admissible range; `params` otherwise."""
        return check_ranges(params, cls.admissible)

    @classmethod
    def params_from_dict(cls, data: dict, source: str = "gains") -> eqx.Module:
        """Defaults overridden by `data` (the gains JSON of docs/metrics.md), checked."""
        return cls.check(cls.params_class(**values_from_dict(cls.params_class, data, source)))


CONTROLLER_KEY = "controller"
"""The key of a gains JSON naming its controller (absent: SFFTAC, the format of every earlier file)."""


def split_controller(data, source: str) -> tuple[str, dict]:
    """(controller name, the parameter object) of a gains JSON value."""
    if not isinstance(data, dict) or CONTROLLER_KEY not in data:
        return "sfftac", data
    name = data[CONTROLLER_KEY]
    if not isinstance(name, str):
        raise GainsError(f"{source}: {CONTROLLER_KEY!r} must be a controller name, got {name!r}")
    return name, {k: v for k, v in data.items() if k != CONTROLLER_KEY}


def read_params_file(path) -> tuple[str, dict]:
    """(controller name, parameter object) of a gains JSON file."""
    return split_controller(read_json(path, "gains file"), f"gains file {str(path)!r}")
