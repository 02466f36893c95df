"""Property test of every command line: command lines drawn from each command's own parser (every flag it has,
with valid and invalid values: small and huge integers, NaN, inf, ranges, empty text, files that are missing,
empty, devices or folders) end with exit code 0 or 2, never a traceback, and an exit 2 leaves nothing written.

A command line that passes every check would go on to compile and run; the test stops it where it takes its
output folder (`prepare_out_dir`, or a benchmark's `check_out`), which every command does after its checks and
before any work, and counts it as accepted (exit 0). The jax.distributed flags are left out: a valid coordinator
would be waited for (tests/test_hostile_input.py covers its timeout)."""

import argparse
import importlib
import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sfftac_jax import io
from sfftac_jax.cli import build_parser, main

SKIPPED = {"-h", "--help", "--out", "--coordinator", "--num-processes", "--process-id", "--coordinator-timeout",
           "--one", "--work"}
"""Flags not drawn: --out is always given (a fresh folder), the rest see the module docstring."""
NUMBERS = ["0", "1", "2", "-1", "0.5", "2.5", "1e9", "-1e300", "nan", "inf", "-inf", "", "x", "9" * 400,
           str(2**64), "0:0.5", "-1:0", "1:0", "0.01", "1,2", "continuous", "diff:50", "measured"]
"""Values tried for every flag, whatever its type: each command's own checks decide."""
FILE_FLAGS = {"--gains", "--ics", "--init", "--bound", "--robot", "--resume", "--freeze"}

COMMANDS = {name: "sfftac_jax" for name in ("simulate", "montecarlo", "reproduce", "envelope")}
COMMANDS["optimize_gains"] = "tuning.optimize_gains"
COMMANDS.update({name: f"benchmarks.{name}" for name in ("throughput", "digital", "accuracy")})


class WouldRun(Exception):
    """Raised where the command takes its output folder: everything before it accepted the command line."""


def parser_of(command: str) -> argparse.ArgumentParser:
    if COMMANDS[command] == "sfftac_jax":
        sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
        return sub.choices[command]
    return importlib.import_module(COMMANDS[command]).build_parser()


def flags_of(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if a.option_strings and not set(a.option_strings) & SKIPPED]


def files(folder: Path) -> dict[str, str]:
    """Paths a file flag is given: missing, empty, a folder, a character device, a JSON object, a .npy."""
    import numpy as np

    (folder / "empty").write_text("")
    (folder / "object.json").write_text('{"k1": 2.0}')
    np.save(folder / "states.npy", np.zeros((2, 4)))
    return {"missing": str(folder / "missing.json"), "empty": str(folder / "empty"), "folder": str(folder),
            "device": "/dev/zero", "json": str(folder / "object.json"), "npy": str(folder / "states.npy"),
            "name": "two-link", "unknown": "foo"}


@st.composite
def command_lines(draw, command: str):
    parser = parser_of(command)
    actions = draw(st.lists(st.sampled_from(flags_of(parser)), max_size=4, unique_by=lambda a: a.dest))
    argv = []
    for a in actions:
        flag = a.option_strings[-1]
        if a.nargs == 0:
            argv.append(draw(st.sampled_from(a.option_strings)))
            continue
        if flag in FILE_FLAGS:
            values = st.sampled_from(["missing", "empty", "folder", "device", "json", "npy", "name", "unknown"])
        else:
            values = st.sampled_from([*(a.choices or ()), *NUMBERS]).map(str) if a.choices else st.sampled_from(NUMBERS)
        count = a.nargs if isinstance(a.nargs, int) else 1
        argv += [flag, *(draw(values) for _ in range(count))]
    if command == "simulate" and "--case" not in argv:
        argv += ["--case", draw(st.sampled_from(["1", "2", "3"]))]
    if command == "simulate" and "--controller" not in argv:
        argv += ["--controller", "sfftac"]
    return argv


def run(command: str, argv: list[str]) -> int:
    try:
        if COMMANDS[command] == "sfftac_jax":
            return main([command, *argv])
        return importlib.import_module(COMMANDS[command]).main(argv)
    except WouldRun:
        return 0
    except SystemExit as e:
        return e.code


@pytest.fixture
def stopped_at_the_output_folder(monkeypatch):
    def would_run(*args, **kwargs):
        raise WouldRun

    for module in ("sfftac_jax.commands.simulate", "sfftac_jax.commands.montecarlo", "sfftac_jax.commands.reproduce",
                   "sfftac_jax.commands.envelope", "tuning.optimize_gains"):
        monkeypatch.setattr(importlib.import_module(module), "prepare_out_dir", would_run)
    for name in ("throughput", "digital", "accuracy"):
        monkeypatch.setattr(importlib.import_module(f"benchmarks.{name}"), "check_out", would_run)
    yield
    io.release_out_dirs()


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_drawn_command_lines_exit_0_or_2_in_one_line_and_leave_nothing(command, stopped_at_the_output_folder, capsys):
    @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.data())
    def check(data):
        folder = Path(tempfile.mkdtemp(prefix="sfftac-property-"))
        try:
            paths = files(folder)
            argv = [paths.get(v, v) for v in data.draw(command_lines(command))]
            out = folder / "out"
            code = run(command, [*argv, "--out", str(out)])
            err = capsys.readouterr().err
            assert code in (0, 2), (argv, code, err[-2000:])
            assert "Traceback" not in err, (argv, err[-2000:])
            if code == 2:
                assert len([line for line in err.splitlines() if "error:" in line]) == 1, (argv, err)
                assert not out.exists(), argv
            assert sorted(p.name for p in folder.iterdir()) == ["empty", "object.json", "states.npy"], argv
        finally:
            io.release_out_dirs()
            for p in sorted(folder.rglob("*"), reverse=True):
                p.rmdir() if p.is_dir() else p.unlink()
            os.rmdir(folder)

    check()
