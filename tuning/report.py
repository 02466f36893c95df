"""The tuner's outputs besides gains.json: history.csv (`HISTORY_COLUMNS`, `history_row`, `history_csv`),
report.json and the figures (`write_outputs`), and the summary printed at the end (`print_summary`).
docs/tuning.md describes every file.
"""

from pathlib import Path

import numpy as np

from sfftac_jax.bounds import DEFAULT_ZETA, bounds_summary, t_max
from sfftac_jax.controllers import get_controller
from sfftac_jax.io import output_set, save_figure, write_json
from sfftac_jax.metrics import TOL
from sfftac_jax.simulate import ACCURATE
from sfftac_jax.uncertainty import PlantSpread

from . import figures, gap
from .evaluation import paper_t_max, targets

HISTORY_COLUMNS = (
    "iteration",
    "train_cost",
    "heldout_cost",
    "best_heldout_cost",
    "grad_norm",
    "n_dropped",
    "rollouts",
    "wall_s",
    "t_max",
)
"""history.csv: one row per iteration (row 0 = the starting point). train_cost: the batch cost of
the iterate the iteration started from; heldout_cost: of the iterate it ended with (empty when
not evaluated); grad_norm: empty for CMA-ES; n_dropped: states whose gradient was dropped (adam)
or candidates penalised (cmaes); rollouts: training rollouts used so far (held-out ones not
counted); wall_s: seconds since the run started, compiles and held-out evaluations included;
t_max: the certified bound T_max(zeta) of the iteration's iterate [s]."""


def history_row(k, train, held, best, grad_norm, n_dropped, rollouts, wall, t_max_now) -> dict:
    """One history.csv row: the values in the order of HISTORY_COLUMNS."""
    values = (k, train, held, best, grad_norm, n_dropped, rollouts, wall, t_max_now)
    return dict(zip(HISTORY_COLUMNS, values, strict=True))


def history_csv(rows: list[dict]) -> str:
    """The rows as CSV; None is an empty field, floats keep 10 significant digits ('inf' if infinite)."""

    def field(v):
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:.10g}"
        return str(v)

    lines = [",".join(HISTORY_COLUMNS)] + [",".join(field(r[c]) for c in HISTORY_COLUMNS) for r in rows]
    return "\n".join(lines) + "\n"


def write_outputs(
    out: Path, args, robot, state: dict, nsftsmc: dict, gaps: dict, t: np.ndarray, wall: float, gap_notes=(),
    checks: dict | None = None,
) -> None:
    """report.json and the figures (gains.json and history.csv are kept current by the loop)."""
    before, best = state["before"], state["best"]
    n = robot.n
    cls = get_controller(args.controller)
    init, after = cls.params_from_dict(state["config"]["init"]), cls.params_from_dict(best["gains"])
    u_max = np.asarray(robot.closed_loop(args.controller, init).controller.u_max, np.float64)
    distribution = robot.state_distribution
    spread = PlantSpread(args.plant_spread, tuple(args.payload))
    certified = {"before": {}, "after": {}}  # the bounds of eq. (52)-(54), for a controller that has them
    if cls.certified:
        certified = {"before": {"bounds": bounds_summary(init, args.zeta, n)},
                     "after": {"bounds": bounds_summary(after, args.zeta, n)}}
    report = {
        "robot": robot.describe(),
        "method": args.method,
        "iterations": state["iteration"],
        "rollouts": state["rollouts"],
        "wall_s": wall,
        "config": state["config"],
        "heldout": {
            "n": args.heldout,
            "seed": args.heldout_seed,
            "t1": args.heldout_t1,
            "tol": TOL,
            "solver": f"ACCURATE ({type(ACCURATE.solver).__name__}, rtol {ACCURATE.rtol:g}, atol {ACCURATE.atol:g})",
            "distribution": distribution,
            "sets": list(before["stats"]),
            "plants": (None if spread.is_nominal
                       else {**spread.describe(robot.true_arm), "seed": args.heldout_plant_seed}),
        },
        "certificate": ({"max_t_max": state["config"]["max_t_max"], "zeta": args.zeta, "n_joints": n,
                         "paper_t_max": paper_t_max(n)} if cls.certified
                        else f"none: {cls.label} has no fixed-time certificate"),
        "before": {"gains": dict(state["config"]["init"]), **certified["before"],
                   "heldout_cost": before["cost"], **before["stats"]},
        "after": {"gains": best["gains"], "best_iteration": best["iteration"],
                  **certified["after"], "heldout_cost": best["cost"], **best["stats"]},
        "nsftsmc": {"parameters": "the paper's (eq. 58-59), same u_max", **nsftsmc["stats"]},
        # The T_max target is the paper's bound at zeta = 0.5, whatever --zeta the certificate used.
        "targets": targets(before["stats"], best["stats"], nsftsmc["stats"],
                           t_max(after, DEFAULT_ZETA, n) if cls.certified else None, u_max, n),
        "optimality_gap": gaps,
        "optimality_gap_notes": list(gap_notes),  # why a bound file that holds a set's rows was not used
        **(checks or {}),
    }
    history = state["history"]
    traces = {"before": before["traces"], "after": best["traces"], "nsftsmc": nsftsmc["traces"]}
    panels = {
        name: {"before": before["settle"][name], "after": best["settle"][name], "nsftsmc": nsftsmc["settle"][name]}
        for name in before["settle"]
    }
    found = {name: g for name, g in gaps.items() if g is not None}
    with output_set(out) as stage:  # the report and its figures appear together or not at all
        write_json(stage / "report.json", report)
        save_figure(figures.cost_curves(history, before["cost"], args.horizon, args.heldout_t1),
                    stage / figures.FILENAMES[0])
        save_figure(figures.tracking(t, traces, TOL), stage / figures.FILENAMES[1])
        save_figure(figures.settling(panels, args.heldout_t1, TOL), stage / figures.FILENAMES[2])
        if found:
            save_figure(gap.figure(found), stage / gap.FIGURE)


