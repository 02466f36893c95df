"""The two-link loop is traced once per program: `ClosedLoop.evaluate` and the digital loop's plant and law are
jitted, so diffrax's many call sites (7 for the vector field and 4 for the saved signals of one solve; 4 for the
plant, 8 before the loop was rotated, and 2 for the law in a digital rollout) replay the controller and the plant
in Python once, not at every site. Each test counts the Python calls made while one program is
traced: without the jits they are 7 (the controller in a 0.05 s solve) and 8 (the plant in a digital rollout),
measured on the commit before the jits."""

import jax
import jax.numpy as jnp
import numpy as np

from sfftac_jax import PAPER_CASES, paper_closed_loop, simulate
from sfftac_jax.controllers.sfftac import SFFTAC
from sfftac_jax.digital import DigitalLoop, simulate_digital
from sfftac_jax.plant import TwoLinkArm


def counting(monkeypatch, cls, name):
    calls, method = [], getattr(cls, name)

    def counted(self, *args):
        calls.append(1)
        return method(self, *args)

    monkeypatch.setattr(cls, name, counted)
    return calls


def test_a_continuous_solve_traces_the_controller_once(monkeypatch):
    calls = counting(monkeypatch, SFFTAC, "__call__")
    x0 = jnp.asarray(PAPER_CASES[1])
    traj = jax.jit(lambda x: simulate(paper_closed_loop("sfftac"), x, 0.05))(x0)
    # At most one trace per distinct input signature of evaluate (none if another test traced it already).
    assert len(calls) <= 2
    assert bool(traj.success) and np.all(np.isfinite(np.asarray(traj.z1)))


def test_a_digital_tick_traces_the_plant_and_the_law_once(monkeypatch):
    plant_calls = counting(monkeypatch, TwoLinkArm, "forward_dynamics_scalar")
    law_calls = counting(monkeypatch, SFFTAC, "__call__")
    x0 = jnp.asarray(PAPER_CASES[1])
    traj, tv = jax.jit(lambda x: simulate_digital(paper_closed_loop("sfftac"), x, 0.05, DigitalLoop(rate=1000)))(x0)
    assert len(plant_calls) <= 2 and len(law_calls) <= 2
    assert bool(traj.success) and np.isfinite(float(tv))


def test_a_digital_program_holds_one_copy_of_the_plant(monkeypatch):
    # An arm without closed-form dynamics (as the PUMA 560) gets no jits, so every copy of the plant and the law in
    # the program is one Python call while it is traced. The loop is rotated so that its scan body holds the one
    # copy of each tick; before, the first tick of a save interval was a copy of its own (2 plants, 3 laws, which
    # doubled the PUMA tuner gradient's compile).
    monkeypatch.setattr(TwoLinkArm, "closed_form", False)
    plant_calls = counting(monkeypatch, TwoLinkArm, "forward_dynamics_scalar")
    law_calls = counting(monkeypatch, SFFTAC, "__call__")
    x0 = jnp.asarray(PAPER_CASES[2])
    traj, tv = simulate_digital(paper_closed_loop("sfftac"), x0, 0.03, DigitalLoop(rate=1000))
    assert len(plant_calls) == 1 and len(law_calls) == 2  # the law: the first sample, then the scan body's
    assert bool(traj.success) and np.isfinite(float(tv))
