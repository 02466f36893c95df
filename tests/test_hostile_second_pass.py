"""Hostile and careless input, second pass: interrupts at any moment (SIGINT, SIGTERM), a full disk, files that are
not regular files or claim more than they hold, long and unreadable paths, huge integers, and the benchmarks. Each
case is a refusal (one line, exit 2, nothing written) or a short run; the signal cases are small subprocesses."""

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_cli import assert_refused, files_under, run_cli

from sfftac_jax import interrupts, io
from sfftac_jax.cli import run_reporting_errors
from sfftac_jax.gains import GainsError, load_gains

REPO = Path(__file__).resolve().parents[1]
BIG = "9" * 400
SIMULATE = ["simulate", "--case", "1", "--controller", "sfftac", "--t1", "0.05", "--solver", "fast"]


@pytest.fixture(autouse=True)
def _release():
    yield
    io.release_out_dirs()


def one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ---- interrupts: one signal policy, at any moment ------------------------------------------------------------


def start(argv: list[str], cwd: Path, module: str = "sfftac_jax", **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *argv], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def signal_when_locked(proc: subprocess.Popen, out: Path, signum: int, after_s: float, timeout_s: float = 120):
    """Send signum `after_s` seconds after the run took `out` (it is then compiling), and wait for the exit."""
    deadline = time.monotonic() + timeout_s
    while not (out / io.LOCK_NAME).exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the run never took its output folder"
        time.sleep(0.02)
    time.sleep(after_s)
    proc.send_signal(signum)
    return proc.communicate(timeout=60)


