"""Hostile and careless input (issue 19, part B): every solver tier through the commands, the gains loader's
limits, batch and horizon bounds, the coordinator timeout, the bound's private compile folder, bounded physical
inputs, and property-based tests that random gains files and --ics arrays give a valid result or one line, exit 2."""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from test_cli import assert_refused, run_cli

from sfftac_jax import PAPER_CASES
from sfftac_jax.cli import UsageError
from sfftac_jax.commands.montecarlo import load_ics
from sfftac_jax.gains import GAIN_KEYS, GainsError, SFFTACGains, load_gains
from sfftac_jax.montecarlo import check_batch_fits
from sfftac_jax.plant import TwoLinkArm
from sfftac_jax.simulate import MAX_T1, save_grid

REPO = Path(__file__).resolve().parents[1]
T1 = "0.05"


def one_error_line(capsys) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:") or ": error:" in line]


# ---- item 2: every solver tier through each command's default engine --------------------------------------------
# Run elsewhere: simulate's accurate and stiff tiers (tests/test_cli.py), montecarlo's accurate tier
# (tests/test_montecarlo.py, through main, where auto picks it), reproduce's one tier, accurate (tests/test_cli.py).


@pytest.mark.parametrize("argv, tier", [
    (["simulate", "--case", "1", "--controller", "sfftac", "--solver", "fast"], "fast"),
    (["montecarlo", "--n", "2", "--controller", "sfftac", "--solver", "fast", "--no-progress"], "fast"),
    # The default, auto: SFFTAC on the two-link arm's nominal plant runs the stiff tier.
    (["montecarlo", "--n", "2", "--controller", "sfftac", "--no-progress"], "stiff"),
], ids=["simulate-fast", "montecarlo-fast", "montecarlo-auto-stiff"])
def test_every_solver_tier_runs_through_the_default_engine(argv, tier, tmp_path):
    # montecarlo --solver fast crashed in the queue (a Python True for `keep`, ~True == -2).
    out = tmp_path / "out"
    assert run_cli([*argv, "--t1", T1, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solver"] == (argv[argv.index("--solver") + 1] if "--solver" in argv else "auto")
    if argv[0] == "montecarlo":
        assert summary["sfftac"]["solver"] == tier
        assert summary["sfftac"]["failed"]["count"] == 0
        metrics = np.load(out / "montecarlo.npz")
        assert metrics["sfftac_success"].all() and np.isfinite(metrics["sfftac_ise"]).all()


def test_queue_uses_no_equinox_internal():
    # A private API (diffrax imports it, the queue need not): jnp.nextafter gives the same 100-ULP clip.
    assert "equinox.internal" not in (REPO / "sfftac_jax" / "queue.py").read_text()


# ---- items 5 and 8: the gains loader --------------------------------------------------------------------------


@pytest.mark.parametrize("content, needles", [
    ('{"k2": ' + "9" * 400 + "}", ("'k2'", "too large")),
    ('{"k2": ' + "9" * 5000 + "}", ("cannot be read as JSON",)),
    ("[" * 200_000 + "]" * 200_000, ("nested too deeply",)),
    ('{"k2": 3.0, "k3": 1.0, "k2": 4.0}', ("'k2'", "more than once")),
    ('{"gamma1": 0.9999999999999999}', ("'gamma1'", "(0, 1)", "0.9999999999999998")),
    ('{"gamma2": 1.0000000000000002}', ("'gamma2'", "(1, inf)", "1.0000000000000004")),
])
def test_hostile_gains_files_give_one_line(content, needles, tmp_path, capsys):
    path = tmp_path / "gains.json"
    path.write_text(content)
    with pytest.raises(GainsError) as info:
        load_gains(path)
    assert "\n" not in str(info.value)
    out = tmp_path / "out"
    argv = ["simulate", "--case", "1", "--controller", "sfftac", "--t1", T1, "--gains", str(path), "--out", str(out)]
    assert_refused(argv, out, capsys, *needles)


def test_gamma_next_to_the_float64_limit_is_admissible(tmp_path):
    path = tmp_path / "gains.json"
    path.write_text('{"gamma1": 0.9999999999999998, "gamma2": 1.0000000000000004}')
    gains = load_gains(path)
    assert (1 + float(gains.gamma1)) / 2 < 1 < (1 + float(gains.gamma2)) / 2


# ---- items 5 and 6: horizon and batch bounded by what the machine holds ---------------------------------------


@pytest.mark.parametrize("t1", ["1e9", "1e5", str(MAX_T1 + 0.01)])
def test_horizon_beyond_max_t1_is_refused(t1, tmp_path, capsys):
    out = tmp_path / "out"
    assert_refused(["montecarlo", "--n", "2", "--t1", t1, "--out", str(out)], out, capsys, "--t1", f"{MAX_T1:g} s")
    assert len(save_grid(MAX_T1)) == round(MAX_T1 / 0.01) + 1  # the limit itself is accepted


def test_batch_beyond_memory_is_refused_before_drawing(tmp_path, capsys):
    out = tmp_path / "out"
    line = assert_refused(["montecarlo", "--n", "1000000000000", "--out", str(out)], out, capsys, "--n", "memory")
    assert "at most about" in line


def test_batch_memory_estimate():
    check_batch_fits(4096, 10.0, available=2**30)  # 4096 x 1001 x 24 B = 94 MiB
    with pytest.raises(ValueError, match="at most about"):
        check_batch_fits(10**6, 10.0, available=2**30)


def test_unreachable_coordinator_times_out_with_one_line(tmp_path):
    # Process 1 waits for a coordinator at a port where none listens; jax.distributed would abort after 300 s.
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "sfftac_jax", "montecarlo", "--n", "2", "--t1", T1, "--coordinator",
            "127.0.0.1:1", "--num-processes", "2", "--process-id", "1", "--coordinator-timeout", "1",
            "--out", str(out)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "did not start within 1 s" in lines[0], lines
    assert not out.exists()


# ---- item 7: the bound compiles in a private folder ----------------------------------------------------------


@pytest.mark.skipif(shutil.which("gcc") is None, reason="jit needs gcc")
def test_bound_jit_leaves_no_file_in_the_current_folder(tmp_path, monkeypatch):
    pytest.importorskip("casadi")
    from sfftac_jax.optimal_control import ise_lower_bound

    monkeypatch.chdir(tmp_path)
    before = set(Path(os.environ.get("TMPDIR", "/tmp")).glob("sfftac-bound-jit-*"))
    # 0.13 s: a grid no other test compiles, so the cached solver cannot hide the compile.
    r = ise_lower_bound(PAPER_CASES[1], TwoLinkArm(), 0.13, 30.0, jit=True, coarsest_dt=0.01, max_refinements=0)
    assert r.history[-1][2] == "Solve_Succeeded"
    assert list(tmp_path.iterdir()) == []
    assert set(Path(os.environ.get("TMPDIR", "/tmp")).glob("sfftac-bound-jit-*")) <= before
    assert Path.cwd() == tmp_path


def test_bound_jit_folder_is_removed_on_error(tmp_path, monkeypatch):
    ca = pytest.importorskip("casadi")
    from sfftac_jax import optimal_control as oc

    seen = []

    def failing_nlpsol(*args, **kwargs):
        seen.append(Path.cwd())
        Path("jit_tmp_partial.c").write_text("/* half written */")
        raise RuntimeError("compiler killed")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(ca, "nlpsol", failing_nlpsol)
    model = oc.casadi_model(TwoLinkArm())
    with pytest.raises(RuntimeError, match="compiler killed"):
        oc.nlp_solver.__wrapped__(model, "slow", oc.Grid(0.13, 13, 1), True, ())
    assert Path.cwd() == tmp_path and list(tmp_path.iterdir()) == []
    assert seen and seen[0] != tmp_path and not seen[0].exists()


# ---- item 8: nonsense refused ---------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, needles", [
    (["montecarlo", "--n", "2", "--payload", "0:1e300"], ("--payload", "100 kg")),
    (["montecarlo", "--n", "2", "--q-range", "-1e300", "1e300"], ("--q-range", "100")),
    (["montecarlo", "--n", "2", "--qd-range", "-1e3", "1"], ("--qd-range", "100")),
    (["bound", "--u-max", "1e300"], ("--u-max", "1000 N m")),
])
def test_absurd_physical_inputs_are_refused(argv, needles, tmp_path, capsys):
    out = tmp_path / "out"
    assert_refused([*argv, "--out", str(out)], out, capsys, *needles)


