"""The tuner's held-out evaluation and what it is judged by: `Evaluator` scores a gains point on the held-out
sets (ACCURATE solve), `targets` checks the issue's targets, `optimality_gaps` compares with the bound files
(`tuning.gap`) and `robustness_checks` runs the deployment check and the worst-plant search
(`tuning.deployment`). Used by `tuning.optimize_gains`; docs/tuning.md describes the sets and the targets.
"""

import jax
import numpy as np
from tqdm import tqdm

from sfftac_jax.bounds import DEFAULT_ZETA, t_max
from sfftac_jax.controllers import get_controller
from sfftac_jax.gains import SFFTACGains
from sfftac_jax.robots import get_robot
from sfftac_jax.simulate import SAVE_DT, save_grid
from sfftac_jax.uncertainty import PlantSpread, batch_of, sample_plants

from . import deployment, gap, heldout
from .background import in_background
from .objective import CostWeights

PAPER_T_MAX = t_max(SFFTACGains(), DEFAULT_ZETA)
"""The paper gains' certified bound at zeta = 0.5, 17.57 s: the target the tuned gains must keep."""


def paper_t_max(n: int) -> float:
    """The paper gains' T_max at zeta = 0.5 for an n-joint arm (17.57 s for n = 2): the T_max target."""
    return t_max(SFFTACGains(), DEFAULT_ZETA, n)


class Evaluator:
    """Held-out evaluation of a gains point with the ACCURATE solve: the held-out states (+ the paper
    cases, for the tracking figure) on the nominal true plant, and, when the plant is uncertain, the
    same held-out states on the held-out plants. The selection cost is the mean of the sets' costs."""

    def __init__(self, x_heldout: np.ndarray, plants_heldout, t1: float, weights: CostWeights, robot: str = "two-link",
                 noise_seed: int = 0, u_max=30.0, controller: str = "sfftac"):
        x_nominal = heldout.with_paper_cases(x_heldout, robot)
        true_arm = get_robot(robot).true_arm
        self.sets = {"nominal": (x_nominal, batch_of(true_arm, len(x_nominal)))}
        self.robot = robot
        if plants_heldout is not None:
            self.sets["uncertain"] = (x_heldout, plants_heldout)
        # Training on the digital loop: its held-out sets too (same states and plants, noise of its own seed).
        self.digital = {name: None for name in self.sets}
        if weights.digital is not None:
            self.sets["digital_nominal"] = (x_heldout, batch_of(true_arm, len(x_heldout)))
            self.digital["digital_nominal"] = weights.digital
            if plants_heldout is not None:
                self.sets["digital_uncertain"] = (x_heldout, plants_heldout)
                self.digital["digital_uncertain"] = weights.digital
        self.n_heldout = len(x_heldout)
        self.t1, self.weights, self.noise_seed, self.u_max = t1, weights, noise_seed, u_max
        self.controller = controller
        self.lanes = heldout.robot_lanes(robot)
        self.t = save_grid(t1, SAVE_DT)
        self.set_weights = {name: weights for name in self.sets}

    def cap_torque_variation(self, ratio: float, weight: float, reference) -> dict:
        """Give each digital set the torque-variation hinge at `ratio` times the mean tv of the `reference`
        parameters on it (weight `weight`); returns {set: that cap [1/s]}."""
        loop, caps = self.loop(reference), {}
        for name, digital in self.digital.items():
            if digital is None:
                continue
            metrics = heldout.evaluate(loop, self.sets[name], self.t1, digital, self.noise_seed, lanes=self.lanes)
            caps[name] = ratio * heldout.mean_tv(metrics, self.u_max)
            self.set_weights[name] = self.weights._replace(tv_cap=caps[name], w_tv_cap=weight)
        return caps

    def loop(self, params, controller: str | None = None):
        """The robot's loop under `controller` (default: the one tuned) with `params` (another controller's
        parameters lend it only their u_max)."""
        return get_robot(self.robot).closed_loop(controller or self.controller, params)

    def heldout_rows(self, name: str) -> tuple:
        """(x0s, plants) of a set without the paper cases (the rows of its statistics)."""
        return jax.tree.map(lambda a: np.asarray(a)[: self.n_heldout], self.sets[name])

    def __call__(self, params, controller: str | None = None) -> dict:
        stats, settle, ise, traces, costs = {}, {}, {}, None, []
        loop = self.loop(params, controller)
        for name, batch in self.sets.items():
            metrics = heldout.evaluate(loop, batch, self.t1, self.digital[name], self.noise_seed, lanes=self.lanes)
            if name == "nominal":
                metrics, traces = heldout.split_paper_cases(metrics, self.robot)
            stats[name] = heldout.statistics(metrics, self.weights, self.t1, self.u_max)
            settle[name], ise[name] = metrics["settle_time"], metrics["ise"]
            # The selection cost carries a set's torque-variation hinge (cap_torque_variation); its statistics,
            # which the deployment check shares, do not.
            w = self.set_weights[name]
            costs.append(heldout.heldout_cost(metrics, w, self.t1, self.u_max) if w.capped
                         else stats[name]["heldout_cost"])
        cost = float(np.mean(costs))
        return {"cost": cost, "stats": stats, "settle": settle, "ise": ise, "traces": traces}


