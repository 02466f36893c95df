"""`python -m tuning.frontier`: every target at once, on a search set (tuning/frontier.py)."""

import csv
import json
import math
from pathlib import Path

import jax
import numpy as np
import pytest

from sfftac_jax.bounds import DEFAULT_ZETA, gains_with_certificate, t_max
from sfftac_jax.controllers import load_params
from sfftac_jax.gains import SFFTACGains
from sfftac_jax.io import write_json
from sfftac_jax.parameters import to_dict
from sfftac_jax.robots import get_robot
from sfftac_jax.uncertainty import PlantSpread, batch_of, sample_heavy_plants, sample_plants
from tuning import frontier, heldout
from tuning.evaluation import PAPER_T_MAX, score_targets
from tuning.objective import CostWeights

REPO = Path(__file__).resolve().parents[1]
GAINS = REPO / "tuning" / "tuned_gains.json"


@pytest.mark.parametrize("name, target, want", [
    ("nominal_mean_ise_ratio", {"ratio": 0.80, "at_most": 0.82, "met": True}, 0.02 / 0.82),
    ("1khz_noise_1e-3_uncertain_settled", {"n_not_settled": 3, "at_most": 2, "n": 128, "met": False}, -0.5),
    ("uncertain_all_settled", {"n_not_settled": 0, "n": 64, "met": True}, 0.0),
    ("nominal_settle_time_p95_no_worse_than_nsftsmc", {"after": 3.0, "nsftsmc": 3.2, "met": True}, 0.0625),
    ("uncertain_settle_time_p95_at_most_4.5s", {"after": math.inf, "at_most": 4.5, "met": False}, -math.inf),
    ("uncertain_settle_time_p95_at_most_4.5s", {"after": 5.4, "at_most": 4.5, "met": False}, -0.2),
    ("nominal_steady_state_error_lower", {"before": 4e-3, "after": 1e-3, "met": True}, 0.75),
    ("nominal_peak_abs_u_within_u_max", {"peak_abs_u": [27.0, 10.0], "u_max": [30.0, 20.0], "met": True}, 0.1),
    ("t_max_within_paper", {"t_max": 18.0, "paper_t_max": 16.0, "met": False}, -0.125),
])  # fmt: skip
def test_margin_is_the_fraction_of_the_limit_to_spare(name, target, want):
    got = frontier.margin(name, target)
    assert got == pytest.approx(want, rel=1e-12)
    assert (got >= 0) == target["met"]


def test_ranking_puts_targets_first_then_the_hard_set_then_the_margin():
    def score(met, hard, m):
        return {"met": met, "hard": None if hard is None else {"n_not_settled": hard}, "min_margin": m}

    order = [score(22, 3, 0.5), score(22, 0, -0.1), score(21, 0, 0.9), score(22, 0, 0.2), score(22, None, 0.1)]
    ranked = sorted(order, key=frontier.rank_key, reverse=True)
    assert ranked == [order[3], order[4], order[1], order[0], order[2]]


def test_candidates_are_certified_and_begin_with_the_starts():
    starts = [load_params(GAINS, "sfftac")[1], SFFTACGains()]
    drawn = frontier.draw_candidates(starts, 7, 0.3, seed=0)
    assert [o for o, _ in drawn[:2]] == ["start 0", "start 1"]
    assert [to_dict(g) for _, g in drawn[:2]] == [to_dict(s) for s in starts]
    assert all(t_max(g, DEFAULT_ZETA) <= PAPER_T_MAX * (1 + 1e-9) for _, g in drawn)
    assert len({json.dumps(to_dict(g), sort_keys=True) for _, g in drawn}) == 7
    assert [to_dict(g) for _, g in frontier.draw_candidates(starts, 7, 0.3, seed=0)] == [to_dict(g) for _, g in drawn]
    assert to_dict(frontier.draw_candidates(starts, 7, 0.3, seed=1)[2][1]) != to_dict(drawn[2][1])


