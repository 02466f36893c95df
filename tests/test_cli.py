"""The command line, in-process: what `simulate` and `reproduce` write, `--help`, and every error
path (exit code 2, one line on stderr, no file written)."""

import json
import math
import re
from pathlib import Path

import diffrax
import numpy as np
import pytest

from sfftac_jax import PAPER_CASES
from sfftac_jax.cli import COMMANDS, main
from sfftac_jax.commands import simulate as simulate_cmd
from sfftac_jax.simulate import SolverConfig

T1 = 0.5
N = 51  # 0, 0.01, ..., 0.5
U_MAX = 30.0

# The paper's figures 2-19 (captions of Section IV), named as the brief asks.
PAPER_FIGURE_FILES = {
    "fig02_q1_case1_sfftac.png", "fig03_q1_case2_sfftac.png", "fig04_q2_case1_sfftac.png",
    "fig05_q2_case2_sfftac.png", "fig06_z1_case1_sfftac.png", "fig07_z1_case2_sfftac.png",
    "fig08_z2_case1_sfftac.png", "fig09_z2_case2_sfftac.png", "fig10_theta_hat_case1_sfftac.png",
    "fig11_theta_hat_case2_sfftac.png", "fig12_u_case1_sfftac.png", "fig13_u_case2_sfftac.png",
    "fig14_q1_case1_nsftsmc.png", "fig15_q2_case1_nsftsmc.png", "fig16_z1_case1_nsftsmc.png",
    "fig17_q1_case2_nsftsmc.png", "fig18_q2_case2_nsftsmc.png", "fig19_z1_case2_nsftsmc.png",
}  # fmt: skip


def run_cli(argv: list[str]) -> int:
    """main(argv)'s exit code, also when argparse exits by itself."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


def files_under(path: Path) -> list[Path]:
    """Every file below `path`, hidden temporaries included; [] if it does not exist."""
    return sorted(p for p in path.rglob("*") if p.is_file()) if path.exists() else []


def paper_reference(t: np.ndarray) -> np.ndarray:
    """q_d(t) (N, 2) from the paper's formulas."""
    return np.stack(
        [1.25 - 1.4 * np.exp(-t) + 0.35 * np.exp(-4 * t), 1.25 + np.exp(-t) - 0.25 * np.exp(-4 * t)], axis=1
    )


def assert_refused(argv: list[str], out: Path, capsys, *needles: str) -> str:
    """Exit code 2, exactly one stderr line naming every needle, nothing below `out`."""
    code = run_cli(argv)
    err_lines = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert code == 2
    assert len(err_lines) == 1, err_lines
    for needle in needles:
        assert needle in err_lines[0], err_lines[0]
    assert files_under(out) == []
    return err_lines[0]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """`simulate --case 1 --controller sfftac --t1 0.5`: (exit code, output folder)."""
    out = tmp_path_factory.mktemp("simulate") / "out"
    return main(["simulate", "--case", "1", "--controller", "sfftac", "--t1", str(T1), "--out", str(out)]), out