TARGET_ISE_RATIO = {"nominal": 0.82, "uncertain": 0.84}
"""Mean held-out ISE of the tuned gains over that of the starting gains, at most (issue targets)."""
TARGET_P95_UNCERTAIN = 4.5
"""p95 settling time on held-out plants, at most [s]."""


def targets(before: dict, after: dict, nsftsmc: dict, after_t_max: float | None, u_max, n: int = 2) -> dict:
    """The targets on the held-out sets, each with its numbers and whether it is met. before, after,
    nsftsmc: {set name: heldout.statistics}; ratios are against the starting (--init) gains; u_max a
    scalar or per-joint limits; n the number of joints (the paper's T_max is that of n joints); after_t_max
    None for a controller without a certificate (no T_max target)."""
    paper = paper_t_max(n)
    out = {}
    if after_t_max is not None:
        out["t_max_within_paper"] = {"t_max": after_t_max, "paper_t_max": paper, "met": bool(after_t_max <= paper)}
    u_max = np.broadcast_to(np.asarray(u_max, np.float64), (n,))
    for name, b in before.items():
        if name not in TARGET_ISE_RATIO:  # the digital sets: their targets are the deployment section's
            continue
        a, ns = after[name], nsftsmc[name]
        ratio = a["mean_ise"] / b["mean_ise"]
        out[f"{name}_mean_ise_ratio"] = {"ratio": ratio, "at_most": TARGET_ISE_RATIO[name],
                                         "met": bool(ratio <= TARGET_ISE_RATIO[name])}
        out[f"{name}_steady_state_error_lower"] = {
            "before": b["steady_state_error"], "after": a["steady_state_error"],
            "met": bool(a["steady_state_error"] < b["steady_state_error"]),
        }
        peak = np.asarray(a["peak_abs_u"], np.float64)
        limit = float(u_max[0]) if np.all(u_max == u_max[0]) else [float(x) for x in u_max]
        out[f"{name}_peak_abs_u_within_u_max"] = {"peak_abs_u": float(peak.max()) if np.ndim(limit) == 0
                                                  else [float(x) for x in peak], "u_max": limit,
                                                  "met": bool(np.all(peak <= u_max))}
        if name == "nominal":
            out["nominal_settle_time_p95_no_worse_than_nsftsmc"] = {
                "after": a["settle_time_p95"], "nsftsmc": ns["settle_time_p95"],
                "met": bool(a["settle_time_p95"] <= ns["settle_time_p95"]),
            }
        else:
            out[f"{name}_all_settled"] = {"n_not_settled": a["n_not_settled"], "n": a["n"],
                                          "met": bool(a["n_not_settled"] == 0)}
            out[f"{name}_settle_time_p95_at_most_4.5s"] = {
                "after": a["settle_time_p95"], "at_most": TARGET_P95_UNCERTAIN,
                "met": bool(a["settle_time_p95"] <= TARGET_P95_UNCERTAIN),
            }
    return out


