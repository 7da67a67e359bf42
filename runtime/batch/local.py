"""The local engine: worker processes on this machine, each loading the models once for many inputs.

Workers are started with "spawn" (a fresh interpreter: no copy of the driver's state or threads, the
same on Linux, macOS and Windows) and pull jobs from one queue until a stop marker. They ignore SIGINT
(a terminal's Ctrl-C reaches the whole process group); the driver decides and sends SIGTERM, which
interrupts the input in flight: sharp-run's atomic outputs discard it, so no half-written result
appears under a final name. A worker whose driver disappears (kill -9) stops at its next frame. A
worker that dies (a crash, the OOM killer) fails only the input it held; a replacement takes over.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import time

from runtime.batch.engines import EngineRequest

PROGRESS_INTERVAL_S = 0.5  # a worker reports frames at most this often
STOP_GRACE_S = 30.0  # after SIGTERM, how long a worker may take to discard its outputs before SIGKILL


def _raise_interrupted(signum: int, frame) -> None:
    """runtime.interrupt.raise_interrupted, imported only when a signal comes: the handler is installed
    first thing in a worker, before the slow onnxruntime import, so an early SIGTERM is an interrupt too."""
    from runtime.interrupt import raise_interrupted

    raise_interrupted(signum, frame)


def worker_main(wid: int, config: dict, tasks, events, parent_pid: int) -> None:
    """One worker process: load the models, then run jobs until the stop marker (None)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _raise_interrupted)
    from runtime.batch.job import InputRunner
    from runtime.cli import quiet_native_logs
    from runtime.interrupt import Interrupted, StopOnSignal

    def orphaned() -> bool:
        return os.getppid() != parent_pid

    try:
        stop = StopOnSignal().__enter__()  # SIGTERM also ends an onnxruntime call in flight
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        quiet_native_logs()
        runner = InputRunner(config)
        while not orphaned():
            try:
                job = tasks.get(timeout=1.0)
            except queue.Empty:
                continue
            if job is None:
                break
            events.put(("start", wid, job["index"]))
            last = [0.0]

            def on_progress(frames: int, index: int = job["index"], last: list = last) -> None:
                if orphaned():
                    raise Interrupted("the batch driver is gone")
                now = time.monotonic()
                if now - last[0] >= PROGRESS_INTERVAL_S:
                    last[0] = now
                    events.put(("frames", wid, index, frames))

            events.put(("done", wid, runner.run(job, on_progress, stop)))
    except (Interrupted, KeyboardInterrupt):
        pass


class _Pool:
    def __init__(self, request: EngineRequest, size: int) -> None:
        self.ctx = mp.get_context("spawn")
        self.request = request
        self.tasks = self.ctx.Queue()
        self.events = self.ctx.Queue()
        self.workers: dict[int, mp.process.BaseProcess] = {}
        self.holding: dict[int, int | None] = {}
        self.next_id = 0
        for job in request.jobs:
            self.tasks.put(job)
        for _ in range(size):
            self.add_worker()

    def add_worker(self) -> None:
        wid = self.next_id
        self.next_id += 1
        self.tasks.put(None)  # its stop marker (one spare when it replaces a worker that died holding a job)
        p = self.ctx.Process(target=worker_main, name=f"sharp-batch-worker-{wid}", daemon=True,
                             args=(wid, self.request.worker, self.tasks, self.events, os.getpid()))
        p.start()
        self.workers[wid] = p
        self.holding[wid] = None

    def handle(self, event: tuple, pending: dict[int, dict]) -> None:
        kind, wid = event[0], event[1]
        if kind == "start":
            self.holding[wid] = event[2]
        elif kind == "frames":
            self.request.on_frames(event[2], event[3])
        elif kind == "done":
            row = event[2]
            self.holding[wid] = None
            if pending.pop(row["index"], None) is not None:
                self.request.on_row(row)

    def drain(self, pending: dict[int, dict], timeout: float) -> None:
        try:
            self.handle(self.events.get(timeout=timeout), pending)
            while True:
                self.handle(self.events.get_nowait(), pending)
        except queue.Empty:
            pass

    def reap(self, pending: dict[int, dict], restarts_left: int) -> int:
        """Forget workers that exited; fail the input a dead one held and start a replacement."""
        for wid, p in list(self.workers.items()):
            if p.is_alive():
                continue
            self.drain(pending, 0.05)  # its last events may still be in the pipe
            p.join()
            del self.workers[wid]
            index = self.holding.pop(wid, None)
            if p.exitcode != 0 and index is not None and index in pending:
                from runtime.batch.job import base_row

                row = base_row(pending.pop(index))
                row.update(error=f"the worker process died (exit code {p.exitcode}) while running this input",
                           worker=f"pid {p.pid}")
                self.request.on_row(row)
            if p.exitcode != 0 and pending and restarts_left > 0:
                restarts_left -= 1
                self.add_worker()
        return restarts_left

    def stop(self) -> None:
        for p in self.workers.values():
            if p.is_alive():
                p.terminate()  # SIGTERM: the input in flight is discarded
        deadline = time.monotonic() + STOP_GRACE_S
        for p in self.workers.values():
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join()

    def close(self) -> None:
        for q in (self.tasks, self.events):
            q.cancel_join_thread()
            q.close()


def run(request: EngineRequest) -> dict:
    from runtime.core.cpu import available_cpus

    cpus = available_cpus()
    size = max(1, min(request.workers or cpus // request.threads, len(request.jobs)))
    info = {"engine": "local", "workers": size, "threads_per_worker": request.threads, "cpus": cpus,
            "start_method": "spawn"}
    if not request.jobs:
        return info
    pending = {j["index"]: j for j in request.jobs}
    pool = _Pool(request, size)
    restarts_left = len(request.jobs)
    try:
        while pending:
            pool.drain(pending, 0.25)
            restarts_left = pool.reap(pending, restarts_left)
            if pending and not pool.workers:
                from runtime.batch.job import base_row

                for job in list(pending.values()):
                    row = base_row(pending.pop(job["index"]))
                    row["error"] = "not run: every worker process exited (see the failed inputs before it)"
                    request.on_row(row)
    except BaseException:
        pool.stop()
        pool.drain(pending, 0.05)  # inputs that finished just before the stop still count
        raise
    finally:
        for p in pool.workers.values():
            p.join(STOP_GRACE_S)
        pool.close()
    return info
