"""The controller registry (after brax's `register_environment` / `get_environment`).

Every command's --controller choices, labels and figures come from here; a new controller is its own
file plus one `register_controller` line in `sfftac_jax/controllers/__init__.py`.
"""

import equinox as eqx

from ..parameters import GainsError
from .base import AbstractController, read_params_file

_CONTROLLERS: dict[str, type[AbstractController]] = {}


def register_controller(cls: type[AbstractController]) -> type[AbstractController]:
    """Add `cls` under `cls.name` (usable as a class decorator); a name taken by another class is an error."""
    name = cls.name
    if not name or not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"controller name {name!r}: use letters, digits, '-' and '_'")
    if _CONTROLLERS.get(name, cls) is not cls:
        raise ValueError(f"controller name {name!r} is already registered to {_CONTROLLERS[name].__name__}")
    _CONTROLLERS[name] = cls
    return cls


def unregister_controller(name: str) -> None:
    """Remove a controller (for tests that register one of their own)."""
    _CONTROLLERS.pop(name, None)


def controller_names() -> tuple[str, ...]:
    """The registered names, in registration order."""
    return tuple(_CONTROLLERS)


def get_controller(name: str) -> type[AbstractController]:
    """The controller class registered as `name`; ValueError listing the choices otherwise."""
    try:
        return _CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose one of: {', '.join(_CONTROLLERS)}") from None


def build_controller(name: str, nominal, params=None, u_max=None) -> AbstractController:
    """Controller `name` around the nominal model, with `params` (default: its defaults) and, if given, the
    actuator limit `u_max` in place of the parameters' own. Another controller's parameters (e.g. SFFTAC gains
    given to NSFTSMC) lend only their u_max, unless `u_max` is given: the controllers of one comparison share
    one actuator limit."""
    cls = get_controller(name)
    if params is not None and not isinstance(params, cls.params_class):
        params, u_max = None, params.u_max if u_max is None else u_max
    params = cls.params_class() if params is None else params
    if u_max is not None:
        params = eqx.tree_at(lambda p: p.u_max, params, u_max)
    return cls(params=params, nominal=nominal)


def load_params(path, controller: str | None = None):
    """(controller name, checked parameters) of a gains JSON file; with `controller`, the file must be that
    controller's (a file without a "controller" key is SFFTAC's)."""
    name, data = read_params_file(path)
    source = f"gains file {str(path)!r}"
    if name not in _CONTROLLERS:
        raise GainsError(f"{source}: unknown controller {name!r}; choose one of: {', '.join(_CONTROLLERS)}")
    if controller is not None and name != controller:
        raise GainsError(f"{source} holds {name} parameters, not {controller}'s")
    return name, _CONTROLLERS[name].params_from_dict(data, source)
