"""How every command ends when something goes wrong: one `prog: error: ...` line and exit 1, one
`prog: interrupted...` line and exit 130 on SIGINT/SIGTERM (or Ctrl-C), and never a traceback, so that
a user's mistake reads as a sentence and a script can tell the cases apart. A bug is an
`internal error: ...` line, exit 1; SHARP_DEBUG=1 lets its traceback through.

The commands differ only in the errors a user can cause, what they say on an interrupt, and how signals
are taken: `runtime.interrupt.StopOnSignal` where onnxruntime runs (it ends a call in flight),
`runtime.interrupt.RaiseOnSignal` elsewhere.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import TypeVar

from runtime.core.validate import describe_os_error
from runtime.interrupt import Interrupted

EXIT_ERROR = 1
EXIT_USAGE = 2  # a command line argparse cannot parse
EXIT_INTERRUPTED = 130

Guard = TypeVar("Guard")


class UsageError(Exception):
    """Options that contradict each other or are out of range."""


def error_line(e: BaseException, expected: tuple[type[BaseException], ...]) -> str:
    """The line a command prints for `e` after its name: 'error: ...', or 'internal error: ...' for a bug."""
    if isinstance(e, expected):
        return f"error: {e}"
    if isinstance(e, OSError):
        return f"error: {describe_os_error(e)}"
    return f"internal error: {type(e).__name__}: {e} (set SHARP_DEBUG=1 for a traceback)"


def exit_status(prog: str, body: Callable[[Guard], int], guard: AbstractContextManager[Guard],
                expected: tuple[type[BaseException], ...], interrupted: str = "interrupted",
                after_error: str = "") -> int:
    """`body(guard)` inside `guard` (the signal handling), its problems turned into one stderr line and an
    exit status: `expected` errors and OSErrors 1, an interrupt 130 (`prog: {interrupted}`), a bug 1.

    `after_error` is added to every error line (e.g. '; nothing was written to X')."""
    with guard as handle:
        try:
            return body(handle)
        except (*expected, OSError) as e:
            print(f"{prog}: {error_line(e, expected)}{after_error}", file=sys.stderr)
            return EXIT_ERROR
        except (Interrupted, KeyboardInterrupt):
            print(f"{prog}: {interrupted}", file=sys.stderr)
            return EXIT_INTERRUPTED
        except Exception as e:
            if os.environ.get("SHARP_DEBUG"):
                raise
            print(f"{prog}: {error_line(e, expected)}{after_error}", file=sys.stderr)
            return EXIT_ERROR