@pytest.mark.parametrize("signum, code, message", [(signal.SIGINT, 130, "interrupted"),
                                                   (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_a_signal_during_compilation_stops_cleanly_and_leaves_nothing(tmp_path, signum, code, message):
    # simulate SIGINT 6 s in (compiling) printed 'interrupted', then a segmentation fault; montecarlo under SIGTERM
    # left its lock file. The folder is taken before the compile, so 0.5 s later the process is compiling.
    out = tmp_path / "out"
    command = ["simulate", "--case", "1", "--controller", "sfftac", "--t1", "10"] if signum == signal.SIGINT else \
        ["montecarlo", "--n", "64", "--t1", "1", "--no-progress"]
    proc = start([*command, "--out", str(out)], tmp_path)
    _, err = signal_when_locked(proc, out, signum, 0.5)
    assert proc.returncode == code, err
    assert err.strip().splitlines()[-1] == message and "Traceback" not in err and "Fatal" not in err
    assert not out.exists()  # the lock, the staging folder and the folder this run created: all gone


def test_a_signal_into_an_existing_folder_keeps_the_users_files(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("the user's")
    proc = start([*SIMULATE, "--out", str(out)], tmp_path)
    _, err = signal_when_locked(proc, out, signal.SIGTERM, 0.2)
    assert proc.returncode == 143, err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_the_tuner_stopped_before_its_first_checkpoint_leaves_nothing(tmp_path):
    # Ctrl-C 20 s in (the starting evaluation): 'FATAL: exception not rethrown', exit -6, gains.json left.
    out = tmp_path / "out"
    argv = ["--iters", "2", "--batch", "1", "--horizon", "0.1", "--heldout", "2", "--heldout-t1", "0.5",
            "--no-deployment", "--test", "0", "--adversary", "0", "--rate", "continuous", "--out", str(out)]
    proc = start(argv, tmp_path, module="tuning.optimize_gains", env={**os.environ, "PYTHONPATH": str(REPO)})
    _, err = signal_when_locked(proc, out, signal.SIGINT, 1.0)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "FATAL" not in err
    assert not out.exists()


def test_the_tuner_stopped_in_its_loop_leaves_a_checkpoint_to_resume(tmp_path):
    # Later in the loop the same Ctrl-C exits 130 with a checkpoint, now through the signal policy, and SIGTERM too.
    from tuning import checkpoint

    out = tmp_path / "out"
    argv = ["--iters", "400", "--batch", "1", "--horizon", "0.1", "--heldout", "2", "--heldout-t1", "0.5",
            "--no-deployment", "--test", "0", "--adversary", "0", "--eval-every", "1000", "--checkpoint-every", "1000",
            "--rate", "continuous", "--out", str(out)]
    proc = start(argv, tmp_path, module="tuning.optimize_gains", env={**os.environ, "PYTHONPATH": str(REPO)})
    deadline = time.monotonic() + 240
    while not (out / "history.csv").exists() or len((out / "history.csv").read_text().splitlines()) < 3:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    said, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "stopped after iteration" in said and "continue with --resume" in said and "Traceback" not in err
    doc, _ = checkpoint._read(out / checkpoint.FILENAME)
    assert doc["state"]["iteration"] >= 1  # written by the stop: the periodic checkpoint was at iteration 0 only
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.npz", "gains.json", "history.csv"]


def test_a_failure_caused_by_the_same_ctrl_c_exits_as_the_signal(monkeypatch, capsys):
    # bound --jit: Ctrl-C reaches gcc too, and CasADi's "Compilation failed" came back as a traceback, exit 1.
    stopped = []

    def stop(signum):
        stopped.append(signum)
        raise SystemExit(interrupts.exit_code(signum))  # what os._exit would end the process with

    monkeypatch.setattr(interrupts, "_pending", signal.SIGINT)
    monkeypatch.setattr(interrupts, "stop", stop)

    def compiling(args):
        raise RuntimeError("shell_compiler.cpp:245: Compilation failed")

    with pytest.raises(SystemExit) as e:
        run_reporting_errors(compiling, None)
    assert e.value.code == 130 and stopped == [signal.SIGINT]


def test_a_stop_waits_for_the_output_set_to_be_complete(tmp_path, monkeypatch):
    monkeypatch.setattr(interrupts, "_installed", True)
    monkeypatch.setattr(interrupts, "_pending", None)
    stops = []
    monkeypatch.setattr(interrupts, "stop", stops.append)
    out = io.prepare_out_dir(tmp_path / "out")
    real_replace = os.replace

    def replace(src, dst):
        if interrupts.received() is None:
            interrupts._asked(signal.SIGTERM, in_main=True)  # SIGTERM arrives at the first rename
        assert stops == []  # and waits for the last
        real_replace(src, dst)

    with io.output_set(out) as stage:
        io.write_text(stage / "a.txt", "a\n")
        io.write_text(stage / "b.txt", "b\n")
        monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(os, "replace", real_replace)
    assert stops == [signal.SIGTERM]
    assert [p.name for p in files_under(out) if p.name != io.LOCK_NAME] == ["a.txt", "b.txt"]


def test_the_tuner_refuses_sets_larger_than_memory(tmp_path, capsys):
    from tuning import optimize_gains

    out = tmp_path / "out"
    assert optimize_gains.main(["--heldout", "1000000000000", "--out", str(out)]) == 2
    line = one_line(capsys)
    assert "--heldout" in line and "at most about" in line
    assert not out.exists()


# ---- files that are not what they seem ------------------------------------------------------------------------


def test_a_fifo_as_gains_is_refused_without_blocking(tmp_path, capsys):
    fifo = tmp_path / "gains.json"
    os.mkfifo(fifo)
    out = tmp_path / "out"
    start_s = time.monotonic()
    assert_refused([*SIMULATE, "--gains", str(fifo), "--out", str(out)], out, capsys, "FIFO", "not a regular file")
    assert time.monotonic() - start_s < 30


def test_dev_zero_as_gains_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    assert_refused([*SIMULATE, "--gains", "/dev/zero", "--out", str(out)], out, capsys, "character device")


def test_a_huge_gains_file_is_refused_unread(tmp_path):
    path = tmp_path / "gains.json"
    with open(path, "wb") as f:
        f.truncate(io.JSON_MAX_BYTES + 1)  # sparse: no disk used
    with pytest.raises(GainsError, match="more than the"):
        load_gains(path)


def test_an_npy_header_that_claims_a_huge_array_is_refused_before_allocating(tmp_path, capsys):
    path = tmp_path / "ics.npy"
    header = {"descr": "<f8", "fortran_order": False, "shape": (10**12, 4)}
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, header)
        f.write(b"\0" * 64)
    out = tmp_path / "out"
    assert_refused(["montecarlo", "--ics", str(path), "--out", str(out)], out, capsys, "--ics", "(1000000000000, 4)",
                   "holds 64 bytes")


def test_an_npz_member_that_claims_more_than_it_holds_is_refused(tmp_path):
    import zipfile

    path = tmp_path / "bound.npz"
    with zipfile.ZipFile(path, "w") as z, z.open("x0.npy", "w") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 4)})
    with pytest.raises(io.InputError, match="announces shape"):
        io.load_npz(path, "--bound:")


def test_a_gains_file_with_a_byte_order_mark_is_accepted(tmp_path):
    path = tmp_path / "gains.json"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps({"k1": 2.0}).encode())
    assert float(load_gains(path).k1) == 2.0