def test_simulate_writes_the_trajectory_and_summary(simulated):
    code, out = simulated
    assert code == 0
    assert [p.name for p in files_under(out)] == ["summary.json", "trajectory.npz", "trajectory.png"]

    with np.load(out / "trajectory.npz") as data:
        assert sorted(data.files) == sorted(["t", "q", "qd", "q_ref", "u", "v", "z1", "z2", "eta", "theta_hat"])
        d = {k: data[k] for k in data.files}
    assert d["t"].shape == (N,)
    np.testing.assert_allclose(np.diff(d["t"]), 0.01, rtol=1e-9)
    assert d["t"][0] == 0.0 and d["t"][-1] == pytest.approx(T1)
    for key in ("q", "qd", "q_ref", "u", "v", "z1", "z2", "eta"):
        assert d[key].shape == (N, 2), key
    assert d["theta_hat"].shape == (N,)

    np.testing.assert_allclose(d["q"][0], PAPER_CASES[1][:2])
    np.testing.assert_allclose(d["qd"][0], PAPER_CASES[1][2:])
    np.testing.assert_allclose(d["q_ref"], paper_reference(d["t"]), atol=1e-12)
    np.testing.assert_allclose(d["z1"], d["q"] - d["q_ref"], atol=1e-12)
    np.testing.assert_allclose(d["u"], np.clip(d["v"], -U_MAX, U_MAX), atol=1e-12)
    assert d["theta_hat"][0] == 0.0 and np.all(d["eta"][0] == 0.0)

    summary = json.loads((out / "summary.json").read_text())
    assert summary["case"] == 1 and summary["controller"] == "sfftac" and summary["t1"] == T1
    err = np.max(np.abs(d["z1"]), axis=1)
    assert summary["ise"] == pytest.approx(np.trapezoid(np.sum(d["z1"] ** 2, axis=1), d["t"]), rel=1e-9)
    assert summary["peak_abs_u"] == pytest.approx(np.max(np.abs(d["u"]), axis=0).tolist(), rel=1e-12)
    # Over 0.5 s the steady-state window is the whole horizon.
    assert summary["steady_state_error"] == pytest.approx(math.sqrt(np.mean(err**2)), rel=1e-9)
    # The certificate of the gains: eq. (54) at zeta = 0.5 is (9/2 + 30/7) / zeta for the paper gains.
    assert summary["bounds"]["zeta"] == 0.5
    assert summary["bounds"]["T_max"] == pytest.approx(2 * (4.5 + 30 / 7))
    assert summary["bounds"]["T_max_zeta_to_1"] == pytest.approx(4.5 + 30 / 7)
    assert summary["bounds"]["T_star"] < summary["bounds"]["T_max"]


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_help(command, capsys):
    argv = ["--help"] if command is None else [command, "--help"]
    assert run_cli(argv) == 0
    assert "usage:" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--case", "3", "--controller", "sfftac"], "--case"),
        (["--case", "1", "--controller", "pid"], "--controller"),
        (["--case", "1", "--controller", "sfftac", "--t1", "0"], "--t1"),
        (["--case", "1", "--controller", "sfftac", "--t1=-1"], "--t1"),
        (["--case", "1", "--controller", "sfftac", "--t1", "0.005"], "--t1"),
        (["--case", "1", "--controller", "sfftac", "--t1", "0.505"], "multiple"),
    ],
)
def test_simulate_refuses_bad_arguments(args, needle, tmp_path, capsys):
    out = tmp_path / "out"
    assert_refused(["simulate", *args, "--out", str(out)], out, capsys, needle)


@pytest.mark.parametrize(
    "content, needles",
    [
        ('{"gamma1": 1.5}', ("'gamma1'", "1.5", "(0, 1)")),
        ('{"k1": 0.5}', ("'k1'", "[1, inf)")),
        ('{"k9": 1.0}', ("'k9'", "unknown")),
        ('{"k1": 1.0,', ("not valid JSON",)),
        (None, ("does not exist",)),
    ],
)
@pytest.mark.parametrize("command", ["simulate", "reproduce"])
def test_bad_gains_files_are_refused(command, content, needles, tmp_path, capsys):
    gains = tmp_path / "gains.json"
    if content is not None:
        gains.write_text(content)
    out = tmp_path / "out"
    case = ["--case", "1", "--controller", "sfftac"] if command == "simulate" else []
    assert_refused([command, *case, "--gains", str(gains), "--t1", str(T1), "--out", str(out)], out, capsys, *needles)