def score_targets(robot: str, controller: str, before, after, sets: dict, t1: float, noise_seed: int, u_max,
                  weights: CostWeights, conditions: tuple | None = None, desc: str = "targets"):
    """Every target of the report on `sets` = {"nominal": (x0s, plants)[, "uncertain": ...]}, scored afresh:
    `targets` on the continuous loop for `before` and `after` (parameters of `controller`) and NSFTSMC (the
    paper's parameters at before's u_max), and `deployment.deployment_targets` for each of `conditions` (row i's
    noise keyed fold_in(PRNGKey(noise_seed), i), the same for every controller). Returns (statistics {label:
    {condition or None: {set: heldout.statistics}}}, targets, per-row metrics {label: {set or (condition, set):
    metrics}}). conditions: names of deployment.CONDITIONS (default all)."""
    conditions = tuple(deployment.CONDITIONS) if conditions is None else conditions
    arm = get_robot(robot)
    cls = get_controller(controller)
    params = {"before": (controller, before), "after": (controller, after), "nsftsmc": ("nsftsmc", before)}
    jobs = [(label, None, name) for label in params for name in sets]
    jobs += [(label, cond, name) for label in ("before", "after") for cond in conditions for name in sets]
    stats, metrics = {label: {} for label in params}, {label: {} for label in params}
    for label, cond, name in tqdm(jobs, desc=desc, unit="set"):
        loop = arm.closed_loop(*params[label])
        digital = None if cond is None else deployment.CONDITIONS[cond]
        m = heldout.evaluate(loop, sets[name], t1, digital, noise_seed, lanes=heldout.robot_lanes(robot))
        metrics[label][name if cond is None else (cond, name)] = m
        stats[label].setdefault(cond, {})[name] = heldout.statistics(m, weights, t1, u_max)
    found = all_targets(stats["before"], stats["after"], stats["nsftsmc"][None],
                        t_max(after, DEFAULT_ZETA, arm.n) if cls.certified else None, u_max, conditions, arm.n)
    return stats, found, metrics


def all_targets(before: dict, after: dict, nsftsmc: dict, after_t_max, u_max, conditions: tuple, n_joints: int = 2):
    """The report's targets from statistics {None (continuous) or condition: {set: heldout.statistics}} of the
    reference (`before`) and the tuned parameters (`after`) and NSFTSMC's continuous {set: statistics}:
    `targets` on the continuous loop and `deployment.deployment_targets` for each of `conditions`."""
    found = targets(before[None], after[None], nsftsmc, after_t_max, u_max, n_joints)
    if conditions:
        found.update(deployment.deployment_targets({c: before[c] for c in conditions},
                                                   {c: after[c] for c in conditions}))
    return found


def score_test_set(args, n: int, robot, state: dict, spread: PlantSpread, weights: CostWeights, u_max) -> dict:
    """The report's "test" section: every target scored once, after the run, on n fresh states (and plants, and
    sensor noise; seeds --test-seed, --test-plant-seed, --test-noise-seed) that neither the training nor the
    best-so-far selection saw (the held-out set is the selection set, so its numbers are those of the selection)."""
    cls = get_controller(args.controller)
    init, after = cls.params_from_dict(state["config"]["init"]), cls.params_from_dict(state["best"]["gains"])
    x0s = heldout.heldout_states(args.test_seed, n, args.robot)
    sets = {"nominal": (x0s, batch_of(robot.true_arm, n))}
    if not spread.is_nominal:
        sets["uncertain"] = (x0s, sample_plants(jax.random.PRNGKey(args.test_plant_seed), n, spread, robot.true_arm))
    conditions = () if args.no_deployment else tuple(deployment.CONDITIONS)
    stats, found, _ = score_targets(args.robot, args.controller, init, after, sets, args.heldout_t1,
                                    args.test_noise_seed, u_max, weights, conditions, desc="test set")
    return {
        "n": n, "seed": args.test_seed, "plant_seed": args.test_plant_seed if "uncertain" in sets else None,
        "noise_seed": args.test_noise_seed, "t1": args.heldout_t1,
        "statistics": {label: {("continuous" if c is None else c): s for c, s in st.items()}
                       for label, st in stats.items()},
        "targets": found, "met": sum(t["met"] for t in found.values()), "of": len(found),
    }