def test_a_search_scores_every_target_as_the_independent_check_does(tmp_path, capsys):
    """The search set drawn with tuning.independent's seeds: the committed gains' targets there equal those of
    tuning.evaluation.score_targets on the same rows; the second set, drawn with the same seeds, repeats them."""
    paper = tmp_path / "paper.json"
    write_json(paper, gains_with_certificate(SFFTACGains()))
    out = tmp_path / "fr"
    seeds = ["--seed", "5000", "--plant-seed", "6000", "--noise-seed", "7000"]
    again = ["--rescore-seed", "5000", "--rescore-plant-seed", "6000", "--rescore-noise-seed", "7000"]
    hard = ["--hard", "2", "--hard-seed", "5", "--hard-plant-seed", "6", "--rescore-hard-seed", "5",
            "--rescore-hard-plant-seed", "6"]
    argv = ["--starts", f"{GAINS},{paper}", "--candidates", "3", "--n", "3", *seeds, "--top", "2", "--rescore", "3",
            *again, *hard, "--t1", "0.5", "--out", str(out)]
    assert frontier.main(argv) == 0
    assert "best: #" in capsys.readouterr().out
    got = json.loads((out / "frontier.json").read_text())
    assert [r["origin"] for r in got["rows"][:2]] == ["start 0", "start 1"]

    arm = get_robot("two-link").true_arm
    x0s = heldout.heldout_states(5000, 3)
    sets = {"nominal": (x0s, batch_of(arm, 3)),
            "uncertain": (x0s, sample_plants(jax.random.PRNGKey(6000), 3, PlantSpread(0.2, (0.0, 0.5)), arm))}
    tuned = load_params(GAINS, "sfftac")[1]
    _, want, _ = score_targets("two-link", "sfftac", SFFTACGains(), tuned, sets, 0.5, 7000, 30.0, CostWeights())
    search = got["rows"][0]["search"]
    assert set(search["targets"]) == set(want) and search["of"] == len(want) == 22
    for name, t in want.items():
        assert search["targets"][name]["met"] == t["met"], name
        for key in ("ratio", "after"):
            if isinstance(t.get(key), float) and math.isfinite(t[key]):
                assert search["targets"][name][key] == pytest.approx(t[key], rel=1e-12), name
    assert search["met"] == sum(t["met"] for t in want.values())
    # the paper's gains against themselves: every ratio 1, so every ratio target at 0.82-0.90 missed
    assert all(t["ratio"] == pytest.approx(1.0, rel=1e-12)
               for t in got["rows"][1]["search"]["targets"].values() if "ratio" in t)

    # the hard set: tuning.independent's definition of settling on heavy plants drawn with its seeds
    heavy = sample_heavy_plants(jax.random.PRNGKey(6), 2, PlantSpread(0.2, (0.0, 0.5)))
    hard_rows = (heldout.heldout_states(5, 2), heavy)
    settle = heldout.evaluate(get_robot("two-link").closed_loop("sfftac", tuned), hard_rows, 0.5)["settle_time"]
    assert search["hard"]["n"] == 2 and search["hard"]["n_not_settled"] == int((~np.isfinite(settle)).sum())
    assert got["search_set"]["hard"]["seed"] == 5 and got["references"]["search"]["paper_hard"]["n"] == 2

    assert len(got["rescored"]) == 2 and got["best"] in got["rescored"]
    for r in (got["rows"][i] for i in got["rescored"]):
        assert r["rescore"]["targets"] == r["search"]["targets"]
    best = load_params(out / "best.json", "sfftac")[1]
    assert to_dict(best) == got["rows"][got["best"]]["gains"]
    with open(out / "frontier.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["met"]) for r in rows] == [r["search"]["met"] for r in got["rows"]]
    assert [int(r["hard_not_settled"]) for r in rows] == [r["search"]["hard"]["n_not_settled"] for r in got["rows"]]
    assert (out / "frontier.png").stat().st_size > 0


def test_bad_starts_exit_2_and_write_nothing(tmp_path, capsys):
    slow = SFFTACGains(k2=0.1, lambda2=0.1)
    assert t_max(slow, DEFAULT_ZETA) > PAPER_T_MAX
    uncertified = tmp_path / "slow.json"
    write_json(uncertified, gains_with_certificate(slow))
    out = tmp_path / "fr"
    for starts, message in [(str(uncertified), "is not certified"), (str(tmp_path / "missing.json"), "missing.json"),
                            (",", "at least one gains file")]:
        assert frontier.main(["--starts", starts, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
        assert not out.exists()
    nominal = ["--hard", "8", "--plant-spread", "0", "--payload", "0:0"]
    for starts, message in [(str(GAINS), "the heavy half of the uncertainty box")]:
        assert frontier.main(["--starts", starts, *nominal, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
        assert not out.exists()
