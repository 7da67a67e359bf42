"""One input in a worker: exactly what `sharp-run` does for it, with the models loaded once per worker.

A job is a plain JSON-able dict (it travels to worker processes and to Ray actors): its index in the
batch, output folder name, input path, camera and segments files, output folder and fingerprint. The
run options are sharp-run's own (`runtime.cli.add_run_options`), so every option sharp-run has applies
to every input, and `runtime.cli.process` runs it: the folder ends up holding what sharp-run would
write, plus the completion record. A bad input becomes a "failed" row carrying the line sharp-run
prints for it; only an interruption escapes.
"""

from __future__ import annotations

import argparse
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path

from runtime.batch.completion import clear_record, write_record

NO_CAMERA = ("no camera file: give --intrinsics, a cam.json per line of a list file, or put cam.json or "
             "cam_intrinsics.txt next to the input (in its folder, or a frame folder's parent)")
# Options the batch sets per input (never taken from the shared run options).
PER_INPUT = ("input", "intrinsics", "models", "out", "segments", "progress")


def run_option_names() -> list[str]:
    """Every option sharp-run's `add_run_options` defines (so options added there reach the batch too)."""
    from runtime.cli import add_run_options

    p = argparse.ArgumentParser(add_help=False)
    add_run_options(p)
    return sorted(vars(p.parse_args([])))


def plain(value):
    """JSON-able: paths as strings."""
    return str(value) if isinstance(value, os.PathLike) else value


def worker_config(models: Path, options: dict) -> dict:
    """What a worker needs to load its models: the folder and sharp-run's options (threads per job included)."""
    return {"models": str(models), "options": {k: plain(v) for k, v in options.items()}}


def namespace(config: dict, job: dict | None = None) -> argparse.Namespace:
    """sharp-run's parsed arguments for one input (or, without a job, for loading the models)."""
    ns = argparse.Namespace(**{k: v for k, v in config["options"].items() if k not in PER_INPUT})
    ns.models = Path(config["models"])
    ns.progress = False
    ns.segments = None
    if config["options"].get("segments"):
        ns.segments = Path(config["options"]["segments"])
    if job is not None:
        ns.input = job["input"]
        ns.intrinsics = Path(job["intrinsics"]) if job.get("intrinsics") else None
        ns.out = Path(job["out_dir"])
        if job.get("segments"):
            ns.segments = Path(job["segments"])
    return ns


def error_text(e: BaseException) -> str:
    """The line sharp-run prints for this error, without `sharp-run: error: ` ('internal error: ...' kept)."""
    from runtime.cli import describe_error

    return describe_error(e).removeprefix("error: ")


def base_row(job: dict) -> dict:
    return {"index": job["index"], "name": job["name"], "input": job["input"], "output": job["out_dir"],
            "intrinsics": job.get("intrinsics"), "status": "failed", "frames": None, "actions": None,
            "fps": None, "wall_s": None, "error": None, "worker": f"{socket.gethostname()}:{os.getpid()}"}


class InputRunner:
    """One worker's models (loaded once) and the loop body: run a job, return its status row."""

    def __init__(self, config: dict) -> None:
        from runtime.cli import load_run_models
        from runtime.interrupt import Interrupted

        self.config = config
        self.models = None
        self.load_error: str | None = None
        try:
            self.models = load_run_models(namespace(config))
        except (Interrupted, KeyboardInterrupt):
            raise
        except Exception as e:  # noqa: BLE001 (recorded against every input this worker takes)
            self.load_error = f"models could not be loaded in this worker: {error_text(e)}"

    def run(self, job: dict, on_progress: Callable[[int], None] | None = None, stop=None) -> dict:
        from runtime.cli import process
        from runtime.interrupt import Interrupted

        row = base_row(job)
        if self.load_error is not None:
            row["error"] = self.load_error
            return row
        if not job.get("intrinsics"):
            row["error"] = NO_CAMERA
            return row
        folder = Path(job["out_dir"])
        started = time.perf_counter()
        try:
            if folder.is_dir():
                clear_record(folder)  # a redo: "done" goes first, so a kill from here on leaves it undone
            summary, written = process(namespace(self.config, job), models=self.models, on_progress=on_progress,
                                       stop=stop)
            wall = time.perf_counter() - started
            write_record(folder, job, summary, written, wall)
        except (Interrupted, KeyboardInterrupt):
            raise
        except Exception as e:  # noqa: BLE001 (one input's failure, even a bug, must not stop the others)
            row["error"] = error_text(e)
            row["wall_s"] = time.perf_counter() - started
            return row
        row.update(status="done", frames=summary["frames"], actions=summary["actions"],
                   fps=summary["frames_per_second"], wall_s=wall)
        return row
