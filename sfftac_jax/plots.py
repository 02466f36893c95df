"""The paper's figures 2-19, one matplotlib Figure each, from saved trajectories.

Figures are built with `matplotlib.figure.Figure` (no pyplot state, no GUI backend), so they can
be drawn from any process; `sfftac_jax.io.save_figure` writes them atomically.
"""

from collections.abc import Iterator
from typing import NamedTuple

import numpy as np
from matplotlib.figure import Figure

from .controllers import controller_names, get_controller
from .simulate import Trajectory


def controller_color(name: str) -> str:
    """One colour per registered controller, the same in every figure (SFFTAC C0 blue, NSFTSMC C1 orange, ...)."""
    return f"C{controller_names().index(name) % 10}"


class PaperFigure(NamedTuple):
    """One figure of the paper: its number, what it shows, of which rollout, and its caption.

    quantity: "q" (position of `joint` with its reference), "z1", "z2", "theta_hat" or "u";
    joint: 1-based joint index for "q", None otherwise.
    """

    number: int
    quantity: str
    joint: int | None
    case: int
    controller: str
    caption: str

    @property
    def filename(self) -> str:
        """e.g. fig02_q1_case1_sfftac.png."""
        what = f"q{self.joint}" if self.quantity == "q" else self.quantity
        return f"fig{self.number:02d}_{what}_case{self.case}_{self.controller}.png"

    @property
    def title(self) -> str:
        return f"Fig. {self.number}. {self.caption}"


def _fig(number, quantity, joint, case, controller, text) -> PaperFigure:
    caption = f"{text} (Case {case}, {get_controller(controller).label})."
    return PaperFigure(number, quantity, joint, case, controller, caption)


# The captions as printed in the paper (Section IV). The text beside Fig. 2-5 swaps joint and case
# ("Joint 1 in two cases ... Fig. 2 and Fig. 4"); the captions are followed here. Fig. 13's
# caption prints "SFTNAC", a typo for SFFTAC.
PAPER_FIGURES: tuple[PaperFigure, ...] = (
    _fig(2, "q", 1, 1, "sfftac", "The angular position of joint 1"),
    _fig(3, "q", 1, 2, "sfftac", "The angular position of joint 1"),
    _fig(4, "q", 2, 1, "sfftac", "The angular position of joint 2"),
    _fig(5, "q", 2, 2, "sfftac", "The angular position of joint 2"),
    _fig(6, "z1", None, 1, "sfftac", "The angular position error signal z1"),
    _fig(7, "z1", None, 2, "sfftac", "The angular position error signal z1"),
    _fig(8, "z2", None, 1, "sfftac", "The intermediate error signals z2"),
    _fig(9, "z2", None, 2, "sfftac", "The intermediate error signals z2"),
    _fig(10, "theta_hat", None, 1, "sfftac", "The estimated parameter theta_hat"),
    _fig(11, "theta_hat", None, 2, "sfftac", "The estimated parameter theta_hat"),
    _fig(12, "u", None, 1, "sfftac", "The control torque u"),
    _fig(13, "u", None, 2, "sfftac", "The control torque u"),
    _fig(14, "q", 1, 1, "nsftsmc", "The angular position of joint 1"),
    _fig(15, "q", 2, 1, "nsftsmc", "The angular position of joint 2"),
    _fig(16, "z1", None, 1, "nsftsmc", "The angular position error z1"),
    _fig(17, "q", 1, 2, "nsftsmc", "The angular position of joint 1"),
    _fig(18, "q", 2, 2, "nsftsmc", "The angular position of joint 2"),
    _fig(19, "z1", None, 2, "nsftsmc", "The angular position error z1"),
)


def _axes(title: str, ylabel: str):
    fig = Figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.add_subplot()
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    return fig, ax


def plot_position(t: np.ndarray, q: np.ndarray, q_ref: np.ndarray, joint: int, title: str) -> Figure:
    """q_i and q_id against t; t (N,), q and q_ref (N, n), joint 1-based."""
    fig, ax = _axes(title, f"q{joint} [rad]")
    ax.plot(t, q[:, joint - 1], label=f"q{joint}")
    ax.plot(t, q_ref[:, joint - 1], "--", label=f"q{joint}d")
    ax.legend()
    return fig


