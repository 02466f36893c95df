"""`reproduce`: the paper's figures 2-19, and its claims checked against our rollouts.

Both paper cases are run with SFFTAC and NSFTSMC (accurate solver, disturbance and saturation
on). Writes DIR/figNN_*.png (one per paper figure), DIR/comparison.json and DIR/comparison.md,
which is rendered from the JSON: a metrics table, then one verdict per claim, decided by the
thresholds below from the numbers in the table.
"""

import argparse
import dataclasses
import itertools
import math

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from .. import PAPER_CASES
from ..bounds import DEFAULT_ZETA, bounds_summary, certificate_line
from ..cli import add_digital_arguments, digital_loop, positive_float
from ..closed_loop import paper_closed_loop
from ..controllers import get_controller
from ..digital import DigitalLoop, row_key, simulate_digital
from ..gains import SFFTACGains, gains_to_dict
from ..io import jsonable, output_set, prepare_out_dir, save_figure, write_json, write_text
from ..metrics import STEADY_WINDOW, TOL, summarize
from ..plots import PAPER_FIGURES, paper_figures
from ..simulate import SAVE_DT, SIGNAL_KEYS, Trajectory, save_grid, simulate
from . import simulate as simulate_cmd
from .simulate import check_horizon, check_success, load_gains_arg

CONTROLLERS = ("sfftac", "nsftsmc")

FINE_DT = 0.001
"""Grid of the figures and the chattering measures [s]. The disturbance's 0.5 sin(200 pi t) is
zero at every multiple of 0.01 s, so the metrics grid (SAVE_DT) cannot see the torque's 100 Hz
response; 1 ms gives 10 samples a period. The shared metrics use the SAVE_DT grid, taken from
this one (same solver steps: saving does not change them)."""

# The paper's claims (Section IV) as thresholds that the verdicts test.
CLAIMED_SETTLING = 2.5
"""[s] "the upper bound convergence time ... in Case 1 and Case 2 is about 2.5 second"."""
SETTLING_SLACK = 0.5
"""[s] "about": settling by 2.5 + 0.5 s, and the two cases at most 0.5 s apart ("almost the same")."""
THETA_CONSTANT = 0.01
"""theta_hat "converges to constants": its range over the last 2 s is at most 1 % of its peak."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "reproduce",
        help="the paper's figures 2-19 and comparison.md",
        description=(
            "Run both paper cases with SFFTAC and NSFTSMC (accurate solver, disturbance and saturation on). "
            "Writes DIR/figNN_*.png for the paper's figures 2-19, DIR/comparison.json and DIR/comparison.md "
            "(settling time at 0.01 rad, ISE, steady-state error, peak |u|, chattering of u, and a verdict "
            "on each of the paper's claims)."
        ),
    )
    p.add_argument("--gains", metavar="FILE.json", help="SFFTAC gains JSON (docs/metrics.md); default: the paper's")
    p.add_argument(
        "--t1", type=positive_float, default=10.0, help="horizon [s], a multiple of 0.01 (default 10)"
    )
    add_digital_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.set_defaults(run=run)


def rollouts(
    gains: SFFTACGains, t1: float, digital: DigitalLoop | None = None, noise_seed: int = 0
) -> dict[tuple[str, int], Trajectory]:
    """(controller, case) -> its rollout saved every FINE_DT; RolloutError if any solve fails. With `digital`,
    the sampled loop, case K's noise keyed by fold_in(PRNGKey(noise_seed), K - 1) (that of simulate for case 1)."""
    solver = simulate_cmd.SOLVERS["accurate"]
    runs = list(itertools.product(CONTROLLERS, sorted(PAPER_CASES)))
    trajectories, torque_variation = {}, {}
    # A context manager, so that a failed solve closes the bar before the error line is printed.
    with tqdm(runs, desc="reproduce", unit="rollout") as bar:
        for controller, case in bar:
            loop = paper_closed_loop(controller, gains, disturbance=True, saturation=True)
            if digital is None:
                traj = simulate(loop, jnp.array(PAPER_CASES[case]), t1, solver=solver, save_dt=FINE_DT)
            else:
                traj, tv = simulate_digital(loop, jnp.array(PAPER_CASES[case]), t1, digital,
                                            row_key(noise_seed, case - 1), save_dt=FINE_DT)
                torque_variation[(controller, case)] = float(tv)
            check_success(traj, f"case {case}, {controller}")
            trajectories[(controller, case)] = traj
    return trajectories, torque_variation