SET_LABELS = {"nominal": "nominal plant", "uncertain": "held-out plants",
              "digital_nominal": "digital loop, nominal plant", "digital_uncertain": "digital loop, held-out plants"}


def print_summary(out: Path, state: dict, nsftsmc: dict, gaps: dict, zeta: float, n: int = 2, cls=None) -> None:
    cls = get_controller("sfftac") if cls is None else cls
    it = state["best"]["iteration"]
    where = f"iteration {it}" if it is not None else "the --init gains (no iterate beat them)"
    print(f"{cls.label}: best held-out cost {state['best']['cost']:.4g}: {where}")
    if cls.certified:
        t_before = t_max(cls.params_from_dict(state["config"]["init"]), zeta, n)
        t_after = t_max(cls.params_from_dict(state["best"]["gains"]), zeta, n)
        print(f"certified T_max (zeta = {zeta:g}, n = {n}) {t_before:.4g} -> {t_after:.4g} s "
              f"(paper gains {paper_t_max(n):.4g} s at zeta = 0.5)")
    for name in state["before"]["stats"]:
        b, a, n = state["before"]["stats"][name], state["best"]["stats"][name], nsftsmc["stats"][name]
        label = SET_LABELS.get(name, name)
        print(f"{label}: mean ISE {b['mean_ise']:.4g} -> {a['mean_ise']:.4g} (x{a['mean_ise'] / b['mean_ise']:.3f}); "
              f"settling p95 {b['settle_time_p95']:.3g} -> {a['settle_time_p95']:.3g} s (NSFTSMC "
              f"{n['settle_time_p95']:.3g} s); steady-state error {b['steady_state_error']:.3g} -> "
              f"{a['steady_state_error']:.3g} rad; not settled {b['n_not_settled']} -> {a['n_not_settled']} "
              f"of {a['n']}")  # fmt: skip
        g = gaps.get(name)
        if g is not None:
            r = g["mean_ratio"]
            print(f"  optimality gap, mean ISE / ISE* over {g['n_bound_converged']} states: paper gains "
                  f"{r['before']:.3f}, tuned {r['after']:.3f}, NSFTSMC {r['nsftsmc']:.3f}")  # fmt: skip
    names = [*figures.FILENAMES, *([gap.FIGURE] if any(g is not None for g in gaps.values()) else [])]
    print(f"wrote {out}: gains.json, history.csv, report.json, {', '.join(names)}")
