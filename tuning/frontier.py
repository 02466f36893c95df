"""`python -m tuning.frontier --starts A.json,B.json --out DIR`: a search with every target as the objective.

The gradient tuner minimises one cost (ISE, settling, torque variation, a tail term) and is judged by 22
targets it does not see directly. This command asks the other question: is there a certified SFFTAC gains
point that meets all of them at once? It draws --candidates points around the --starts (gains files, e.g.
the endpoints of tuner runs): each a start's theta (`tuning.params.Reparam`, the tuner's coordinates) plus
--sigma N(0, I), or, for every second draw, a random blend of two starts plus half that noise; each is brought
onto the certificate T_max <= 17.57 s (`tuning.certificate`). Every candidate is scored on a search set of
--n states (and as many uncertain plants, and sensor noise) on every target of the tuner's report with the
report's definitions (`tuning.evaluation.targets`, `tuning.deployment.deployment_targets`; the paper's gains
and NSFTSMC are the references, scored once on the same rows), and, with --hard N, on a hard set of N states
on plants from the heavy half of the box (`sfftac_jax.uncertainty.sample_heavy_plants`, continuous loop),
where the rare uncertain pair that never settles lives (a search set of 64 rarely holds one). Candidates are
ranked by targets met, then by the hard set's pairs that never settle, then by their smallest normalised
margin over the graded targets (`margin`, `graded`: the ratios, percentiles and steady-state errors); the
--top best are scored again on a second, larger set of --rescore states (and --hard hard ones) with seeds of
their own, and the best there is DIR/best.json, so that the choice is not the search set's best draw.

The seeds (8000-8900 by default) are disjoint from the tuner's training (0..), held-out (1000-3000) and test
(4000-4200) sets and from `tuning.independent`'s (5000-7000), which is the check to run on DIR/best.json.

Writes DIR/frontier.json, DIR/frontier.csv, DIR/frontier.png and DIR/best.json (atomically; fields in
docs/tuning.md#the-frontier-every-target-at-once).
"""

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import argparse  # noqa: E402
import csv  # noqa: E402
import io  # noqa: E402
import math  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sfftac_jax.bounds import DEFAULT_ZETA, gains_with_certificate, t_max  # noqa: E402
from sfftac_jax.cli import (  # noqa: E402
    UsageError,
    add_plant_arguments,
    nonnegative_int,
    positive_float,
    positive_int,
    run_reporting_errors,
    seed_int,
)
from sfftac_jax.controllers import load_params  # noqa: E402
from sfftac_jax.gains import SFFTACGains  # noqa: E402
from sfftac_jax.io import prepare_out_dir, save_figure, write_json, write_text  # noqa: E402
from sfftac_jax.parameters import to_dict  # noqa: E402
from sfftac_jax.robots import get_robot  # noqa: E402
from sfftac_jax.uncertainty import PlantSpread, batch_of, sample_heavy_plants, sample_plants  # noqa: E402

from . import deployment, heldout  # noqa: E402
from .certificate import Certificate  # noqa: E402
from .evaluation import PAPER_T_MAX, all_targets  # noqa: E402
from .objective import CostWeights  # noqa: E402
from .params import VARPI2_FLOOR, Reparam  # noqa: E402

CONTESTED = ("nominal_mean_ise_ratio", "uncertain_mean_ise_ratio", "nominal_settle_time_p95_no_worse_than_nsftsmc",
             "uncertain_settle_time_p95_at_most_4.5s", "1khz_noise_1e-3_nominal_torque_variation_ratio")
