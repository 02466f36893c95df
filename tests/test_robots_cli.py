"""`--robot` on every command: the 6-joint PUMA 560 end to end on tiny horizons, the same summary fields
as the two-link arm, the bound against the controllers, and the refusals (one line, exit 2, nothing written)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from test_cli import assert_refused, run_cli

from sfftac_jax.robots import get_robot

pytest.importorskip("adam")

BAD_URDF = "<robot name='r'><link name='a'/>"  # not even XML


@pytest.mark.parametrize("command", [
    ["simulate", "--case", "1", "--controller", "sfftac"],
    ["montecarlo", "--n", "2"],
    ["bound"],
])
@pytest.mark.parametrize("robot, needle", [("kuka", "unknown robot 'kuka'"), ("BAD", "not a valid URDF")])
def test_bad_robot_is_refused(command, robot, needle, tmp_path, capsys):
    if robot == "BAD":
        robot = str(tmp_path / "bad.urdf")
        (tmp_path / "bad.urdf").write_text(BAD_URDF)
    assert_refused(command + ["--robot", robot, "--out", str(tmp_path / "out")], tmp_path / "out", capsys, needle)


def test_tuner_refuses_a_bad_robot(tmp_path, capsys):
    from tuning import optimize_gains

    assert optimize_gains.main(["--robot", "kuka", "--out", str(tmp_path / "out")]) == 2
    assert "unknown robot 'kuka'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_ics_of_the_wrong_width_are_refused(tmp_path, capsys):
    ics = tmp_path / "ics.npy"
    np.save(ics, np.zeros((3, 4)))
    assert_refused(["montecarlo", "--robot", "puma560", "--ics", str(ics), "--out", str(tmp_path / "out")],
                   tmp_path / "out", capsys, "(N, 12)")


def test_bound_refuses_u_max_for_a_robot_with_its_own_limits(tmp_path, capsys):
    pytest.importorskip("casadi")
    assert_refused(["bound", "--robot", "puma560", "--u-max", "10", "--out", str(tmp_path / "out")],
                   tmp_path / "out", capsys, "--u-max", "description")


# The bound test's NSFTSMC rollout is simulate's over the same 0.04 s: in one worker it reuses this compile.
@pytest.mark.xdist_group("puma_nsftsmc_0.04s")
def test_simulate_puma_writes_every_joint(tmp_path):
    out = tmp_path / "sim"
    assert run_cli(["simulate", "--robot", "puma560", "--case", "2", "--controller", "nsftsmc", "--t1", "0.04",
                    "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    z = np.load(out / "trajectory.npz")
    robot = get_robot("puma560")
    assert summary["robot"]["n_joints"] == 6 and summary["robot"]["u_max"] == list(robot.u_max)
    np.testing.assert_array_equal(summary["x0"], robot.cases[2])
    assert z["q"].shape == (5, 6) and z["u"].shape == (5, 6)
    assert np.all(np.abs(z["u"]) <= robot.u_max * (1 + 1e-12))
    np.testing.assert_allclose(z["q_ref"][0], np.asarray(robot.reference(0.0)[0]), atol=1e-15)
    assert (out / "trajectory.png").stat().st_size > 10_000


def keys(tree, prefix=""):
    """Every key path of a JSON object (lists are leaves)."""
    if not isinstance(tree, dict):
        return set()
    out = set()
    for k, v in tree.items():
        out.add(prefix + k)
        out |= keys(v, prefix + k + ".")
    return out


def test_montecarlo_puma_has_the_two_link_summary_fields(tmp_path):
    common = ["montecarlo", "--n", "2", "--t1", "0.05", "--controller", "sfftac", "--no-progress"]
    assert run_cli(common + ["--out", str(tmp_path / "two")]) == 0
    assert run_cli(common + ["--robot", "puma560", "--plant-spread", "0.2", "--payload", "0:0.5",
                             "--out", str(tmp_path / "puma")]) == 0
    two = json.loads((tmp_path / "two" / "summary.json").read_text())
    puma = json.loads((tmp_path / "puma" / "summary.json").read_text())
    assert keys(two) == keys(puma)
    assert puma["robot"]["n_joints"] == 6 and two["robot"]["n_joints"] == 2
    assert len(puma["sfftac"]["max_abs_u_max"]) == 6
    z = np.load(tmp_path / "puma" / "montecarlo.npz")
    assert z["x0"].shape == (2, 12) and z["plant_link_scale"].shape == (2, 6)
    lo, hi = get_robot("puma560").q_range
    assert np.all((z["x0"][:, :6] >= lo) & (z["x0"][:, :6] <= hi))
    assert (tmp_path / "puma" / "joints.png").is_file()


@pytest.mark.xdist_group("puma_nsftsmc_0.04s")
def test_bound_puma_below_both_controllers(tmp_path):
    """ISE* on a 6-joint arm: the library's dynamics in CasADi equal the JAX ones, and no controller beats
    the optimum (over 0.04 s from case 1)."""
    ca = pytest.importorskip("casadi")
    from sfftac_jax.optimal_control import casadi_model, casadi_vector_field

    robot = get_robot("puma560")
    f = casadi_vector_field(ca, casadi_model(robot.true_arm, robot), "full")
    x = np.concatenate([np.array([0.3, 0.9, -1.4, 0.2, -0.5, 0.7]), np.array([0.5, -0.4, 0.3, 1.0, -1.2, 0.6])])
    u, t = np.linspace(-5, 5, 6), 0.37
    xdot = np.asarray(f(t, x, u)[0]).ravel()
    tau = jnp.asarray(u) + robot.disturbance_terms(t)
    qdd = robot.true_arm.forward_dynamics(jnp.asarray(x[:6]), jnp.asarray(x[6:]), tau)
    np.testing.assert_allclose(xdot[6:], np.asarray(qdd), rtol=1e-10, atol=1e-10)

    ics = tmp_path / "ics.npy"
    np.save(ics, np.asarray([robot.cases[1]]))
    out = tmp_path / "bound"
    assert run_cli(["bound", "--robot", "puma560", "--ics", str(ics), "--t1", "0.04", "--no-progress",
                    "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n_converged"] == 1
    row = s["states"][0]
    assert 0 < row["ise_star"] <= min(row["sfftac_ise"], row["nsftsmc_ise"]) * (1 + 1e-3)
    z = np.load(out / "bound.npz")
    assert z["u"].shape[2] == 6 and np.all(np.abs(z["u"][0]) <= robot.u_max * (1 + 1e-9))
