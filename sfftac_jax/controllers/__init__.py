"""Controllers: one module and one class each."""

from .base import AbstractController, ControlOutput
from .nsftsmc import NSFTSMC
from .sfftac import SFFTAC

__all__ = ["AbstractController", "ControlOutput", "NSFTSMC", "SFFTAC"]