@pytest.mark.parametrize("command", ["simulate", "reproduce"])
def test_unwritable_output_folder_is_refused(command, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    out = blocker / "out"
    case = ["--case", "1", "--controller", "sfftac"] if command == "simulate" else []
    assert_refused([command, *case, "--t1", str(T1), "--out", str(out)], tmp_path / "nothing", capsys, "a_file")
    assert [p.name for p in files_under(tmp_path)] == ["a_file"]
    assert blocker.read_text() == "not a folder"


def test_failed_solve_names_the_time_reached(tmp_path, capsys, monkeypatch):
    # The real failure path: a solver that runs out of steps (one compile, so simulate only;
    # reproduce reads the same SOLVERS entry and reports through the same check_success).
    starved = SolverConfig(solver=diffrax.Tsit5(), rtol=1e-8, atol=1e-8, dt=1e-4, max_steps=5)
    monkeypatch.setitem(simulate_cmd.SOLVERS, "accurate", starved)
    out = tmp_path / "out"
    argv = ["simulate", "--case", "1", "--controller", "sfftac", "--t1", str(T1), "--out", str(out)]
    line = assert_refused(argv, out, capsys, "case 1", "sfftac", "failed")
    assert re.search(r"\bt = \d", line), line


def test_reproduce_writes_every_figure_and_the_comparison(simulated, tmp_path):
    out = tmp_path / "out"
    assert main(["reproduce", "--t1", str(T1), "--out", str(out)]) == 0
    names = {p.name for p in files_under(out)}
    assert names == PAPER_FIGURE_FILES | {"comparison.md", "comparison.json"}
    for name in PAPER_FIGURE_FILES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    report = json.loads((out / "comparison.json").read_text())
    rows = {(r["controller"], r["case"]): r for r in report["results"]}
    assert set(rows) == {(c, k) for c in ("sfftac", "nsftsmc") for k in PAPER_CASES}
    assert [c["id"] for c in report["claims"]] == ["a", "b", "c", "d"]
    assert all(isinstance(c["holds"], bool) for c in report["claims"])

    # The same rollout as `simulate` (saved on a finer grid, then sampled): the same metrics.
    summary = json.loads((simulated[1] / "summary.json").read_text())
    for key in ("ise", "steady_state_error", "peak_abs_u"):
        assert rows[("sfftac", 1)][key] == pytest.approx(summary[key], rel=1e-6), key
    assert rows[("sfftac", 1)]["settling_time"] == summary["settling_time"]  # a grid time, or None (never)

    assert report["bounds"] == summary["bounds"]  # the same gains, the same certificate
    md = (out / "comparison.md").read_text()
    assert md.count("\n| SFFTAC |") == 2 and md.count("\n| NSFTSMC |") == 2
    assert f"T_max = {report['bounds']['T_max']:.3g} s" in md
    for claim in report["claims"]:
        verdict = "holds" if claim["holds"] else "does not hold"
        assert f"({claim['id']}) {claim['claim']}: {verdict}." in md


def synthetic_row(settle, sse, ise, tv, rate, peak_u=30.0, theta_range=1e-4):
    """A comparison row with the fields the claims read (two joints)."""
    return dict(
        settling_time=settle, err_at_claimed_settling=0.01, steady_state_error=sse, ise=ise,
        peak_abs_u=[peak_u, peak_u / 2], peak_abs_v=[2 * peak_u, peak_u], saturated_fraction=0.1,
        total_variation_u=[tv, tv], max_abs_du_dt=[rate, rate / 2], max_abs_du_dt_steady=[rate / 10, rate / 20],
        theta_hat_peak=2.0, theta_hat_final=0.5, theta_hat_range_steady=theta_range,
    )  # fmt: skip


@pytest.mark.parametrize(
    "sfftac, expected",
    [
        (dict(settle=1.9, spread=0.8, sse=1e-3, ise=0.5, tv=10.0, rate=100.0), [False, True, True, True]),
        (dict(settle=2.4, sse=1e-3, ise=0.5, tv=10.0, rate=100.0), [True, True, True, True]),
        (dict(settle=3.2, sse=1e-3, ise=0.5, tv=10.0, rate=100.0), [False, True, True, True]),
        (dict(settle=math.inf, sse=1e-3, ise=0.5, tv=10.0, rate=100.0), [False, True, True, True]),
        (dict(settle=2.4, sse=1e-1, ise=0.5, tv=10.0, rate=100.0), [True, False, True, True]),
        (dict(settle=2.4, sse=1e-3, ise=5.0, tv=10.0, rate=100.0), [True, False, True, True]),
        (dict(settle=2.4, sse=1e-3, ise=0.5, tv=99.0, rate=100.0), [True, True, False, True]),
        (dict(settle=2.4, sse=1e-3, ise=0.5, tv=10.0, rate=1e4), [True, True, False, True]),
        (dict(settle=2.4, sse=1e-3, ise=0.5, tv=10.0, rate=100.0, peak_u=31.0), [True, True, False, True]),
        (dict(settle=2.4, sse=1e-3, ise=0.5, tv=10.0, rate=100.0, theta_range=0.1), [True, True, True, False]),
    ],
)
def test_verdicts_follow_the_numbers(sfftac, expected):
    from sfftac_jax.commands.reproduce import evaluate_claims

    sfftac = dict(sfftac)
    spread = sfftac.pop("spread", 0.4)  # case 2 settles this much later; "nearly the same" is <= 0.5 s
    nsftsmc = dict(settle=2.2, sse=1e-2, ise=1.0, tv=50.0, rate=1e3)
    rows = {}
    for case in PAPER_CASES:
        rows[("sfftac", case)] = synthetic_row(**sfftac)
        rows[("nsftsmc", case)] = synthetic_row(**nsftsmc)
    rows[("sfftac", 2)]["settling_time"] = sfftac["settle"] + spread
    assert [c["holds"] for c in evaluate_claims(rows, U_MAX)] == expected


def test_each_figure_plots_its_rollout_and_quantity():
    from types import SimpleNamespace

    from sfftac_jax.plots import PAPER_FIGURES, draw

    t = np.linspace(0.0, 1.0, 11)

    def fake(offset):
        """Distinct values for every (rollout, signal, joint), so a mix-up shows."""
        sig = {k: offset + j + np.column_stack([t, 2 * t]) for j, k in enumerate(("q", "q_ref", "z1", "z2", "u"))}
        return SimpleNamespace(t=t, theta_hat=offset + 10 + t, **sig)

    rollouts = {(c, k): fake(100 * i) for i, (c, k) in enumerate([("sfftac", 1), ("sfftac", 2), ("nsftsmc", 1),
                                                                   ("nsftsmc", 2)])}  # fmt: skip
    assert {spec.filename for spec in PAPER_FIGURES} == PAPER_FIGURE_FILES
    for spec in PAPER_FIGURES:
        number, what, case, controller = re.fullmatch(r"fig(\d+)_(\w+?)_case(\d)_(\w+)\.png", spec.filename).groups()
        traj = rollouts[(controller, int(case))]
        fig = draw(spec, traj, U_MAX)
        ax = fig.axes[0]
        assert ax.get_title().startswith(f"Fig. {int(number)}. "), ax.get_title()
        assert f"(Case {case}, {controller.upper()})" in ax.get_title()
        plotted = [line.get_ydata() for line in ax.get_lines()]
        if what in ("q1", "q2"):
            j = int(what[1]) - 1
            expected = [traj.q[:, j], traj.q_ref[:, j]]
        elif what == "theta_hat":
            expected = [traj.theta_hat]
        else:
            expected = [getattr(traj, what)[:, 0], getattr(traj, what)[:, 1]]
        for got, want in zip(plotted, expected, strict=False):
            np.testing.assert_array_equal(got, want)
        if what == "u":
            limits = sorted(line.get_ydata()[0] for line in ax.get_lines()[2:])
            assert limits == [-U_MAX, U_MAX]
        else:
            assert len(plotted) == len(expected)


@pytest.mark.xdist_group("reference_solution")  # the program of test_rosenbrock's 10 s STIFF solve, compiled once
def test_simulate_with_the_stiff_tier(tmp_path):
    out = tmp_path / "out"
    argv = ["simulate", "--case", "1", "--controller", "sfftac", "--t1", "10", "--solver", "stiff"]
    assert main([*argv, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solver"] == "stiff" and summary["num_steps"] > 0


def test_unknown_solver_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["simulate", "--case", "1", "--controller", "sfftac", "--solver", "rodas", "--out", str(out)]
    assert run_cli(argv) == 2
    assert "--solver" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("flag", ["--no-saturation", "--no-disturbance"])
def test_montecarlo_refuses_the_stiff_tier_where_it_is_not_validated(flag, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["montecarlo", "--n", "2", "--solver", "stiff", flag, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "validated only with saturation and disturbance on" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
