"""Controllers: one file each, registered here (one line per controller)."""

from .base import AbstractController, ControlOutput
from .computed_torque_pd import ComputedTorquePD
from .computed_torque_pid import ComputedTorquePID
from .nsftsmc import NSFTSMC, NSFTSMCParams
from .pd_gravity import PDGravity
from .registry import build_controller, controller_names, get_controller, load_params, register_controller
from .sfftac import SFFTAC

register_controller(SFFTAC)
register_controller(NSFTSMC)
register_controller(ComputedTorquePD)
register_controller(ComputedTorquePID)
register_controller(PDGravity)

__all__ = ["AbstractController", "ControlOutput", "NSFTSMC", "NSFTSMCParams", "SFFTAC", "build_controller",
           "controller_names", "get_controller", "load_params", "register_controller"]