def on_save_grid(traj: Trajectory, t1: float) -> Trajectory:
    """The FINE_DT trajectory sampled on the shared SAVE_DT grid (exact grid times, so that
    settling times print as 3.16, not 3.1600000000000001)."""
    step = round(SAVE_DT / FINE_DT)
    t = save_grid(t1, SAVE_DT)
    sampled = {k: getattr(traj, k)[::step] for k in SIGNAL_KEYS if k != "t"}
    return dataclasses.replace(traj, t=jnp.asarray(t), **sampled)


def rollout_row(traj: Trajectory, t1: float, u_max: float) -> dict:
    """The comparison's numbers for one rollout (per-joint values as lists in joint order)."""
    row = summarize(on_save_grid(traj, t1), TOL)
    t, u, v = np.asarray(traj.t), np.asarray(traj.u), np.asarray(traj.v)
    theta_hat = np.asarray(traj.theta_hat)
    err = np.max(np.abs(np.asarray(traj.z1)), axis=1)
    steady = t >= t[-1] - STEADY_WINDOW - 1e-9
    du = np.abs(np.diff(u, axis=0))
    row.update(
        num_steps=int(traj.num_steps),
        err_at_claimed_settling=float(err[round(CLAIMED_SETTLING / FINE_DT)]) if t1 >= CLAIMED_SETTLING else None,
        peak_abs_v=np.max(np.abs(v), axis=0).tolist(),
        saturated_fraction=float(np.mean(np.any(np.abs(u) >= u_max * (1 - 1e-12), axis=1))),
        total_variation_u=du.sum(axis=0).tolist(),
        max_abs_du_dt=(du.max(axis=0) / FINE_DT).tolist(),
        max_abs_du_dt_steady=(np.abs(np.diff(u[steady], axis=0)).max(axis=0) / FINE_DT).tolist(),
        theta_hat_peak=float(np.max(np.abs(theta_hat))),
        theta_hat_final=float(theta_hat[-1]),
        theta_hat_range_steady=float(np.ptp(theta_hat[steady])),
    )
    return row