def optimality_gaps(evaluate: Evaluator, bounds: list[dict], state: dict, nsftsmc: dict) -> tuple[dict, list]:
    """({set: tuning.gap.optimality_gap, or None if no usable bound holds its rows} for before, after and
    NSFTSMC, [notes]): a bound that holds a set's rows is used only if its settings are those of the
    held-out rollouts (horizon, torque limit, disturbance); each note says why one was not."""
    u_max = float(get_controller(evaluate.controller).params_from_dict(state["config"]["init"]).u_max)
    gaps, notes = {}, []
    for name in evaluate.sets:
        x0s, plants = evaluate.heldout_rows(name)
        ise = {"before": state["before"]["ise"][name], "after": state["best"]["ise"][name],
               "nsftsmc": nsftsmc["ise"][name]}
        gaps[name], why = None, []
        for b in bounds:
            idx = gap.matching_rows(b, x0s, plants)
            if idx is None:
                continue
            mismatch = gap.settings_mismatch(b, evaluate.t1, u_max)
            if mismatch is None:
                gaps[name] = gap.optimality_gap(x0s, ise, b, idx)
                break
            why.append(mismatch)
        if gaps[name] is None and why:
            notes.append(f"no optimality gap on the {name} held-out set: {'; '.join(why)}")
    return gaps, notes


def robustness_checks(args, robot, state: dict, evaluate: Evaluator, spread: PlantSpread, say,
                      nsftsmc: dict | None = None) -> dict:
    """The report's deployment section (tuning.deployment.CONDITIONS on the held-out states, for the starting
    gains, the tuned gains and NSFTSMC, with its targets) and the worst plants of the adversarial search.

    A condition that is the training loop's takes the held-out digital sets of state["before"],
    state["best"] and `nsftsmc` (Evaluator results) rather than rolling them out again."""
    cls = get_controller(evaluate.controller)
    init, after = cls.params_from_dict(state["config"]["init"]), cls.params_from_dict(state["best"]["gains"])
    sets = {name: evaluate.heldout_rows(name) for name in ("nominal", "uncertain") if name in evaluate.sets}
    t1, weights, seed = evaluate.t1, evaluate.weights, evaluate.noise_seed
    say(f"deployment check: {', '.join(deployment.CONDITIONS)} on {len(sets)} held-out set(s) ...")
    loops = {"before": evaluate.loop(init), "after": evaluate.loop(after), "nsftsmc": evaluate.loop(init, "nsftsmc")}
    held = {"before": state["before"], "after": state["best"], "nsftsmc": nsftsmc}
    known = {label: {name: ev["stats"][f"digital_{name}"] for name in sets if f"digital_{name}" in ev["stats"]}
             for label, ev in held.items() if ev is not None}

    def conditions(label: str) -> dict:
        return deployment.evaluate_conditions(loops[label], sets, t1, weights, seed, evaluate.u_max, known.get(label))

    # NSFTSMC's conditions in a thread of their own (tuning.background): its programs (another controller's)
    # compile on the other core while the starting gains' compile here; the tuned gains then run those programs.
    nsftsmc_conditions = in_background(lambda: conditions("nsftsmc"))
    before_after = {label: conditions(label) for label in ("before", "after")}
    stats = {**before_after, "nsftsmc": nsftsmc_conditions.result()}
    out = {"deployment": {"conditions": {k: d.describe() for k, d in deployment.CONDITIONS.items()},
                          "noise_seed": seed, **stats,
                          "targets": deployment.deployment_targets(stats["before"], stats["after"])},
           "worst_plants": None}
    if args.adversary > 0 and "uncertain" in sets:
        say(f"worst-plant search for the {args.adversary} hardest held-out states ...")
        x0s, plants = sets["uncertain"]
        m = heldout.evaluate(loops["after"], (x0s, plants), t1, weights.digital, seed, lanes=evaluate.lanes)
        costs = heldout.row_costs(m, weights, t1, evaluate.u_max)
        nominal = robot.true_arm
        cases = deployment.worst_plants(loops["after"], x0s, costs, nominal, spread, t1,
                                        weights._replace(noise_seed=seed), n_states=args.adversary)
        for case in cases:
            for label in ("after", "before"):
                case[label] = deployment.settle_on(loops[label], case, nominal, t1, weights.digital, seed,
                                                   evaluate.lanes)
        out["worst_plants"] = {"loop": "continuous" if weights.digital is None else weights.digital.describe(),
                               "box": spread.describe(nominal), "cases": cases}
    return out