def chain_urdf(n: int, mimic: bool = False) -> str:
    """A serial chain of n revolute joints; with `mimic`, the last joint follows the first."""
    follows = '<mimic joint="j0"/>'
    links = ['<link name="base"/>'] + [
        f'<link name="l{i}"><inertial><origin xyz="0.1 0 0"/><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" '
        'iyy="0.01" iyz="0" izz="0.01"/></inertial></link>' for i in range(n)]
    joints = [
        f'<joint name="j{i}" type="revolute"><parent link="{"base" if i == 0 else f"l{i - 1}"}"/><child link="l{i}"/>'
        f'<origin xyz="0.2 0 0"/><axis xyz="0 0 1"/><limit effort="10" lower="-3" upper="3" velocity="1"/>'
        f'{follows if mimic and i == n - 1 else ""}</joint>' for i in range(n)]
    return '<robot name="chain">' + "".join(links + joints) + "</robot>"


@pytest.mark.parametrize("n, mimic, needles", [(3, True, ("<mimic>", "j2")), (40, False, ("40 actuated joints", "12"))],
                         ids=["mimic", "40-joints"])
def test_urdfs_that_would_run_wrong_or_never_finish_are_refused(tmp_path, capsys, n, mimic, needles):
    pytest.importorskip("adam")
    path = tmp_path / "arm.urdf"
    path.write_text(chain_urdf(n, mimic))
    out = tmp_path / "out"
    assert_refused([*SIMULATE[:4], "nsftsmc", "--t1", "0.01", "--solver", "fast", "--robot", str(path),
                    "--out", str(out)], out, capsys, *needles)


def test_a_bound_file_with_a_negative_ise_star_is_refused(tmp_path):
    from tuning.gap import load_bound

    path = tmp_path / "bound.npz"
    np.savez(path, x0=np.zeros((2, 4)), ise_star=np.array([1.0, -3.0]), converged=np.array([True, True]))
    with pytest.raises(ValueError, match="row 1 is -3"):
        load_bound(path)


# ---- a full disk, long names, permissions --------------------------------------------------------------------


def test_a_full_disk_leaves_none_of_the_outputs(tmp_path):
    # prlimit --fsize=20000: a traceback (Errno 27) and summary.json and trajectory.npz left, looking complete.
    out = tmp_path / "out"
    command = [sys.executable, "-m", "sfftac_jax", *SIMULATE, "--out", str(out)]
    if shutil.which("prlimit"):  # not preexec_fn: Python code between fork and exec can deadlock a threaded parent
        proc = subprocess.run(["prlimit", "--fsize=20000", *command], cwd=tmp_path, capture_output=True, text=True,
                              timeout=300)
    else:
        def limit():
            resource.setrlimit(resource.RLIMIT_FSIZE, (20000, resource.RLIM_INFINITY))

        proc = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=300, preexec_fn=limit)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "File too large" in lines[0] and str(out / "trajectory") in lines[0], lines
    assert not out.exists()


def test_a_failed_write_in_an_output_set_leaves_no_output(tmp_path):
    out = io.prepare_out_dir(tmp_path / "out")
    (out / "summary.json").write_text('{"an earlier run": true}\n')
    with pytest.raises(io.OutputError, match="trajectory.png"), io.output_set(out) as stage:
        io.write_json(stage / "summary.json", {"new": True})
        with io.atomic_path(stage / "trajectory.png") as tmp:
            tmp.write_bytes(b"half")
            raise OSError(27, "File too large")
    assert [p.name for p in files_under(out) if p.name != io.LOCK_NAME] == ["summary.json"]
    assert json.loads((out / "summary.json").read_text()) == {"an earlier run": True}


@pytest.mark.parametrize("make", [lambda t: t / ("x" * 300), lambda t: t / "/".join(["y" * 200] * 25)],
                         ids=["300-character-name", "5000-character-path"])
def test_an_out_name_too_long_is_one_line(tmp_path, capsys, make):
    out = make(tmp_path)
    assert run_cli([*SIMULATE, "--out", str(out)]) == 2
    assert "File name too long" in one_line(capsys)
    assert list(tmp_path.iterdir()) == []


def denied(monkeypatch, method: str, under: Path) -> None:
    """Path.<method> raises PermissionError below `under`, as for a user without the right (root has them all)."""
    import pathlib

    real = getattr(pathlib.Path, method)

    def refusing(self, *args, **kwargs):
        if str(self).startswith(str(under)) and self != under:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, method, refusing)