def _g(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def _percent(fraction: float) -> str:
    return f"{100 * fraction:.3g} %"


def _time(x: float) -> str:
    return f"{x:.2f} s" if math.isfinite(x) else f"never (err > {TOL:g} rad at t1)"


def _per_case(rows: dict, controller: str, text) -> str:
    return ", ".join(f"{text(rows[(controller, case)])} (case {case})" for case in sorted(PAPER_CASES))


def _verdict(holds: bool) -> str:
    return "holds" if holds else "does not hold"


def claim_fixed_time(rows: dict) -> dict:
    """(a) settling near 2.5 s in both cases, nearly the same in both."""
    ts = [rows[("sfftac", case)]["settling_time"] for case in sorted(PAPER_CASES)]
    limit = CLAIMED_SETTLING + SETTLING_SLACK
    near = all(math.isfinite(x) and x <= limit for x in ts)
    spread = max(ts) - min(ts) if all(map(math.isfinite, ts)) else math.inf
    same = spread <= SETTLING_SLACK
    text = (
        f"SFFTAC settles to err <= {TOL:g} rad at {_per_case(rows, 'sfftac', lambda r: _time(r['settling_time']))}: "
        f"{'all' if near else 'not all'} by {limit:g} s (claimed {CLAIMED_SETTLING:g} s plus {SETTLING_SLACK:g} s), "
        f"{_g(spread)} s apart ({'<=' if same else '>'} {SETTLING_SLACK:g} s). "
        f"err at t = {CLAIMED_SETTLING:g} s: {_per_case(rows, 'sfftac', lambda r: _g(r['err_at_claimed_settling']))} "
        f"rad. For reference NSFTSMC settles at {_per_case(rows, 'nsftsmc', lambda r: _time(r['settling_time']))}."
    )
    return dict(
        id="a",
        claim=f"Fixed-time convergence in about {CLAIMED_SETTLING:g} s, nearly the same in both cases",
        holds=near and same,
        evidence=text,
    )


def claim_precision(rows: dict) -> dict:
    """(b) SFFTAC tracks more precisely than NSFTSMC: lower steady-state error and lower ISE."""
    parts, holds = [], True
    for key, name, unit in (("steady_state_error", "steady-state error", "rad"), ("ise", "ISE", "rad^2 s")):
        lower = [case for case in sorted(PAPER_CASES) if rows[("sfftac", case)][key] < rows[("nsftsmc", case)][key]]
        holds &= len(lower) == len(PAPER_CASES)
        pairs = ", ".join(
            f"{_g(rows[('sfftac', case)][key])} vs {_g(rows[('nsftsmc', case)][key])} (case {case})"
            for case in sorted(PAPER_CASES)
        )
        parts.append(
            f"{name} [{unit}], SFFTAC vs NSFTSMC: {pairs}; SFFTAC lower in {len(lower)} of {len(PAPER_CASES)} cases"
        )
    return dict(id="b", claim="SFFTAC is more precise than NSFTSMC", holds=holds, evidence=". ".join(parts) + ".")


def claim_smooth_torque(rows: dict, u_max: float) -> dict:
    """(c) the torque stays within saturation and is smooth (no more chattering than NSFTSMC)."""
    within = all(max(rows[("sfftac", case)]["peak_abs_u"]) <= u_max * (1 + 1e-12) for case in PAPER_CASES)

    def pairs(key, reduce):
        return ", ".join(
            f"{_g(reduce(rows[('sfftac', case)][key]))} vs {_g(reduce(rows[('nsftsmc', case)][key]))} (case {case})"
            for case in sorted(PAPER_CASES)
        )

    def rougher(key, reduce):
        """How many cases SFFTAC's chattering measure is above NSFTSMC's."""
        return sum(reduce(rows[("sfftac", c)][key]) > reduce(rows[("nsftsmc", c)][key]) for c in PAPER_CASES)

    rougher_tv, rougher_rate = rougher("total_variation_u", sum), rougher("max_abs_du_dt", max)
    smoother = rougher_tv == 0 and rougher_rate == 0
    text = (
        f"Peak |u| = {_per_case(rows, 'sfftac', lambda r: _g(max(r['peak_abs_u'])))} N m, "
        f"{'<=' if within else '>'} u_max = {u_max:g} N m (u = sat(v); the command v peaks at "
        f"{_per_case(rows, 'sfftac', lambda r: _g(max(r['peak_abs_v'])))} N m and u is saturated "
        f"{_per_case(rows, 'sfftac', lambda r: _percent(r['saturated_fraction']))} of the time). "
        f"Chattering on a {FINE_DT * 1e3:g} ms grid, SFFTAC vs NSFTSMC: total variation of u (sum over joints) "
        f"{pairs('total_variation_u', sum)} N m; max |du/dt| (over joints) {pairs('max_abs_du_dt', max)} N m/s; "
        f"SFFTAC's is higher in {rougher_tv} (TV) and {rougher_rate} (max |du/dt|) of {len(PAPER_CASES)} cases. "
        f"Over the last {STEADY_WINDOW:g} s only, max |du/dt| {pairs('max_abs_du_dt_steady', max)} N m/s."
    )
    return dict(
        id="c",
        claim="The torque is smooth and stays within saturation",
        holds=within and smoother,
        evidence=text,
    )


def claim_theta_constant(rows: dict) -> dict:
    """(d) theta_hat converges to a constant."""
    rel = {}
    for case in PAPER_CASES:
        r = rows[("sfftac", case)]
        rel[case] = r["theta_hat_range_steady"] / r["theta_hat_peak"] if r["theta_hat_peak"] > 0 else 0.0
    holds = all(x <= THETA_CONSTANT for x in rel.values())

    def of_final(r):
        return _percent(r["theta_hat_range_steady"] / abs(r["theta_hat_final"])) if r["theta_hat_final"] else "n/a"

    text = (
        f"theta_hat peaks at {_per_case(rows, 'sfftac', lambda r: _g(r['theta_hat_peak']))} and ends at "
        f"{_per_case(rows, 'sfftac', lambda r: _g(r['theta_hat_final']))}; its range over the last "
        f"{STEADY_WINDOW:g} s is {', '.join(f'{_percent(rel[c])} of its peak (case {c})' for c in sorted(rel))} "
        f"(threshold {_percent(THETA_CONSTANT)}), or {_per_case(rows, 'sfftac', of_final)} of its final value."
    )
    return dict(id="d", claim="theta_hat converges to a constant", holds=holds, evidence=text)


def evaluate_claims(rows: dict, u_max: float) -> list[dict]:
    """One dict(id, claim, holds, evidence) per claim (a)-(d), from the comparison's numbers."""
    return [claim_fixed_time(rows), claim_precision(rows), claim_smooth_torque(rows, u_max), claim_theta_constant(rows)]


def solving_line(report: dict) -> str:
    """How the rollouts were computed: the continuous solver, or the digital loop's setting."""
    solver, d = report["solver"], report.get("digital")
    if d is None:
        return f"{solver['name']} (rtol = {_g(solver['rtol'])}, atol = {_g(solver['atol'])})"
    noise = f"noise q {d['noise_q_rad']:g} rad, qd {d['noise_qd_rad_per_s']:g} rad/s (seed {d['noise_seed']})"
    return (f"digital controller at {d['rate_hz']} Hz (delay {d['delay_samples']}, {noise}, velocity "
            f"{d['velocity']}, quantization {d['quantization_rad']:g} rad, {d['adaptive_update']} adaptive update)")


def comparison_markdown(report: dict) -> str:
    """comparison.md, rendered from the comparison.json object (non-finite numbers as null)."""
    report = jsonable(report)
    gains = f"from {report['gains_file']}" if report["gains_file"] else "the paper's"
    lines = [
        "# SFFTAC vs NSFTSMC on the paper's two cases",
        "",
        f"t1 = {report['t1']:g} s, {solving_line(report)}, "
        f"disturbance and saturation on, u_max = {report['gains']['u_max']:g} N m, SFFTAC gains {gains}.",
        f"Settling time: earliest time from which err = max_i |z1_i| <= {report['tol']:g} rad up to t1 "
        f"({SAVE_DT:g} s grid); ISE = integral of ||z1||^2 dt; steady-state error = RMS of err over the last "
        f"{STEADY_WINDOW:g} s; TV(u) (total variation) and max |du/dt| on a {report['fine_dt'] * 1e3:g} ms grid. "
        "Per-joint values are joint 1 / joint 2.",
        certificate_line(report["bounds"]),
        "",
        "| Controller | Case | Settling time [s] | ISE [rad² s] | Steady-state error [rad] | Peak \\|u\\| [N m] "
        "| TV(u) [N m] | Max \\|du/dt\\| [N m/s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report["results"]:
        settle = "never" if r["settling_time"] is None else f"{r['settling_time']:.2f}"
        label = get_controller(r["controller"]).label
        cells = [label, str(r["case"]), settle, _g(r["ise"]), _g(r["steady_state_error"])]
        cells += [" / ".join(map(_g, r[k])) for k in ("peak_abs_u", "total_variation_u", "max_abs_du_dt")]
        lines.append(f"| {' | '.join(cells)} |")
    lines += ["", "## The paper's claims", ""]
    for c in report["claims"]:
        lines.append(f"- **({c['id']}) {c['claim']}: {_verdict(c['holds'])}.** {c['evidence']}")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    gains = load_gains_arg(args.gains)
    check_horizon(args.t1)
    digital = digital_loop(args)
    out = prepare_out_dir(args.out)
    u_max = float(gains.u_max)
    trajectories, torque_variation = rollouts(gains, args.t1, digital, args.noise_seed)

    rows = {key: rollout_row(traj, args.t1, u_max) for key, traj in trajectories.items()}
    for key, tv in torque_variation.items():
        rows[key]["torque_variation"] = tv
    solver = simulate_cmd.SOLVERS["accurate"]
    report = {
        "t1": args.t1,
        "tol": TOL,
        "fine_dt": FINE_DT,
        "solver": {"name": type(solver.solver).__name__, "rtol": solver.rtol, "atol": solver.atol}
        if digital is None else {"name": "digital"},
        "digital": None if digital is None else {**digital.describe(), "noise_seed": args.noise_seed},
        "disturbance": True,
        "saturation": True,
        "gains_file": args.gains,
        "gains": gains_to_dict(gains),
        "bounds": bounds_summary(gains, DEFAULT_ZETA),
        "results": [{"controller": c, "case": k, **row} for (c, k), row in rows.items()],
        "claims": evaluate_claims(rows, u_max),
    }
    with output_set(out) as stage:  # the 18 figures and the comparison appear together or not at all
        for name, fig in paper_figures(trajectories, u_max):
            save_figure(fig, stage / name)
        write_json(stage / "comparison.json", report)
        write_text(stage / "comparison.md", comparison_markdown(report))
    print(f"wrote {len(PAPER_FIGURES)} figures, {out / 'comparison.md'} and {out / 'comparison.json'}")
    return 0