def test_negative_numbers_with_an_exponent_are_numbers(tmp_path):
    from sfftac_jax.cli import build_parser

    args = build_parser().parse_args(["montecarlo", "--q-range", "-1e-1", "2E-1", "--qd-range", "-.5", "-0.25",
                                      "--out", str(tmp_path)])
    assert args.q_range == [-0.1, 0.2] and args.qd_range == [-0.5, -0.25]


def test_huge_initial_states_are_refused(tmp_path, capsys):
    ics = tmp_path / "ics.npy"
    np.save(ics, np.array([[0.0, 0.0, 0.0, 0.0], [1e300, 0.0, 0.0, 0.0]]))
    out = tmp_path / "out"
    assert_refused(["montecarlo", "--ics", str(ics), "--out", str(out)], out, capsys, "--ics", "row 1")


def test_tuner_refuses_a_huge_varpi2_floor_and_an_empty_freeze():
    from tuning.params import Reparam, parse_freeze

    with pytest.raises(ValueError, match=r"--varpi2-floor must lie in \(0, 1\]"):
        Reparam(SFFTACGains(), varpi2_floor=1e300)
    for text in (",", "", " , "):
        with pytest.raises(ValueError, match="names no gain"):
            parse_freeze(text)


@pytest.mark.parametrize("argv, needle", [
    (["--varpi2-floor", "1e300"], "--varpi2-floor"),
    (["--freeze", ","], "--freeze"),
])
def test_tuner_cli_refuses_them_before_writing(argv, needle, tmp_path, capsys):
    from tuning import optimize_gains

    out = tmp_path / "out"
    assert optimize_gains.main([*argv, "--out", str(out)]) == 2
    lines = one_error_line(capsys)
    assert len(lines) == 1 and needle in lines[0], lines
    assert not out.exists() or list(out.iterdir()) == []


