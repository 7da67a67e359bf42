"""`sharp-calib`: make a validated cam.json from H2O's intrinsics file or from chessboard images/video.

Every user mistake ends as one line `sharp-calib: error: ...` on stderr and a non-zero exit
(2 for a wrong command line, 1 for unusable input, 130 when interrupted; `runtime.cli_errors`), and
nothing is written under the output name.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from calib.chessboard import DIST_MODELS, CalibrationError, calibrate, parse_pattern
from runtime.cli_errors import EXIT_USAGE
from runtime.core.intrinsics import Intrinsics, IntrinsicsError

PROG = "sharp-calib"
HIGH_RMS_PX = 1.0  # above this the calibration is suspicious; say so


class _UsageError(Exception):
    """argparse's complaint, raised instead of printed so main can keep it to one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(message)


def _frame_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"frame size must be positive, got {text!r}")
    return w, h


def _pattern(text: str) -> tuple[int, int]:
    try:
        return parse_pattern(text)
    except CalibrationError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return v


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Write a validated camera-intrinsics file (cam.json) for the SHARP runtime.")
    sub = p.add_subparsers(dest="command", required=True, metavar="{h2o,chessboard,check}")

    h = sub.add_parser("h2o", help="import H2O's cam_intrinsics.txt (fx fy cx cy width height)")
    h.add_argument("txt", type=Path, help="H2O cam_intrinsics.txt")
    h.add_argument("-o", "--out", type=Path, default=Path("cam.json"), help="output cam.json (default: cam.json)")

    c = sub.add_parser("chessboard", help="calibrate from chessboard images, a folder of them, or a video")
    c.add_argument("input", type=Path, help="image file, folder of images, or video file")
    c.add_argument("--pattern", type=_pattern, required=True,
                   help="inner corners per row x per column, e.g. 9x6 for a board of 10x7 squares")
    c.add_argument("--square-mm", type=_positive_float, default=25.0,
                   help="square side in millimetres (default 25; it scales the board poses, not the intrinsics)")
    c.add_argument("--every", type=_positive_int, default=1, help="use every N-th video frame (default 1)")
    c.add_argument("--max-views", type=_positive_int, default=60,
                   help="calibrate on at most this many views, evenly spread (default 60)")
    c.add_argument("--dist", choices=list(DIST_MODELS), default="5",
                   help="distortion model: none, 4 (k1 k2 p1 p2) or 5 (+k3, OpenCV default)")
    c.add_argument("-o", "--out", type=Path, default=Path("cam.json"), help="output cam.json (default: cam.json)")

    k = sub.add_parser("check", help="validate a cam.json and show it, optionally scaled to a frame size")
    k.add_argument("cam", type=Path, help="cam.json to check")
    k.add_argument("--frame-size", type=_frame_size, help="video frame size WIDTHxHEIGHT to scale to")
    k.add_argument("--force", action="store_true", help="allow an aspect-ratio change (per-axis scaling)")
    return p


def _describe(k: Intrinsics) -> str:
    dist = "none" if k.dist is None else " ".join(f"{d:.5g}" for d in k.dist)
    return f"fx={k.fx:.4f} fy={k.fy:.4f} cx={k.cx:.4f} cy={k.cy:.4f} at {k.width}x{k.height}, distortion {dist}"


def _run(args: argparse.Namespace) -> int:
    from runtime.core.validate import check_output_file

    if args.command in ("h2o", "chessboard"):  # before any reading: a bad -o costs nothing
        check_output_file(args.out, [args.txt if args.command == "h2o" else args.input], option="-o")
    if args.command == "h2o":
        cam = Intrinsics.from_h2o_txt(args.txt)
        cam.to_json(args.out)
        print(f"wrote {args.out}: {_describe(cam)}")
        return 0
    if args.command == "chessboard":
        result = calibrate(args.input, args.pattern, args.square_mm, every=args.every,
                           max_views=args.max_views, dist_model=args.dist)
        result.intrinsics.to_json(args.out)
        print(f"wrote {args.out}: {result.summary()}")
        if result.rms_px > HIGH_RMS_PX:
            print(f"{PROG}: warning: RMS reprojection error {result.rms_px:.2f} px is high; check the board "
                  "size, focus and motion blur", file=sys.stderr)
        return 0
    cam = Intrinsics.from_json(args.cam)
    print(f"{args.cam}: {_describe(cam)}")
    if args.frame_size is not None:
        try:
            scaled = cam.scaled_to(*args.frame_size, force=args.force)
        except IntrinsicsError as err:
            raise IntrinsicsError(f"{err.problem} (--force)", args.cam) from None
        print(f"scaled to {args.frame_size[0]}x{args.frame_size[1]}: {_describe(scaled)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = parser().parse_args(argv)
    except _UsageError as err:
        print(f"{PROG}: error: {err} (see {PROG} --help)", file=sys.stderr)
        return EXIT_USAGE
    except SystemExit as done:  # --help
        return int(done.code or 0)
    from runtime.cli_errors import exit_status
    from runtime.core.validate import ValidationError
    from runtime.interrupt import RaiseOnSignal

    expected = (IntrinsicsError, CalibrationError, ValidationError)
    return exit_status(PROG, lambda _: _run(args), RaiseOnSignal(), expected)


if __name__ == "__main__":
    sys.exit(main())
