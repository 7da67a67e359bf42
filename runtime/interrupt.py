"""SIGINT / SIGTERM that stop a run within a second, even in the middle of a long inference.

Python runs signal handlers in the main thread between bytecodes, so a handler cannot run while the
main thread sits inside onnxruntime's `run()`; a slow graph (or an oversubscribed CPU) would hold the
signal for as long as the inference takes. While `StopOnSignal` is active, each `run()` goes to one
worker thread instead and the main thread waits for it in short, interruptible steps; the handler
sets `terminate` on the in-flight call's `RunOptions` (onnxruntime checks it between nodes and gives
up at once) and raises `Interrupted` in the main thread. Without it (library use), `run()` is a plain
call. `critical()` holds a signal back until a short step (renaming outputs, removing temporaries) is
done, so such a step is never left half way.
"""

from __future__ import annotations

import concurrent.futures as cf
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import onnxruntime as ort

POLL_S = 0.2  # how often the waiting main thread returns to the interpreter (a signal is seen by then)
DRAIN_S = 5.0  # how long an interrupted call may take to notice its terminate flag


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived: the run stops, its outputs are discarded, the exit is non-zero."""


def raise_interrupted(signum: int, _frame) -> None:
    """A signal handler for code that runs no onnxruntime call: the signal becomes Interrupted at once."""
    raise Interrupted(signal.Signals(signum).name)


class RaiseOnSignal:
    """Context manager: SIGINT/SIGTERM raise Interrupted (`raise_interrupted`); the handlers before it come
    back on exit. Outside the main thread it changes nothing (an embedding application keeps its own)."""

    signals = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self._old: dict = {}

    def __enter__(self) -> "RaiseOnSignal":
        old = {s: signal.getsignal(s) for s in self.signals}
        try:
            for s in old:
                signal.signal(s, raise_interrupted)
        except ValueError:  # not the main thread: keep the embedding application's handlers
            old = {}
        self._old = old
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._old.items():
            signal.signal(s, handler)
        self._old = {}


class StopOnSignal:
    """Context manager: SIGINT/SIGTERM raise Interrupted and end in-flight onnxruntime calls."""

    signals = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.received: str | None = None
        self._old: dict = {}
        self._pool: cf.ThreadPoolExecutor | None = None
        self._inflight: set[ort.RunOptions] = set()
        self._held = 0
        self._lock = threading.Lock()

    # --- install / restore ---------------------------------------------------------------------------
    def __enter__(self) -> "StopOnSignal":
        global _active
        try:
            self._old = {s: signal.getsignal(s) for s in self.signals}
            for s in self.signals:
                signal.signal(s, self._handler)
        except ValueError:  # not the main thread (an embedding application): keep its handlers
            self._old = {}
            return self
        self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="sharp-ort")
        _active = self
        return self

    def __exit__(self, *exc) -> None:
        global _active
        if _active is self:
            _active = None
        for s, handler in self._old.items():
            signal.signal(s, handler)
        self._old = {}
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    # --- the handler -----------------------------------------------------------------------------------
    def _handler(self, signum, _frame) -> None:
        self.received = signal.Signals(signum).name
        with self._lock:
            for options in self._inflight:
                options.terminate = True
        if self._held == 0:
            raise Interrupted(self.received)

    @contextmanager
    def critical(self, raise_after: bool = True) -> Iterator[None]:
        """A signal during the block is held until it ends, then raised (or, with raise_after=False, only
        recorded in `received`: the step that just completed, such as the final renames, stands)."""
        self._held += 1
        try:
            yield
        finally:
            self._held -= 1
        if raise_after:
            self.check()

    def check(self) -> None:
        if self.received is not None and self._held == 0:
            raise Interrupted(self.received)

    # --- inference -------------------------------------------------------------------------------------------
    def run(self, session: ort.InferenceSession, names: list[str] | None, feeds: dict) -> list:
        self.check()
        options = ort.RunOptions()
        with self._lock:
            self._inflight.add(options)
        future = self._pool.submit(session.run, names, feeds, options)
        try:
            while True:
                try:
                    return future.result(timeout=POLL_S)
                except cf.TimeoutError:
                    continue
        finally:
            if not future.done():  # interrupted while waiting: let the call see its flag and end
                options.terminate = True
                try:
                    future.exception(timeout=DRAIN_S)
                except (cf.TimeoutError, Interrupted):
                    pass
            with self._lock:
                self._inflight.discard(options)
            if self.received is not None and future.done() and future.exception() is not None:
                raise Interrupted(self.received)  # the call ended because of the signal


_active: StopOnSignal | None = None


def run_session(session: ort.InferenceSession, names: list[str] | None, feeds: dict) -> list:
    """`session.run(names, feeds)`, interruptible by SIGINT/SIGTERM when a StopOnSignal is active."""
    stop = _active
    if stop is None or stop._pool is None:
        return session.run(names, feeds)
    return stop.run(session, names, feeds)