# ---- property-based: random gains files and --ics arrays -------------------------------------------------------

JSON_SCALARS = (st.none() | st.booleans() | st.floats(allow_nan=True, allow_infinity=True)
                | st.integers(min_value=-10**500, max_value=10**500) | st.text(max_size=20))
JSON_VALUES = st.recursive(JSON_SCALARS, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)
GAINS_OBJECTS = st.dictionaries(st.sampled_from([*GAIN_KEYS, "certificate", "k 1"]),
                                st.floats(1e-3, 1e3) | JSON_VALUES, max_size=6)


def refused_in_one_line(argv, capsys) -> None:
    code = run_cli(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert len([line for line in err.splitlines() if "error:" in line]) == 1, err
    assert "Traceback" not in err


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(GAINS_OBJECTS | JSON_VALUES)
def test_random_gains_files_load_or_give_one_line(tmp_path, capsys, data):
    path = tmp_path / "gains.json"
    path.write_text(json.dumps(data))
    try:
        gains = load_gains(path)
    except GainsError as e:
        assert "\n" not in str(e)
        out = tmp_path / "out"
        refused_in_one_line(["simulate", "--case", "1", "--controller", "sfftac", "--gains", str(path),
                             "--out", str(out)], capsys)
        assert not out.exists()
        return
    assert isinstance(gains, SFFTACGains)
    assert all(math.isfinite(float(getattr(gains, k))) for k in GAIN_KEYS)


ICS_ARRAYS = hnp.arrays(
    dtype=st.sampled_from([np.float64, np.float32, np.int64, np.bool_, np.complex128, np.dtype("U3")]),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
)  # default elements: every float (NaN, inf, 1e300), every int, any string


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ICS_ARRAYS)
def test_random_ics_arrays_load_or_give_one_line(tmp_path, capsys, x):
    path = tmp_path / "ics.npy"
    np.save(path, x)
    try:
        ics = load_ics(str(path), 2)
    except UsageError as e:
        assert "\n" not in str(e)
        out = tmp_path / "out"
        # montecarlo reads --ics before it compiles anything: a refused file costs no rollout.
        refused_in_one_line(["montecarlo", "--ics", str(path), "--t1", T1, "--no-progress", "--out", str(out)], capsys)
        assert not out.exists()
        return
    assert ics.dtype == np.float64 and ics.ndim == 2 and ics.shape[1] == 4 and ics.shape[0] >= 1
    assert np.all(np.isfinite(ics)) and np.all(np.abs(ics) <= 100)


@pytest.mark.parametrize("command", [["montecarlo", "--n", "2"], ["bound", "--n", "1"]])
def test_a_seed_beyond_64_bits_is_one_line(command, tmp_path, capsys):
    from sfftac_jax.cli import main

    out = tmp_path / "out"
    try:
        code = main([*command, "--seed", "9223372036854775808", "--out", str(out)])
    except SystemExit as e:
        code = e.code
    assert code == 2
    assert len([line for line in capsys.readouterr().err.splitlines() if "error:" in line]) == 1
    assert not out.exists()