def test_a_permission_refused_on_out_or_resume_is_one_line(tmp_path, monkeypatch, capsys):
    from tuning import optimize_gains

    denied(monkeypatch, "exists", tmp_path / "locked")
    assert run_cli([*SIMULATE, "--out", str(tmp_path / "locked" / "out")]) == 2
    assert "Permission denied" in one_line(capsys)
    denied(monkeypatch, "is_file", tmp_path / "run")
    assert optimize_gains.main(["--resume", str(tmp_path / "run")]) == 2
    line = one_line(capsys)
    assert "--resume" in line and "Permission denied" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permissions")
def test_an_out_whose_parent_cannot_be_searched_is_one_line(tmp_path, capsys):
    parent = tmp_path / "locked"
    parent.mkdir()
    parent.chmod(0o600)
    try:
        assert run_cli([*SIMULATE, "--out", str(parent / "out")]) == 2
        assert "Permission denied" in one_line(capsys)
    finally:
        parent.chmod(0o700)
    assert list(parent.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permissions")
def test_a_resume_folder_without_permission_is_one_line(tmp_path, capsys):
    from tuning import optimize_gains

    folder = tmp_path / "run"
    folder.mkdir()
    folder.chmod(0)
    try:
        assert optimize_gains.main(["--resume", str(folder)]) == 2
        line = one_line(capsys)
    finally:
        folder.chmod(0o700)
    assert "--resume" in line and "Permission denied" in line


# ---- numbers ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, needles", [
    (["montecarlo", "--n", BIG], ("--n", "400 characters")),
    (["bound", "--plant-seed", BIG], ("--plant-seed", "2^32")),
    (["bound", "--plant-seed", str(2**64)], ("--plant-seed", "2^32")),
    (["bound", "--max-refinements", BIG], ("--max-refinements",)),
    (["montecarlo", "--n", "2", "--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"],
     ("--coordinator", "HOST:PORT")),
    (["montecarlo", "--n", "2", "--coordinator", "localhost:99999", "--num-processes", "2", "--process-id", "0"],
     ("--coordinator", "65535")),
    (["montecarlo", "--n", "2", "--process-id", BIG], ("--process-id",)),
    (["montecarlo", "--n", "2", "--payload", "-1:0"], ("--payload", "cannot be negative")),
], ids=["n-400-digits", "plant-seed-400-digits", "plant-seed-2^64", "max-refinements", "coordinator-no-port",
        "coordinator-bad-port", "process-id", "negative-payload"])
def test_numbers_out_of_range_are_one_line(tmp_path, capsys, argv, needles):
    out = tmp_path / "out"
    assert_refused([*argv, "--out", str(out)], out, capsys, *needles)


# ---- the benchmarks -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, argv, needles", [
    ("throughput", ["--lanes", "0"], ("--lanes",)),
    ("throughput", ["--seed", BIG], ("--seed", "2^32")),
    ("throughput", ["--t1", "1e9"], ("--t1", "1000 s")),
    ("throughput", ["--out", "FOLDER"], ("is a folder",)),
    ("tuner", ["--work", ""], ("empty",)),
    ("robots", ["--robots", "foo"], ("unknown robot 'foo'",)),
    ("digital", ["--noise-seed", BIG], ("--noise-seed",)),
    ("tuner_step", ["--robot", "foo"], ("unknown robot 'foo'",)),
    ("tuner_step", ["--horizon", "nan"], ("--horizon",)),
], ids=["throughput-lanes-0", "throughput-seed", "throughput-t1", "throughput-out-folder", "tuner-work-empty",
        "robots-foo", "digital-noise-seed", "tuner_step-robot", "tuner_step-horizon-nan"])
def test_benchmarks_refuse_bad_input_in_one_line_and_write_nothing(tmp_path, capsys, name, argv, needles):
    import importlib

    main = importlib.import_module(f"benchmarks.{name}").main
    results = tmp_path / "results"
    argv = [str(tmp_path) if a == "FOLDER" else a for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(results / "x.json")]
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    assert code == 2
    line = one_line(capsys)
    for needle in needles:
        assert needle in line, line
    assert not results.exists()


def test_fair_table_says_a_bad_robot_once(tmp_path, capsys):
    from tuning import fair_table

    out = tmp_path / "out"
    assert fair_table.main(["--robot", "foo", "--out", str(out)]) == 2
    assert "unknown robot 'foo'" in one_line(capsys)
    assert not out.exists()
