"""The one exit path every command shares (runtime.cli_errors): the line printed and the exit status per kind
of problem, the signal guards, and the commands that moved onto it (sharp-check, sharp-calib)."""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import subprocess
import sys
import time

import pytest

from runtime.cli_errors import EXIT_ERROR, EXIT_INTERRUPTED, error_line, exit_status
from runtime.interrupt import Interrupted, RaiseOnSignal
from tests.model_fixtures import ROOT


class UserMistake(Exception):
    pass


def ends(body, capsys, expected=(UserMistake,), **kw) -> tuple[int, str]:
    rc = exit_status("prog", lambda _: body(), contextlib.nullcontext(), expected, **kw)
    return rc, capsys.readouterr().err


def raising(e: BaseException):
    def body() -> int:
        raise e
    return body


def test_each_kind_of_problem_gives_its_line_and_status(capsys, monkeypatch):
    monkeypatch.delenv("SHARP_DEBUG", raising=False)
    assert ends(lambda: 0, capsys) == (0, "")
    assert ends(lambda: 7, capsys) == (7, "")  # the body's own status stands
    assert ends(raising(UserMistake("bad --x 3")), capsys) == (EXIT_ERROR, "prog: error: bad --x 3\n")
    rc, err = ends(raising(FileNotFoundError(errno.ENOENT, "No such file or directory", "/no/such")), capsys)
    assert (rc, err) == (EXIT_ERROR, "prog: error: no such file or directory (/no/such)\n")
    assert ends(raising(Interrupted("SIGTERM")), capsys) == (EXIT_INTERRUPTED, "prog: interrupted\n")
    assert ends(raising(KeyboardInterrupt()), capsys, interrupted="stopped; kept X") == (
        EXIT_INTERRUPTED, "prog: stopped; kept X\n")
    assert ends(raising(KeyError("k")), capsys) == (
        EXIT_ERROR, "prog: internal error: KeyError: 'k' (set SHARP_DEBUG=1 for a traceback)\n")
    assert ends(raising(UserMistake("m")), capsys, after_error="; nothing was written to out") == (
        EXIT_ERROR, "prog: error: m; nothing was written to out\n")


def test_a_bug_keeps_its_traceback_under_sharp_debug(monkeypatch, capsys):
    monkeypatch.setenv("SHARP_DEBUG", "1")
    with pytest.raises(KeyError):
        ends(raising(KeyError("k")), capsys)
    assert ends(raising(UserMistake("still one line")), capsys) == (EXIT_ERROR, "prog: error: still one line\n")


def test_error_line_names_expected_errors_plainly_and_bugs_as_internal():
    assert error_line(ValueError("v"), (ValueError,)) == "error: v"
    assert error_line(ValueError("v"), ()).startswith("internal error: ValueError: v")
    assert error_line(IsADirectoryError(errno.EISDIR, "Is a directory", "d"), ()) == "error: is a directory (d)"


def test_raise_on_signal_turns_sigterm_into_interrupted_and_restores_the_handlers():
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(Interrupted, match="SIGTERM"):
        with RaiseOnSignal():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises as soon as the main thread runs again
    assert {s: signal.getsignal(s) for s in before} == before


# Each command's body replaced by one that is interrupted half way (these two used to end in a traceback).
SLOW_BODY = """
import os, signal, sys, time
import {module} as cli
def interrupted(*args, **kwargs):
    os.kill(os.getpid(), signal.{sig})
    time.sleep(5)
    raise AssertionError("the signal did not stop the command")
cli.{body} = interrupted
sys.exit(cli.main({argv!r}))
"""


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("prog,module,body,argv", [
    ("sharp-check", "runtime.check_cli", "check_folder", ["models"]),
    ("sharp-calib", "calib.cli", "_run", ["check", "cam.json"]),
])
def test_sharp_check_and_sharp_calib_end_an_interrupt_on_one_line(prog, module, body, argv, sig, tmp_path):
    code = SLOW_BODY.format(module=module, body=body, argv=argv, sig=sig)
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert (proc.returncode, proc.stderr) == (EXIT_INTERRUPTED, f"{prog}: interrupted\n")
    assert list(tmp_path.iterdir()) == []
