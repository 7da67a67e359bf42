"""`sharp-batch`: sharp-run over many videos or frame folders, resumable, on this machine or a Ray cluster.

Each input gets its own folder under --out holding exactly what sharp-run writes for it (plus the
completion record `batch-done.json`); --out also gets the report (batch.json, batch.csv) and, in H2O
mode for an action split, the challenge file. Everything a user can get wrong in the options, the
models or the output folder is one `sharp-batch: error: ...` line before any input runs; a bad input
only fails itself. Exit status: 0 when every input is done or was already complete, 1 when any failed
(or the batch could not start), 130 when interrupted (finished inputs stay done; a rerun does the rest).
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
import time
from pathlib import Path

from runtime.cli_errors import EXIT_INTERRUPTED, UsageError
from runtime.interrupt import Interrupted

EXIT_FAILED = 1
DEFAULT_THREADS_PER_JOB = 1  # see README "sharp-batch": jobs of one thread give the most frames per second


def parser() -> argparse.ArgumentParser:
    from runtime.batch.engines import ENGINES
    from runtime.cli import add_progress_options, add_run_options

    p = argparse.ArgumentParser(
        prog="sharp-batch",
        description="Run sharp-run over many inputs: video files, frame folders, folders to search, glob "
        "patterns, or list files (.txt/.list/.lst: one input a line, optionally 'path,cam.json'). Each input "
        "gets its own folder under --out; batch.json and batch.csv report every input. Finished inputs are "
        "skipped on a rerun unless --redo.",
    )
    p.add_argument("inputs", nargs="*", help="videos, frame folders, folders to search, globs, list files")
    p.add_argument("--models", type=Path, default=Path("models"), help="folder written by sharp-export (default: models)")
    p.add_argument("--out", type=Path, required=True, help="output folder: one folder per input, and the report")
    p.add_argument("--intrinsics", type=Path, default=None,
                   help="cam.json (or H2O cam_intrinsics.txt) for every input without its own in a list file "
                   "(default: a cam.json or cam_intrinsics.txt next to each input)")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes (or Ray actors), each loading the models once (default: the CPUs this "
                   "process may use, or the cluster's, divided by --threads); jobs x threads must fit the CPUs")
    p.add_argument("--redo", action="store_true", help="run inputs again even when their folder holds a complete result")
    p.add_argument("--engine", choices=sorted(ENGINES), default="local",
                   help="local: worker processes on this machine (default); ray: Ray Data (sharp-edge[cluster])")
    p.add_argument("--address", default=None,
                   help="Ray: join this cluster (e.g. ray://head:10001 or auto); --models, the inputs and --out must "
                   "then be on storage every node sees, at the same paths (default: a local Ray instance)")
    p.add_argument("--h2o", type=Path, default=None, metavar="ROOT", help="H2O dataset mode: the dataset's root folder")
    p.add_argument("--split", type=Path, default=None,
                   help="H2O mode: a split list (action_val.txt, action_test.txt, pose_test.txt, ...; a bare name is "
                   "looked up in ROOT): one input per sequence")
    shared = p.add_argument_group("sharp-run options, applied to every input (--threads is per job, default "
                                  f"{DEFAULT_THREADS_PER_JOB})")
    add_run_options(shared)
    add_progress_options(p, "the progress line over inputs and frames")
    return p


def plan(jobs: int | None, threads: int | None, cpus: int, cluster: bool, oversubscribe: bool) -> tuple[int | None, int]:
    """(workers, threads per worker): jobs x threads never above the CPUs (a cluster sizes itself later)."""
    if jobs is not None and jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {jobs}")
    if threads is not None and threads < 1:
        raise UsageError(f"--threads must be at least 1, got {threads}")
    if threads is None:
        threads = max(1, cpus // jobs) if jobs and not cluster else DEFAULT_THREADS_PER_JOB
    if cluster:
        return jobs, threads
    if jobs is None:
        jobs = max(1, cpus // threads)
    if jobs * threads > cpus and not oversubscribe:
        raise UsageError(f"--jobs {jobs} x --threads {threads} = {jobs * threads} threads, more than the {cpus} "
                         "CPUs this process may use; lower --jobs or --threads")
    return jobs, threads


def prepare_out(out: Path) -> Path:
    """--out as an absolute, existing, writable folder (checked on the driver, before any input runs)."""
    import tempfile

    from runtime.outputs import OutputError

    out = Path(os.path.abspath(out))
    if os.path.lexists(out) and not out.is_dir():
        raise OutputError(f"output folder {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".sharp-batch-probe."):
            pass
    except OSError as e:
        raise OutputError(f"output folder {out}: cannot create or write it ({e.strerror or e})") from None
    return out


def _validate(args: argparse.Namespace) -> None:
    if args.h2o is not None and args.inputs:
        raise UsageError("give inputs or --h2o ROOT --split FILE, not both")
    if (args.h2o is None) != (args.split is None):
        raise UsageError("--h2o ROOT and --split FILE go together")
    if args.h2o is not None and args.segments is not None:
        raise UsageError("--segments and --h2o exclude each other (an action split gives each sequence its segments)")
    if args.h2o is None and not args.inputs:
        raise UsageError("no inputs: give videos, frame folders, folders, globs or list files (or --h2o ROOT --split)")
    if args.address is not None and args.engine != "ray":
        raise UsageError("--address is for --engine ray")
    if args.h2o is not None and not args.h2o.is_dir():
        raise UsageError(f"--h2o {args.h2o}: not a folder")


def _inputs(args: argparse.Namespace, out_dir: Path):
    """(inputs with names and cameras, the H2O split or None)."""
    from runtime.batch import h2o_mode, report
    from runtime.batch import inputs as found
    from runtime.h2o import SUBMISSION_NAME

    split = None
    if args.h2o is not None:
        split = h2o_mode.load(args.h2o, args.split)
        items = h2o_mode.inputs(args.h2o, split, args.intrinsics)
    else:
        items = found.discover(args.inputs, exclude=out_dir)
        found.resolve_cameras(items, args.intrinsics)
    if not items:
        raise UsageError("no inputs found")
    found.assign_names(items, reserved=(report.REPORT_JSON, report.REPORT_CSV, SUBMISSION_NAME))
    return items, split


def _jobs(items: list, out_dir: Path, options: dict, model_shas: dict, redo: bool) -> tuple[list[dict], list[dict]]:
    """(rows of inputs already complete, jobs to run)."""
    from runtime.batch import completion
    from runtime.batch.job import base_row

    rows, pending = [], []
    for index, item in enumerate(items):
        segments = item.segments or options.get("segments")
        intrinsics = str(item.intrinsics) if item.intrinsics else None
        job = {"index": index, "name": item.name, "input": str(item.path), "intrinsics": intrinsics,
               "segments": str(segments) if segments else None, "out_dir": str(out_dir / item.name),
               "fingerprint": completion.fingerprint(str(item.path), options, model_shas, intrinsics, segments)}
        record = None if redo else completion.complete_record(job["out_dir"], job["fingerprint"])
        if record is None:
            pending.append(job)
            continue
        row = base_row(job)
        row.update(status="skipped", frames=record.get("frames"), actions=record.get("actions"),
                   fps=record.get("frames_per_second"), wall_s=record.get("wall_s"), worker=None)
        rows.append(row)
    return rows, pending


def _progress(args: argparse.Namespace, pending: list[dict]):
    from runtime.batch.inputs import frame_estimate
    from runtime.batch.report import BatchProgress
    from runtime.cli import show_progress

    show = show_progress(args) and bool(pending)
    known = [e for e in (frame_estimate(Path(j["input"])) for j in pending) if e is not None] if show else []
    return BatchProgress(len(pending), sum(known) if known else None, enabled=show)


def _summarise(doc: dict, json_path: Path, threads: int) -> None:
    from runtime.batch.report import STATUSES

    t = doc["totals"]
    for failure in doc["failed"]:
        print(f"sharp-batch: failed: {failure['name']}: {failure['error']}", file=sys.stderr)
    counts = ", ".join(f"{t[s]} {s}" for s in STATUSES if t[s])
    fps = f" at {t['frames_per_second']:.2f} fps" if t["frames_per_second"] else ""
    print(f"sharp-batch: {t['inputs']} inputs: {counts}; {t['frames']} frames run{fps} "
          f"({doc['engine']}, {doc['workers']} x {threads} threads); report: {json_path}")


def run(args: argparse.Namespace) -> int:
    from runtime.batch import h2o_mode, report
    from runtime.batch.engines import EngineRequest, engine
    from runtime.batch.job import base_row, namespace, plain, run_option_names, worker_config
    from runtime.cli import check_options, load_run_models
    from runtime.core.cpu import available_cpus
    from runtime.windows import SlidingWindows

    _validate(args)
    cluster = args.engine == "ray" and args.address is not None
    cpus = available_cpus()
    workers, threads = plan(args.jobs, args.threads, cpus, cluster, getattr(args, "oversubscribe", False))
    options = {name: plain(getattr(args, name)) for name in run_option_names()}
    options["threads"] = threads
    config = worker_config(args.models, options)
    check_options(namespace(config))
    if args.segments is None and args.h2o is None:
        SlidingWindows(args.window, args.stride)  # validates
    if args.engine == "ray":
        from runtime.batch.ray_engine import missing_reason

        if (reason := missing_reason()) is not None:
            raise UsageError(reason)
    out_dir = prepare_out(args.out)
    items, split = _inputs(args, out_dir)

    # The models once on the driver: a bad folder is one error line, and their sha256s go into the
    # fingerprints. On a cluster the workers' provider may not exist here: the driver checks with CPU.
    driver_options = {**options, "threads": 1, "provider": "cpu" if args.engine == "ray" else options["provider"]}
    checked = load_run_models(namespace(worker_config(args.models, driver_options)))
    model_shas = {stage: sess.sha256 for stage, sess in checked.sessions.items()}
    del checked

    rows, pending = _jobs(items, out_dir, options, model_shas, args.redo)
    bar = _progress(args, pending)

    def on_row(row: dict) -> None:
        rows.append(row)
        bar.finished_input(row)

    request = EngineRequest(jobs=pending, worker=config, threads=threads, workers=workers, on_row=on_row,
                            on_frames=bar.frames, address=args.address)
    started_at = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    started = time.perf_counter()
    interrupted = False
    info = {"engine": args.engine, "workers": workers, "threads_per_worker": threads, "cpus": cpus}
    try:
        info = engine(args.engine).run(request)
    except (Interrupted, KeyboardInterrupt):
        interrupted = True
    finally:
        bar.close()
    wall = time.perf_counter() - started
    finished = {r["index"] for r in rows}
    rows += [{**base_row(j), "status": "interrupted", "worker": None} for j in pending if j["index"] not in finished]

    extra = {"h2o": h2o_mode.results(args.h2o, split, rows, out_dir)} if split is not None else {}
    meta = {**info, "started_at": started_at, "out_dir": str(out_dir), "models_dir": os.path.abspath(args.models),
            "models": model_shas, "options": options, "redo": args.redo, "interrupted": interrupted}
    doc = report.build(rows, meta, wall, extra)
    json_path, _ = report.write(out_dir, doc)
    _summarise(doc, json_path, threads)
    if interrupted:
        print("sharp-batch: interrupted; finished inputs are kept, a rerun runs the rest", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_FAILED if doc["totals"]["failed"] else 0


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from runtime.batch.inputs import InputError
    from runtime.cli import expected_errors, quiet_native_logs
    from runtime.cli_errors import exit_status
    from runtime.h2o import H2OSplitError
    from runtime.interrupt import RaiseOnSignal

    quiet_native_logs()
    return exit_status("sharp-batch", lambda _: run(args), RaiseOnSignal(),
                       (*expected_errors(), InputError, H2OSplitError), interrupted="interrupted before any input ran")


if __name__ == "__main__":
    sys.exit(main())