def plot_joint_signals(t: np.ndarray, y: np.ndarray, name: str, unit: str, title: str) -> Figure:
    """Every column of y (N, n) against t (N,), labelled name_1 .. name_n."""
    fig, ax = _axes(title, f"{name} [{unit}]")
    for i in range(y.shape[1]):
        ax.plot(t, y[:, i], label=f"{name}_{i + 1}")
    ax.legend()
    return fig


def plot_theta_hat(t: np.ndarray, theta_hat: np.ndarray, title: str) -> Figure:
    """theta_hat (N,) against t (N,)."""
    fig, ax = _axes(title, "theta_hat")
    ax.plot(t, theta_hat)
    return fig


def plot_torque(t: np.ndarray, u: np.ndarray, u_max: float, title: str) -> Figure:
    """Applied torque u (N, n) against t (N,), with the saturation limits ±u_max."""
    fig = plot_joint_signals(t, u, "u", "N m", title)
    ax = fig.axes[0]
    for sign in (1, -1):
        ax.axhline(sign * u_max, color="k", ls=":", lw=1, label="±u_max" if sign > 0 else None)
    ax.legend()
    return fig


def draw(spec: PaperFigure, traj: Trajectory, u_max: float) -> Figure:
    """The figure `spec` from the trajectory of its (case, controller)."""
    t = np.asarray(traj.t)
    if spec.quantity == "q":
        return plot_position(t, np.asarray(traj.q), np.asarray(traj.q_ref), spec.joint, spec.title)
    if spec.quantity in ("z1", "z2"):
        unit = "rad" if spec.quantity == "z1" else "rad/s"
        return plot_joint_signals(t, np.asarray(getattr(traj, spec.quantity)), spec.quantity, unit, spec.title)
    if spec.quantity == "theta_hat":
        return plot_theta_hat(t, np.asarray(traj.theta_hat), spec.title)
    if spec.quantity == "u":
        return plot_torque(t, np.asarray(traj.u), u_max, spec.title)
    raise ValueError(f"unknown figure quantity {spec.quantity!r}")


def paper_figures(trajectories: dict[tuple[str, int], Trajectory], u_max: float) -> Iterator[tuple[str, Figure]]:
    """(file name, Figure) for each of the paper's figures 2-19; `trajectories` maps
    (controller, case) to its rollout."""
    for spec in PAPER_FIGURES:
        yield spec.filename, draw(spec, trajectories[(spec.controller, spec.case)], u_max)


def plot_rollout(traj: Trajectory, u_max, title: str) -> Figure:
    """One rollout, every joint: q_i with its reference, |z1_i| (log scale) and u_i / u_max_i.

    u_max is a scalar or (n,) per-joint limits; torques are shown as fractions of each joint's limit so
    that joints with limits 20 N m and 200 N m share one axis.
    """
    t, q, q_ref, z1, u = (np.asarray(a) for a in (traj.t, traj.q, traj.q_ref, traj.z1, traj.u))
    n = q.shape[1]
    u_max = np.broadcast_to(np.asarray(u_max, np.float64), (n,))
    fig = Figure(figsize=(7.5, 9.0))
    axes = fig.subplots(3, 1, sharex=True)
    colors = [f"C{i}" for i in range(n)]
    for i in range(n):
        axes[0].plot(t, q[:, i], color=colors[i], lw=1.1, label=f"q{i + 1}")
        axes[0].plot(t, q_ref[:, i], color=colors[i], lw=0.8, ls="--")
        axes[1].plot(t, np.maximum(np.abs(z1[:, i]), 1e-12), color=colors[i], lw=1.0, label=f"joint {i + 1}")
        axes[2].plot(t, u[:, i] / u_max[i], color=colors[i], lw=0.8, label=f"u{i + 1} / {u_max[i]:g} N m")
    axes[0].set_ylabel("q [rad] (dashed: q_d)")
    axes[1].set_yscale("log")
    axes[1].axhline(0.01, color="k", lw=0.8, ls=":", label="0.01 rad")
    axes[1].set_ylabel("|z1_i| [rad]")
    axes[2].axhline(1.0, color="k", lw=0.8, ls=":")
    axes[2].axhline(-1.0, color="k", lw=0.8, ls=":")
    axes[2].set_ylabel("u_i / u_max_i")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=min(n, 4), loc="upper right")
    axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    return fig
