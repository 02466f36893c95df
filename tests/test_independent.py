"""`python -m tuning.independent`: the report's targets on fresh states (tuning/independent.py)."""

import json
from pathlib import Path

import numpy as np
import pytest

from sfftac_jax.closed_loop import paper_closed_loop
from sfftac_jax.controllers import load_params
from sfftac_jax.gains import SFFTACGains
from sfftac_jax.metrics import ise
from sfftac_jax.simulate import ACCURATE, simulate
from tuning import heldout, independent

REPO = Path(__file__).resolve().parents[1]
GAINS = REPO / "tuning" / "tuned_gains.json"


def test_the_check_has_the_reports_targets_and_pairs_its_rows(tmp_path, capsys):
    out = tmp_path / "check"
    argv = ["--gains", str(GAINS), "--n", "3", "--t1", "0.5", "--bootstrap", "50", "--out", str(out)]
    assert independent.main(argv) == 0
    got = json.loads((out / "targets.json").read_text())
    report = json.loads((REPO / "tuning" / "report.json").read_text())
    assert set(got["targets"]) == set(report["targets"]) | set(report["deployment"]["targets"])
    assert got["of"] == len(got["targets"]) and got["met"] == sum(t["met"] for t in got["targets"].values())
    assert f"of {got['of']} targets met on 3 fresh states" in capsys.readouterr().out
    # The nominal ISE ratio, from rollouts of the same fresh states one at a time (tuned over paper gains).
    x0s = heldout.heldout_states(5000, 3)
    tuned = load_params(GAINS, "sfftac")[1]

    def mean_ise(gains):
        trajs = [simulate(paper_closed_loop("sfftac", gains), x0, 0.5, solver=ACCURATE) for x0 in x0s]
        return np.mean([float(ise(tr.t, tr.z1)) for tr in trajs])

    ratio = got["targets"]["nominal_mean_ise_ratio"]
    assert ratio["ratio"] == pytest.approx(mean_ise(tuned) / mean_ise(SFFTACGains()), rel=1e-6)
    lo, hi = ratio["interval90"]
    assert lo <= hi
    assert "interval90" in got["targets"]["1khz_noise_1e-3_uncertain_torque_variation_ratio"]
    assert got["states"]["seed"] == 5000 and got["plants"]["seed"] == 6000


def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "check"
    assert independent.main(["--gains", str(tmp_path / "missing.json"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "missing.json" in err and len(err.splitlines()) == 1
    assert not out.exists()
    with pytest.raises(SystemExit) as e:
        independent.main(["--gains", str(GAINS), "--n", "0", "--out", str(out)])
    assert e.value.code == 2 and not out.exists()
