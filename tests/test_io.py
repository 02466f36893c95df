"""Output files and folders (issue 19, item 9 and the empty --out of item 7): the user's umask, no
temporary that looks like an output, no empty folder left by a failed command, one run per folder."""

import fcntl
import os
import stat

import pytest

from sfftac_jax import io
from sfftac_jax.cli import UsageError, main, run_reporting_errors


@pytest.fixture(autouse=True)
def _release():
    yield
    io.release_out_dirs()  # a test that fails half-way must not leave a folder held for the next one


def files_under(path):
    return sorted(p.relative_to(path).as_posix() for p in path.rglob("*")) if path.exists() else []


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_follow_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        io.write_json(tmp_path / "a.json", {"x": 1})
        io.write_npz(tmp_path / "a.npz", x=[1.0])
        io.write_text(tmp_path / "a.txt", "x\n")
    finally:
        os.umask(old)
    for name in ("a.json", "a.npz", "a.txt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def killed() -> None:
    """What SIGKILL leaves of this process's runs: the lock files with their lists, nothing cleaned up."""
    while io._HELD:
        _, held = io._HELD.popitem()
        if held.lock is not None:
            os.close(held.fd)  # the kernel drops the flock of a dead process
    io._LIVE.clear()


def test_a_killed_run_leaves_leftovers_the_next_run_removes_and_nothing_else(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.tmp").write_text("the user's")
    (out / ".hidden").write_text("the user's")
    (out / ".notes.tmpabcdefgh").write_text("the user's, named like a temporary")
    (out / ".sfftac-jax.staging-abcdefgh").mkdir()  # the user's too: no run listed it
    io.prepare_out_dir(out)
    writing = io.atomic_path(out / "trajectory.png")
    tmp = writing.__enter__()
    tmp.write_bytes(b"\x89PNG half a figure")
    assert tmp.parent == out and tmp.name.startswith(".trajectory.png.tmp") and tmp.suffix != ".png"
    assert io.TEMPORARY.fullmatch(tmp.name)
    staging = io.output_set(out)
    stage = staging.__enter__()
    (stage / "summary.json").write_text("{half")
    killed()
    io.prepare_out_dir(out)  # the next run: removes exactly what the killed one listed
    users = [".hidden", ".notes.tmpabcdefgh", ".sfftac-jax.staging-abcdefgh", "notes.tmp"]
    assert files_under(out) == sorted([*users, io.LOCK_NAME])
    io.release_out_dirs()
    assert files_under(out) == users


def test_an_interrupted_figure_leaves_nothing(tmp_path):
    class Figure:
        def savefig(self, path, **kwargs):
            open(path, "wb").write(b"partial")
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        io.save_figure(Figure(), tmp_path / "f.png")
    assert files_under(tmp_path) == []


def test_a_failed_command_leaves_no_folder_it_created(tmp_path, capsys):
    out = tmp_path / "new" / "deeper" / "out"
    existing = tmp_path / "existing"
    existing.mkdir()

    def failing(args):
        io.prepare_out_dir(args)
        raise UsageError("the solve failed")  # as a RolloutError after the folder was prepared

    assert run_reporting_errors(failing, out) == 2
    assert files_under(tmp_path) == ["existing"]  # new/deeper/out all removed, and the lock file
    assert run_reporting_errors(failing, existing) == 2
    assert existing.is_dir() and files_under(existing) == []

    def writing(args):
        io.write_text(io.prepare_out_dir(args) / "a.txt", "kept\n")
        raise UsageError("failed after writing")

    assert run_reporting_errors(writing, out) == 2
    assert files_under(out) == ["a.txt"]
    assert capsys.readouterr().err.count("error:") == 3


def test_a_folder_held_by_another_run_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    # Another run: its own open file description of the lock file, exclusively locked.
    fd = os.open(out / io.LOCK_NAME, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        with pytest.raises(io.OutputError, match="is in use by another run"):
            io.prepare_out_dir(out)
        code = main(["simulate", "--case", "1", "--controller", "sfftac", "--t1", "0.1", "--out", str(out)])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and "is in use by another run" in err
        assert files_under(out) == [io.LOCK_NAME]  # the other run's lock is left alone
    finally:
        os.close(fd)
    io.prepare_out_dir(out)  # free again
    io.release_out_dirs()
    assert files_under(out) == []


def test_a_folder_is_held_once_per_process(tmp_path):
    a = io.prepare_out_dir(tmp_path / "out")
    assert io.prepare_out_dir(tmp_path / "out") == a  # a second prepare in the same run is not a second run
    io.release_out_dirs()
    assert not (tmp_path / "out").exists()


def test_an_empty_out_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code = main(["simulate", "--case", "1", "--controller", "sfftac", "--t1", "0.1", "--out", ""])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "output folder name is empty" in err
    assert files_under(tmp_path) == []
