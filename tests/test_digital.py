"""The digital loop (sfftac_jax/digital.py, docs/digital.md): its limit, an independent NumPy implementation
of its definition, common random numbers, gradients with the noise held fixed, vmap, and bad options."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpy_reference as ref
import pytest

import sfftac_jax as S
from sfftac_jax.cli import main
from sfftac_jax.digital import DigitalError, DigitalLoop, row_key, sensor_noise, simulate_digital
from sfftac_jax.metrics import ise
from sfftac_jax.montecarlo import run_rollouts
from sfftac_jax.robots import get_robot

CASE1 = jnp.array(S.PAPER_CASES[1])


def test_a_fast_rate_converges_to_the_continuous_loop():
    loop = S.paper_closed_loop("sfftac")
    cont = S.simulate(loop, CASE1, 0.5)
    fast, _ = simulate_digital(loop, CASE1, 0.5, DigitalLoop(rate=20_000))
    slow, _ = simulate_digital(loop, CASE1, 0.5, DigitalLoop(rate=100))
    ise_c, ise_f, ise_s = (float(ise(tr.t, tr.z1)) for tr in (cont, fast, slow))
    assert abs(ise_f / ise_c - 1) < 0.01
    assert abs(ise_s / ise_c - 1) > abs(ise_f / ise_c - 1)  # the limit is approached, not assumed
    assert float(jnp.max(jnp.abs(fast.q - cont.q))) < 1e-3


@pytest.mark.parametrize("controller, delay", [("sfftac", 0), ("sfftac", 1), ("nsftsmc", 0)])
def test_matches_an_independent_numpy_implementation(controller, delay):
    t1, rate, nq, nqd = 0.3, 1000, 1e-3, 0.1
    digital = DigitalLoop(rate=rate, noise_q=nq, noise_qd=nqd, delay=delay)
    key = row_key(7, 3)
    x0 = np.array([-1.2, 2.0, 0.5, -0.4])
    traj, tv = simulate_digital(S.paper_closed_loop(controller), x0, t1, digital, key)
    eps = np.asarray(sensor_noise(digital, key, int(round(t1 * rate)) + 1, 2))
    ts, q, tv_ref = ref.digital_rollout(controller, x0, t1, rate, eps, nq, nqd, delay)
    np.testing.assert_allclose(np.asarray(traj.t), ts, atol=1e-12)
    np.testing.assert_allclose(np.asarray(traj.q), q, atol=1e-7)
    assert float(tv) == pytest.approx(tv_ref, rel=1e-5)


def test_the_same_seed_gives_the_same_rollout():
    loop = S.paper_closed_loop("sfftac")
    digital = DigitalLoop(rate=500, noise_q=1e-3, noise_qd=0.1)
    a, tv_a = simulate_digital(loop, CASE1, 0.5, digital, row_key(0, 1))
    b, tv_b = simulate_digital(loop, CASE1, 0.5, digital, row_key(0, 1))
    c, _ = simulate_digital(loop, CASE1, 0.5, digital, row_key(0, 2))
    assert np.array_equal(np.asarray(a.q), np.asarray(b.q)) and float(tv_a) == float(tv_b)
    assert not np.array_equal(np.asarray(a.q), np.asarray(c.q))


@pytest.mark.parametrize("options", [dict(velocity="diff", cutoff=100.0, quantization=1e-4), dict(adaptive="exact")])
def test_other_measurements_and_updates_run_and_track(options):
    loop = S.paper_closed_loop("sfftac")
    traj, tv = simulate_digital(loop, CASE1, 1.0, DigitalLoop(rate=1000, noise_q=1e-4, **options), row_key(0, 0))
    base, _ = simulate_digital(loop, CASE1, 1.0, DigitalLoop(rate=1000))
    assert bool(traj.success) and np.isfinite(float(tv))
    assert float(ise(traj.t, traj.z1)) == pytest.approx(float(ise(base.t, base.z1)), rel=0.05)


def test_gradient_with_the_noise_fixed_matches_central_differences():
    """Forward mode through the digital loop, as the tuner takes it (the plant's tangents through each tick's
    Jacobian, `plant_jacobian`), against central differences with the noise held fixed: with respect to gains
    (tangents through every tick) and to the true plant's mass m1 (the rule's direct branch); the direct
    tangents (no plant Jacobian) agree to round-off, and the values are bit for bit the same."""
    digital = DigitalLoop(rate=1000, noise_q=1e-4, noise_qd=1e-2)
    key = row_key(0, 5)
    base = S.paper_closed_loop("sfftac")

    def cost(theta, jacobian=True):
        g = S.SFFTACGains(k2=jnp.exp(theta[0]), lambda1=jnp.exp(theta[1]), varpi2=0.03)
        loop = S.paper_closed_loop("sfftac", g).with_plant(eqx.tree_at(lambda p: p.m1, base.plant, theta[2]))
        traj, tv = simulate_digital(loop, CASE1, 0.5, digital, key, plant_jacobian=jacobian)
        return ise(traj.t, traj.z1) + 1e-5 * tv

    theta = jnp.array([np.log(2.0), 0.0, 1.2])
    grad = np.asarray(jax.jacfwd(cost)(theta))
    h = 1e-5
    fd = [(float(cost(theta.at[i].add(h))) - float(cost(theta.at[i].add(-h)))) / (2 * h) for i in range(3)]
    assert np.all(np.abs(grad) > 1e-6)  # every entry is exercised
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-8)
    # The direct program's own value (has_aux: no compile of its primal alone) against the value of the first.
    direct, value = jax.jacfwd(lambda th: (cost(th, False),) * 2, has_aux=True)(theta)
    np.testing.assert_allclose(grad, np.asarray(direct), rtol=1e-9, atol=1e-13)
    assert float(value) == float(cost(theta))


def test_montecarlo_rows_equal_lone_rollouts():
    loop = S.paper_closed_loop("sfftac")
    digital = DigitalLoop(rate=1000, noise_q=1e-3, noise_qd=0.1)
    x0s = np.array([[1.0, 0.5, 0.0, 0.0], [-2.0, 1.0, 0.5, -0.5], [0.3, -2.5, -1.0, 1.0]])
    mc = run_rollouts(loop, x0s, 0.5, digital=digital, noise_seed=4, progress=False, chunk=2)
    for i, x0 in enumerate(x0s):
        traj, tv = simulate_digital(loop, x0, 0.5, digital, row_key(4, i))
        assert mc.metrics["ise"][i] == pytest.approx(float(ise(traj.t, traj.z1)), rel=1e-9)
        assert mc.metrics["torque_variation"][i] == pytest.approx(float(tv), rel=1e-9)


@pytest.mark.parametrize("kwargs", [dict(rate=0), dict(rate=-5), dict(rate=10**7), dict(rate=1000, delay=2),
                                    dict(rate=1000, noise_q=-1.0), dict(rate=1000, noise_qd=float("nan")),
                                    dict(rate=1000, velocity="diff", cutoff=0.0)])
def test_inadmissible_settings_are_refused(kwargs):
    with pytest.raises(DigitalError):
        DigitalLoop(**kwargs)


def run_cli(argv):
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("flags, needle", [
    (["--rate", "0"], "--rate"), (["--rate", "-100"], "--rate"), (["--rate", "inf"], "--rate"),
    (["--rate", "nan"], "--rate"), (["--rate", "1000.5"], "--rate"), (["--rate", "1000", "--delay", "2"], "--delay"),
    (["--rate", "1000", "--noise-q", "-1e-3"], "--noise-q"), (["--rate", "1000", "--noise-qd", "inf"], "--noise-qd"),
    (["--rate", "1000", "--velocity", "diff:abc"], "--velocity"),
    (["--rate", "1000", "--velocity", "diff"], "--velocity"),
    (["--rate", "1000", "--velocity", "diff:-5"], "--velocity"), (["--noise-q", "1e-3"], "--rate"),
])  # fmt: skip
@pytest.mark.parametrize("command", [["simulate", "--case", "1", "--controller", "sfftac"], ["montecarlo", "--n", "2"]])
def test_bad_digital_flags_give_one_line_and_write_nothing(command, flags, needle, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli([*command, "--t1", "0.1", *flags, "--out", str(out)]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(lines) == 1 and needle in lines[0], lines
    assert not out.exists() or not any(out.iterdir())


def test_simulate_reports_the_digital_setting_and_torque_variation(tmp_path):
    out = tmp_path / "out"
    argv = ["simulate", "--case", "1", "--controller", "sfftac", "--t1", "0.2", "--rate", "500", "--noise-q", "1e-4",
            "--noise-qd", "1e-2", "--noise-seed", "3", "--out", str(out)]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["digital"]["rate_hz"] == 500 and summary["digital"]["noise_seed"] == 3
    traj, tv = simulate_digital(S.paper_closed_loop("sfftac"), CASE1, 0.2,
                                DigitalLoop(rate=500, noise_q=1e-4, noise_qd=1e-2), row_key(3, 0))
    assert summary["torque_variation"] == pytest.approx(float(tv), rel=1e-12)
    np.testing.assert_array_equal(np.load(out / "trajectory.npz")["q"], np.asarray(traj.q))


def test_envelope_writes_its_table_and_heatmap(tmp_path):
    out = tmp_path / "env"
    gains = tmp_path / "gains.json"
    gains.write_text('{"k2": 3.0}')
    argv = ["envelope", "--gains", str(gains), "--n", "2", "--t1", "0.2", "--rates", "500", "--noise-levels",
            "1e-3/1e-1", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    report = json.loads((out / "envelope.json").read_text())
    rows = report["rows"]
    assert len(rows) == 3 * 2  # gains, paper, nsftsmc by nominal, uncertain
    assert {r["controller"] for r in rows} == {"gains", "paper", "nsftsmc"}
    lines = (out / "envelope.csv").read_text().splitlines()
    assert len(lines) == 1 + len(rows) and all(len(line.split(",")) == len(lines[0].split(",")) for line in lines)
    assert (out / "envelope.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a cell is the Monte-Carlo of the same rows and noise
    x0s = get_robot("two-link").sample_states(jax.random.PRNGKey(1000), 2)
    mc = run_rollouts(S.paper_closed_loop("nsftsmc"), x0s, 0.2, digital=DigitalLoop(rate=500, noise_q=1e-3,
                      noise_qd=0.1), noise_seed=3000, progress=False)
    (cell,) = [r for r in rows if r["controller"] == "nsftsmc" and r["plants"] == "nominal"]
    assert cell["mean_ise"] == pytest.approx(float(np.mean(mc.metrics["ise"])), rel=1e-12)


@pytest.mark.parametrize("flags", [["--rates", "0"], ["--rates", "500,500"], ["--noise-levels", "loud"]])
def test_envelope_refuses_bad_grids(flags, tmp_path, capsys):
    out = tmp_path / "env"
    assert run_cli(["envelope", *flags, "--out", str(out)]) == 2
    assert len([line for line in capsys.readouterr().err.splitlines() if "error:" in line]) == 1
    assert not out.exists() or not any(out.iterdir())


def test_a_diverged_row_never_settles_under_vmap():
    """XLA's vmapped max-reduction on a CPU turned the NaN rows of diverged rollouts into -inf, and so into
    settling times of 0.2 s (high gains at 100 Hz diverge within 0.2 s); tracking_error must not."""
    high = S.SFFTACGains(k1=3.23, k2=10.9, k3=0.55, lambda1=73.8, lambda2=10.2, lambda3=70.2, gamma1=0.18,
                         gamma2=1.22, c1=2.87, c2=0.19, c3=40.7, c4=24.0, varpi2=0.28)
    x0s = get_robot("two-link").sample_states(jax.random.PRNGKey(1000), 6)
    mc = run_rollouts(S.paper_closed_loop("sfftac", high), x0s, 10.0, digital=DigitalLoop(rate=100), lanes=3,
                      progress=False)  # at 10 s (not 0.5 or 2) the unguarded max gave -inf on this machine
    failed = ~mc.metrics["success"]
    assert failed.any()
    assert np.all(np.isinf(mc.metrics["settle_time"][failed])) and np.all(np.isinf(mc.metrics["err"][failed, -1]))
