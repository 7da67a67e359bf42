"""`sharp-run`: hands, object and action from a video, a frame folder or a camera, with onnxruntime only.

Everything a user can get wrong (input, camera file, models folder, provider, output folder, segments)
is checked before any output is opened, and reported as one line on stderr with a non-zero exit.
Outputs appear under their final names only when the run completes (see `runtime.outputs`).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from runtime.cli_errors import UsageError, error_line, exit_status
from runtime.interrupt import StopOnSignal


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sharp-run",
        description="Run SHARP (3D hands, object, action) on a video, a folder of frames or a camera with "
        "onnxruntime. Writes frames.jsonl, actions.jsonl, summary.json (and annotated.mp4 with --render).",
    )
    p.add_argument("input", help="video file, folder of frames (e.g. an H2O cam4/rgb folder), or a camera index")
    p.add_argument("--intrinsics", required=True, type=Path,
                   help="cam.json of the camera (see sharp-calib), or H2O's cam_intrinsics.txt")
    p.add_argument("--models", type=Path, default=Path("models"), help="folder written by sharp-export (default: models)")
    p.add_argument("--out", type=Path, default=Path("sharp_out"), help="output folder (default: sharp_out)")
    add_run_options(p)
    add_progress_options(p, "the progress bar")
    return p


def add_progress_options(p: argparse.ArgumentParser, what: str) -> None:
    """--progress / --no-progress, unset meaning: when stderr is a terminal (`show_progress`)."""
    progress = p.add_mutually_exclusive_group()
    progress.add_argument("--progress", dest="progress", action="store_true", default=None,
                          help=f"show {what} (default: when stderr is a terminal)")
    progress.add_argument("--no-progress", dest="progress", action="store_false")


def show_progress(args: argparse.Namespace) -> bool:
    """--progress or --no-progress as given, else whether stderr is a terminal."""
    return sys.stderr.isatty() if args.progress is None else args.progress


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options that shape one input's run; sharp-batch takes the same ones and applies them to every input."""
    from runtime.windows import DEFAULT_STRIDE, DEFAULT_WINDOW

    p.add_argument("--provider", default="cpu",
                   help="cpu, cuda, tensorrt (onnxruntime) or openvino (the openvino extra); never falls back; "
                   "default cpu")
    p.add_argument("--precision-hint", choices=("f32", "bf16"), default=None,
                   help="--provider openvino only: compute in f32 (default, parity with the file) or bf16 "
                   "(CPUs with AMX or AVX512-BF16; verified against the drift bounds before the first frame)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="root of compiled-model caches (default: MODELS/.sharp-cache)")
    p.add_argument("--threads", type=int, default=None,
                   help="intra-op threads (default: the CPUs this process may use, from affinity and cgroup); "
                   "more than that only with --oversubscribe")
    p.add_argument("--oversubscribe", action="store_true",
                   help="allow --threads above the CPUs this process may use (at most 8 per CPU)")
    p.add_argument("--render", action="store_true", help="also write annotated.mp4")
    p.add_argument("--segments", type=Path, default=None,
                   help="classify these frame ranges instead of sliding windows: an H2O action list "
                   "(id path [action_label] start_act end_act start_frame end_frame) or a start,end CSV (inclusive)")
    p.add_argument("--window", type=int, default=DEFAULT_WINDOW, help=f"sliding window in frames (default {DEFAULT_WINDOW})")
    p.add_argument("--stride", type=int, default=DEFAULT_STRIDE, help=f"sliding stride in frames (default {DEFAULT_STRIDE})")
    p.add_argument("--every", type=int, default=1,
                   help="light mode: run depth, pose and detector on every K-th frame, hold the rest (default 1)")
    p.add_argument("--action-only", action="store_true",
                   help="light mode: run the per-frame networks only on the frames action windows sample")
    p.add_argument("--fused", action="store_true", help="use the fused frame.onnx (depth + mask + pose in one graph)")
    p.add_argument("--no-depth", action="store_true",
                   help="run without a depth stage: the pose net sees the unmasked frame (the authors' t = 0)")
    p.add_argument("--threshold", type=float, default=None, help="masking threshold (default: the pose file's)")
    p.add_argument("--object-rule", choices=("best", "authors"), default="best",
                   help="which detection is the manipulated object: the highest-scoring one (default), or the "
                   "SHARP authors' rule (the class whose weakest box is strongest)")
    p.add_argument("--fps", type=float, default=None, help="frame rate for timestamps of a frame folder (default 30)")
    p.add_argument("--verify", choices=("auto", "always", "never"), default="auto",
                   help="re-run each model file's canary on this machine before the first frame: auto (default) "
                   "for fp16/int8 files and every non-CPU provider, always, or never")
    p.add_argument("--force-aspect", action="store_true",
                   help="scale intrinsics per axis when the frames' aspect ratio differs from the calibration's")


def input_paths(args: argparse.Namespace) -> list[Path]:
    """Every file this run reads, for the check that no output replaces one of them."""
    from runtime.session import RuntimeModelError, read_manifest

    paths = [args.intrinsics, args.segments]
    if not (args.input.isdigit() and not Path(args.input).exists()):
        paths.append(Path(args.input))
    paths.append(args.models / "manifest.json")
    try:
        paths += [args.models / name for name in read_manifest(args.models).entries]
    except RuntimeModelError:
        pass  # reported when the models are loaded
    return [p for p in paths if p is not None]


def engine_options(args: argparse.Namespace):
    from runtime.engines import EngineOptions

    return EngineOptions(precision_hint=args.precision_hint, cache_dir=args.cache_dir)


def check_options(args: argparse.Namespace) -> None:
    """The checks that need no file: cheap, so a typo costs nothing (sharp-batch runs them once for all)."""
    from runtime.core.validate import positive_finite, thread_count
    from runtime.engines import check_choice

    check_choice(args.provider, engine_options(args))
    args.threads = thread_count(args.threads, args.oversubscribe)
    args.fps = positive_finite(args.fps, "--fps")
    if args.fused and args.no_depth:
        raise UsageError("--fused and --no-depth exclude each other (the fused graph always masks)")
    if args.every < 1:
        raise UsageError(f"--every must be at least 1, got {args.every}")
    if args.threshold is not None and not 0.0 <= args.threshold <= 1.0:
        raise UsageError(f"--threshold must be in [0, 1], got {args.threshold}")


def load_run_models(args: argparse.Namespace):
    """The checked (and, per --verify, verified) sessions these options need; sharp-batch workers reuse them."""
    from runtime.stage_models import cache_note, load_models

    models = load_models(args.models, args.provider, args.threads, fused=args.fused, no_depth=args.no_depth,
                         threshold=args.threshold, object_rule=args.object_rule, verify=args.verify,
                         engine_options=engine_options(args))
    if models.cpu_check.get("warning"):
        print(f"sharp-run: warning: {models.cpu_check['warning']}", file=sys.stderr)
    note = cache_note(models.sessions)
    if note:
        print(f"sharp-run: {note}", file=sys.stderr)
    return models


def process(args: argparse.Namespace, models=None, on_progress=None,
            stop: StopOnSignal | None = None) -> tuple[dict, list[Path]]:
    """One input start to end: checks, models (unless given, already loaded), frames, committed outputs.

    Returns the summary and the files written; raises the errors `expected_errors()` lists for bad input.
    `on_progress(frames_done)` is called after each frame (sharp-batch's progress over many inputs).
    """
    import contextlib

    from runtime.camera import Camera
    from runtime.core.intrinsics import Intrinsics
    from runtime.core.validate import check_output_folder
    from runtime.outputs import FINAL_NAMES, OutputSet, prepare_output_dir
    from runtime.pipeline import Pipeline, RunConfig
    from runtime.sources import open_source
    from runtime.windows import SlidingWindows, parse_segments

    check_options(args)
    check_output_folder(args.out, FINAL_NAMES, input_paths(args))
    intrinsics = Intrinsics.from_file(args.intrinsics)
    segments = parse_segments(args.segments, args.input) if args.segments is not None else None
    if segments is None:
        SlidingWindows(args.window, args.stride)  # validates
    if models is None:
        models = load_run_models(args)
    source = open_source(args.input, args.fps)
    camera = Camera(intrinsics, force_aspect=args.force_aspect)
    try:
        if source.frame_size is not None:
            camera.at(*source.frame_size)  # an aspect mismatch is refused before anything is written
        outputs = OutputSet(prepare_output_dir(args.out))
    except BaseException:
        source.close()
        raise
    config = RunConfig(models_dir=args.models, provider=args.provider, threads=args.threads, render=args.render,
                       window=args.window, stride=args.stride, segments=segments, object_rule=args.object_rule,
                       every=args.every, action_only=args.action_only, engine_options=engine_options(args),
                       progress=show_progress(args),
                       on_progress=on_progress)
    critical = (lambda: stop.critical(raise_after=False)) if stop is not None else contextlib.nullcontext
    try:
        summary = Pipeline(models, camera, config).run(source, outputs)
        with critical():  # renaming is never left half way; the run is complete
            written = outputs.commit()
    except BaseException:
        with critical():
            outputs.discard()
        raise
    return summary, written


def run(args: argparse.Namespace, stop: StopOnSignal) -> int:
    from runtime.outputs import FINAL_NAMES

    summary, written = process(args, stop=stop)
    out_dir = written[0].parent if written else Path(args.out)
    untrained = " (UNTRAINED models: outputs are meaningless)" if summary["untrained"] else ""
    e = summary["engine"]
    precisions = "/".join(sorted(set(e["inference_precision"].values())))
    print(f"sharp-run: {summary['frames']} frames, {summary['actions']} actions, "
          f"{summary['frames_per_second']:.2f} fps with {e['name']} {e['version']} on {e['device']} ({precisions}); "
          f"wrote {', '.join(p.name for p in written)} to {out_dir}{untrained}")
    earlier = sorted(n for n in FINAL_NAMES if n not in summary["outputs"] and (out_dir / n).exists())
    if earlier:
        print(f"sharp-run: note: {', '.join(earlier)} in {out_dir} is from an earlier run (left as it was)",
              file=sys.stderr)
    return 0


def quiet_native_logs() -> None:
    """FFmpeg and OpenCV print their own lines (e.g. "moov atom not found") for bad files; our message says it."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")
    import cv2

    try:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except AttributeError:
        pass


def expected_errors() -> tuple[type[Exception], ...]:
    """The errors a user can cause: one line naming the problem, never a traceback."""
    from runtime.core.intrinsics import IntrinsicsError
    from runtime.core.validate import ValidationError
    from runtime.outputs import OutputError
    from runtime.session import RuntimeModelError
    from runtime.sources import SourceError
    from runtime.windows import SegmentsError

    return (UsageError, IntrinsicsError, OutputError, RuntimeModelError, SourceError, SegmentsError,
            ValidationError)


def describe_error(e: BaseException) -> str:
    """The line sharp-run prints for `e` after its name: 'error: ...', or 'internal error: ...' for a bug."""
    return error_line(e, expected_errors())


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    quiet_native_logs()
    return exit_status("sharp-run", lambda stop: run(args, stop), StopOnSignal(), expected_errors(),
                       interrupted="interrupted; no output written under the final names")


if __name__ == "__main__":
    sys.exit(main())
