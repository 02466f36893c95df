"""The multi-process path: two jax.distributed processes on localhost, one CPU device each, give the
same Monte-Carlo result as this process with its two devices."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from sfftac_jax.closed_loop import paper_closed_loop
from sfftac_jax.montecarlo import run_rollouts

X0S = np.array([[1.0, 0.5, 0.0, 0.0], [2.95, -1.16, -0.84, 0.85], [1.32, 1.55, 0.41, 0.65]])
T1 = 0.5
TOL = 1.0  # a band two of these states enter within T1, so that settling times are compared


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_on_localhost_match_one_process(tmp_path):
    ics = tmp_path / "ics.npy"
    np.save(ics, X0S)
    port = free_port()
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1", "JAX_PLATFORMS": "cpu"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "sfftac_jax", "montecarlo", "--ics", str(ics), "--controller", "sfftac",
             "--t1", str(T1), "--tol", str(TOL), "--chunk", "2", "--solver", "accurate", "--no-progress",
             "--out", str(tmp_path / f"out{i}"),
             "--coordinator", f"localhost:{port}", "--num-processes", "2", "--process-id", str(i)],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )
        for i in range(2)
    ]
    try:
        logs = [p.communicate(timeout=240)[0] for p in procs]
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail("the two jax.distributed processes did not finish in 240 s")
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-2000:]

    # Only process 0 writes.
    assert not (tmp_path / "out1").exists()
    summary = json.loads((tmp_path / "out0" / "summary.json").read_text())
    assert summary["execution"]["process_count"] == 2
    assert summary["execution"]["n_devices"] == 2
    data = np.load(tmp_path / "out0" / "montecarlo.npz")
    np.testing.assert_array_equal(data["x0"], X0S)

    here = run_rollouts(paper_closed_loop("sfftac"), X0S, T1, chunk=2, tol=TOL, progress=False).metrics
    assert np.isfinite(here["settle_time"]).sum() == 2
    np.testing.assert_array_equal(data["sfftac_success"], here["success"])
    np.testing.assert_allclose(data["sfftac_settle_time"], here["settle_time"], atol=1e-12)
    for key in ("ise", "final_error", "max_abs_u", "steady_state_error"):
        # Up to the solver's accuracy: see assert_metrics_close in test_montecarlo.py.
        np.testing.assert_allclose(data[f"sfftac_{key}"], here[key], rtol=1e-4, atol=1e-5, err_msg=key)