"""The targets the tuner runs trade against each other (docs/tuning.md): the CSV's and the figure's columns."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tuning.frontier",
        description=(
            "Search certified SFFTAC gains around --starts for a point that meets every target of the tuner's "
            "report at once, scored on a search set (and the best --top again on a larger set); writes "
            "DIR/frontier.json, frontier.csv, frontier.png and best.json (docs/tuning.md)."
        ),
    )
    p.add_argument("--starts", required=True, metavar="A.json[,B.json...]",
                   help="SFFTAC gains files the candidates are drawn around (each certified, T_max <= 17.57 s)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.add_argument("--candidates", type=positive_int, default=160,
                   help="candidates drawn, the starts themselves included (default 160)")
    p.add_argument("--sigma", type=positive_float, default=0.15,
                   help="std of the draws in the tuner's theta (log scale for most gains; default 0.15)")
    p.add_argument("--draw-seed", type=seed_int, default=0, help="seed of the draws (default 0)")
    p.add_argument("--n", type=positive_int, default=64, help="states of the search set (default 64)")
    p.add_argument("--seed", type=seed_int, default=8000, help="search states' seed (8000)")
    p.add_argument("--plant-seed", type=seed_int, default=8100, help="search plants' seed (8100)")
    p.add_argument("--noise-seed", type=seed_int, default=8200, help="search noise's seed (8200)")
    p.add_argument("--hard", type=nonnegative_int, default=0,
                   help="states of a hard set on heavy plants, ranked on after the targets (default 0: none)")
    p.add_argument("--hard-seed", type=seed_int, default=8300, help="hard states' seed (8300)")
    p.add_argument("--hard-plant-seed", type=seed_int, default=8400, help="hard plants' seed (8400)")
    p.add_argument("--top", type=positive_int, default=8, help="best candidates scored again (default 8)")
    p.add_argument("--rescore", type=positive_int, default=256, help="states of the second set (default 256)")
    p.add_argument("--rescore-seed", type=seed_int, default=8500, help="second set's states' seed (8500)")
    p.add_argument("--rescore-plant-seed", type=seed_int, default=8600, help="second set's plants' seed (8600)")
    p.add_argument("--rescore-noise-seed", type=seed_int, default=8700, help="second set's noise's seed (8700)")
    p.add_argument("--rescore-hard-seed", type=seed_int, default=8800, help="second hard set's states' seed (8800)")
    p.add_argument("--rescore-hard-plant-seed", type=seed_int, default=8900,
                   help="second hard set's plants' seed (8900)")
    p.add_argument("--t1", type=positive_float, default=heldout.HELDOUT_T1, help="horizon [s] (10, the report's)")
    add_plant_arguments(p, spread=0.2, payload="0:0.5")
    return p


def margin(name: str, t: dict) -> float:
    """A target's margin as a fraction of its limit: >= 0 where it is met (> 0 for a strict one), the
    distance to the limit otherwise; for the settled counts, the spare failures per 64 rows."""
    if "ratio" in t:
        return (t["at_most"] - t["ratio"]) / t["at_most"]
    if name.endswith("_settled"):
        allowed = t.get("at_most", 0)
        return (allowed - t["n_not_settled"]) / max(1.0, t["n"] / 64)
    if "nsftsmc" in t:
        return (t["nsftsmc"] - t["after"]) / t["nsftsmc"] if math.isfinite(t["after"]) else -math.inf
    if "at_most" in t:
        return (t["at_most"] - t["after"]) / t["at_most"] if math.isfinite(t["after"]) else -math.inf
    if "before" in t:  # steady-state error lower
        return (t["before"] - t["after"]) / t["before"]
    if "peak_abs_u" in t:
        return float(np.min((np.asarray(t["u_max"]) - np.asarray(t["peak_abs_u"])) / np.asarray(t["u_max"])))
    return (t["paper_t_max"] - t["t_max"]) / t["paper_t_max"]


def graded(name: str) -> bool:
    """Whether a target's margin ranks candidates: the ratios, percentiles and steady-state errors. Not the
    settled counts (0 to spare is the usual met value), the peak torque (saturated: on the limit) or T_max
    (every candidate is restored onto the certificate, most of them to its boundary)."""
    return not (name.endswith("_settled") or "peak_abs_u" in name or name.startswith("t_max"))


class SearchSet:
    """Rows (states, nominal and uncertain plants, noise; the hard set's states on heavy plants) and the
    references' statistics on them."""

    def __init__(self, n: int, seed: int, plant_seed: int, noise_seed: int, spread: PlantSpread, t1: float,
                 paper: SFFTACGains, hard: int = 0, hard_seeds: tuple[int, int] = (8300, 8400)):
        arm = get_robot("two-link")
        x0s = heldout.heldout_states(seed, n)
        self.sets = {"nominal": (x0s, batch_of(arm.true_arm, n))}
        if not spread.is_nominal:
            self.sets["uncertain"] = (x0s, sample_plants(jax.random.PRNGKey(plant_seed), n, spread, arm.true_arm))
        self.hard_set = None
        if hard and not spread.is_nominal:
            self.hard_set = (heldout.heldout_states(hard_seeds[0], hard),
                             sample_heavy_plants(jax.random.PRNGKey(hard_seeds[1]), hard, spread, arm.true_arm))
        self.n, self.seeds, self.t1, self.noise_seed = n, (seed, plant_seed, noise_seed), t1, noise_seed
        self.hard, self.hard_seeds = (hard if self.hard_set else 0), hard_seeds
        self.paper = self.statistics(paper)
        self.nsftsmc = self.statistics(paper, "nsftsmc", digital=False)
        self.paper_hard = self.hard_statistics(paper)

    def hard_statistics(self, params) -> dict | None:
        """The hard set on the continuous loop: pairs that never settle within t1, and the slowest settling
        time of the others (None without a hard set)."""
        if self.hard_set is None:
            return None
        loop = get_robot("two-link").closed_loop("sfftac", params)
        settle = np.asarray(heldout.evaluate(loop, self.hard_set, self.t1)["settle_time"], np.float64)
        settled = np.isfinite(settle)
        return {"n": self.hard, "n_not_settled": int((~settled).sum()),
                "settle_time_max_of_settled": float(settle[settled].max()) if settled.any() else None}

    def statistics(self, params, controller: str = "sfftac", digital: bool = True) -> dict:
        """{None (continuous) or condition: {set: heldout.statistics}} of a controller's parameters."""
        loop = get_robot("two-link").closed_loop(controller, params)
        u_max = float(params.u_max)
        out = {None: {name: heldout.statistics(heldout.evaluate(loop, batch, self.t1), CostWeights(), self.t1, u_max)
                      for name, batch in self.sets.items()}}
        if digital:
            out.update(deployment.evaluate_conditions(loop, self.sets, self.t1, CostWeights(), self.noise_seed, u_max))
        return out

    def score(self, gains: SFFTACGains) -> dict:
        """Every target of gains on this set, each with its margin, and the counts."""
        stats = self.statistics(gains)
        found = all_targets(self.paper, stats, self.nsftsmc[None], t_max(gains, DEFAULT_ZETA), float(gains.u_max),
                            tuple(deployment.CONDITIONS))
        for name, t in found.items():
            t["margin"] = margin(name, t)
        missed = [k for k, t in found.items() if not t["met"]]
        return {"targets": found, "met": len(found) - len(missed), "of": len(found), "missed": missed,
                "min_margin": min(t["margin"] for k, t in found.items() if graded(k)),
                "hard": self.hard_statistics(gains),
                "statistics": {("continuous" if c is None else c): s for c, s in stats.items()}}

    def describe(self) -> dict:
        hard = ({"n": self.hard, "seed": self.hard_seeds[0], "plant_seed": self.hard_seeds[1],
                 "plants": "heavy half of the box: factors U[1, 1 + spread], payload U[(lo + hi) / 2, hi]"}
                if self.hard else None)
        return {"n": self.n, "seed": self.seeds[0], "plant_seed": self.seeds[1] if "uncertain" in self.sets else None,
                "noise_seed": self.seeds[2], "t1": self.t1, "hard": hard}


def rank_key(score: dict) -> tuple:
    """Larger is better: targets met, then fewer hard pairs that never settle, then the smallest graded margin."""
    hard = score["hard"]["n_not_settled"] if score["hard"] else 0
    return score["met"], -hard, score["min_margin"]


def draw_candidates(starts: list[SFFTACGains], count: int, sigma: float, seed: int) -> list[tuple[str, SFFTACGains]]:
    """(origin, gains): the starts themselves, then draws around them (see the module docstring), each
    restored onto the certificate T_max <= the paper's, anchored at its start."""
    rng = np.random.default_rng(seed)
    reparams = [Reparam(s, varpi2_floor=min(VARPI2_FLOOR, float(s.varpi2))) for s in starts]
    certificate = Certificate(PAPER_T_MAX)
    out = [(f"start {i}", s) for i, s in enumerate(starts)][:count]
    while len(out) < count:
        i = len(out)
        a = int(rng.integers(len(starts)))
        rp, anchor = reparams[a], reparams[a].start()
        if i % 2 and len(starts) > 1:
            b = int(rng.choice([j for j in range(len(starts)) if j != a]))
            w = float(rng.uniform())
            theta = (1 - w) * anchor + w * rp.from_gains(starts[b]) + 0.5 * sigma * rng.standard_normal(rp.size)
            origin = f"blend {a}-{b} w {w:.2f}"
        else:
            theta = anchor + sigma * rng.standard_normal(rp.size)
            origin = f"around {a}"
        theta = certificate.restore(rp, theta, anchor)
        out.append((origin, jax.tree.map(float, rp.to_gains(theta))))
    return out


CSV_COLUMNS = ("index", "origin", "met", "of", "hard_not_settled", "min_margin", *CONTESTED, "missed")


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        t = r["search"]["targets"]
        value = {k: t[k].get("ratio", t[k].get("after")) for k in CONTESTED}
        hard = r["search"]["hard"]["n_not_settled"] if r["search"]["hard"] else ""
        w.writerow([r["index"], r["origin"], r["search"]["met"], r["search"]["of"], hard,
                    f"{r['search']['min_margin']:.6g}", *(f"{value[k]:.6g}" for k in CONTESTED),
                    " ".join(r["search"]["missed"])])
    return buf.getvalue()


def figure(rows: list[dict], rescored: list[dict], path) -> None:
    """Torque variation at 1 kHz (x the paper gains') against each continuous p95, one point per candidate,
    coloured by targets met; the target region shaded; the rescored candidates ringed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tv_key = "1khz_noise_1e-3_nominal_torque_variation_ratio"
    panels = [("nominal_settle_time_p95_no_worse_than_nsftsmc", "continuous p95, nominal plant [s]"),
              ("uncertain_settle_time_p95_at_most_4.5s", "continuous p95, uncertain plants [s]")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    for ax, (key, label) in zip(axes, panels, strict=True):
        def xy(r, key=key):
            t = r["search"]["targets"]
            return t[tv_key]["ratio"], t[key]["after"]

        pts = np.array([xy(r) for r in rows], np.float64)
        met = np.array([r["search"]["met"] for r in rows])
        sc = ax.scatter(pts[:, 0], np.where(np.isfinite(pts[:, 1]), pts[:, 1], np.nan), c=met, cmap="viridis", s=18)
        ring = np.array([xy(r) for r in rescored], np.float64)
        ax.scatter(ring[:, 0], ring[:, 1], facecolors="none", edgecolors="red", s=70, label="rescored")
        limit = rows[0]["search"]["targets"][key].get("nsftsmc", rows[0]["search"]["targets"][key].get("at_most"))
        ax.axvline(deployment.TV_RATIO_1KHZ, color="grey", ls="--")
        ax.axhline(limit, color="grey", ls="--")
        ax.fill_between([0, deployment.TV_RATIO_1KHZ], 0, limit, color="green", alpha=0.08, label="both met")
        ax.set_xlabel("torque variation, 1 kHz, noise 1e-3 rad / 0.1 rad/s [x paper gains']")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.legend(loc="upper right")
    fig.colorbar(sc, ax=axes, label=f"targets met (of {rows[0]['search']['of']}), search set")
    save_figure(fig, path)


def run(args: argparse.Namespace) -> int:
    paths = [s for s in args.starts.split(",") if s]
    if not paths:
        raise UsageError("--starts: give at least one gains file")
    starts = [load_params(p, "sfftac")[1] for p in paths]
    u_max = {float(s.u_max) for s in starts}
    if len(u_max) > 1:
        raise UsageError(f"--starts: every start must have the same u_max, got {sorted(u_max)}")
    for path, s in zip(paths, starts, strict=True):
        if t_max(s, DEFAULT_ZETA) > PAPER_T_MAX * (1 + 1e-9):
            raise UsageError(f"--starts: {path} is not certified (T_max {t_max(s, DEFAULT_ZETA):.4g} s > "
                             f"{PAPER_T_MAX:.4g} s at zeta = {DEFAULT_ZETA})")
    spread = PlantSpread(args.plant_spread, args.payload)
    if args.hard and spread.is_nominal:
        raise UsageError("--hard: the hard set's plants are the heavy half of the uncertainty box; give a box "
                         "(--plant-spread > 0 or --payload LO:HI with HI > 0) or --hard 0")
    out = prepare_out_dir(args.out)
    paper = SFFTACGains(u_max=u_max.pop())
    print(f"drawing {args.candidates} certified candidates around {len(starts)} start(s) ...")
    candidates = draw_candidates(starts, args.candidates, args.sigma, args.draw_seed)
    print(f"scoring the paper's gains and NSFTSMC on the search set ({args.n} states) ...")
    search = SearchSet(args.n, args.seed, args.plant_seed, args.noise_seed, spread, args.t1, paper, args.hard,
                       (args.hard_seed, args.hard_plant_seed))
    rows = []
    for i, (origin, gains) in enumerate(tqdm(candidates, desc="candidates", unit="cand")):
        rows.append({"index": i, "origin": origin, "gains": to_dict(gains), "t_max": t_max(gains, DEFAULT_ZETA),
                     "search": search.score(gains)})
    ranked = sorted(rows, key=lambda r: rank_key(r["search"]), reverse=True)
    top = ranked[: args.top]
    print(f"scoring the best {len(top)} again on {args.rescore} states of their own ...")
    second = SearchSet(args.rescore, args.rescore_seed, args.rescore_plant_seed, args.rescore_noise_seed, spread,
                       args.t1, paper, args.hard, (args.rescore_hard_seed, args.rescore_hard_plant_seed))
    for r in tqdm(top, desc="rescore", unit="cand"):
        gains = SFFTACGains(**{k: v for k, v in r["gains"].items()})
        r["rescore"] = second.score(gains)
    best = max(top, key=lambda r: rank_key(r["rescore"]))
    for r in ranked[args.top:]:  # the statistics behind the targets, kept for the rescored candidates only
        del r["search"]["statistics"]
    best_gains = SFFTACGains(**best["gains"])
    write_json(out / "frontier.json", {
        "starts": paths, "candidates": args.candidates, "sigma": args.sigma, "draw_seed": args.draw_seed,
        "plants": spread.describe(get_robot("two-link").true_arm) if not spread.is_nominal else None,
        "search_set": search.describe(), "rescore_set": second.describe(),
        "references": {"search": {"paper": search.paper, "nsftsmc": search.nsftsmc, "paper_hard": search.paper_hard},
                       "rescore": {"paper": second.paper, "nsftsmc": second.nsftsmc,
                                   "paper_hard": second.paper_hard}},
        "rows": rows, "rescored": [r["index"] for r in top], "best": best["index"],
    })
    write_text(out / "frontier.csv", csv_text(rows))
    figure(rows, top, out / "frontier.png")
    write_json(out / "best.json", gains_with_certificate(best_gains, DEFAULT_ZETA))
    counts = np.bincount([r["search"]["met"] for r in rows])
    print("targets met on the search set: " + ", ".join(f"{k}: {c}" for k, c in enumerate(counts) if c))
    for r in top:
        s, q = r["search"], r["rescore"]
        hard = (f", hard set {s['hard']['n_not_settled']} / {q['hard']['n_not_settled']} never settle"
                if s["hard"] else "")
        print(f"#{r['index']} ({r['origin']}): {s['met']} of {s['of']} on the search set, {q['met']} on the second "
              f"set (min margin {q['min_margin']:+.3f}){hard}; missed there: {', '.join(q['missed']) or 'none'}")
    print(f"best: #{best['index']}; wrote {out}: frontier.json, frontier.csv, frontier.png, best.json")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_reporting_errors(run, args)


if __name__ == "__main__":
    raise SystemExit(main())
