"""`sharp-export`: write the stage graphs, their manifest, and prove each against the torch reference."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from runtime.core.facts import DEFAULT_DEPTH_BACKEND
from runtime.stages import ALL_STAGES, DEPTH_BACKENDS, STAGES, WEIGHTS_FLAGS, resolve


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sharp-export",
        description="Export SHARP stages to ONNX with metadata, a manifest and a parity check. "
        "Without weights a stage is exported UNTRAINED (deterministic initialisation) and marked so.",
    )
    p.add_argument("--stages", default=None, help=f"comma-separated subset of {','.join(STAGES)}")
    p.add_argument("--all", action="store_true", help="export every stage")
    p.add_argument("--out", type=Path, default=Path("models"), help="output folder (default: models)")
    p.add_argument("--pose-weights", type=Path, help="authors' EffHandEgoNet3D checkpoint_best.pth")
    p.add_argument("--backbone-weights", type=Path,
                   help="torchvision EfficientNetV2-S ImageNet file to initialise the pose trunk (no pose weights)")
    p.add_argument("--action-weights", type=Path, help="authors' Hand3DActionTransformer checkpoint_best.pth")
    p.add_argument("--depth-weights", type=Path,
                   help="DPT-Hybrid: HF folder, weights file, or MiDaS .pt; Depth Anything V2: HF folder or file")
    p.add_argument("--depth-backend", choices=list(DEPTH_BACKENDS), default=DEFAULT_DEPTH_BACKEND,
                   help=f"depth network (default {DEFAULT_DEPTH_BACKEND}, the paper's)")
    p.add_argument("--depth-size", type=int,
                   help="square depth input size: a multiple of 14 for depth-anything-v2-small (default 518); "
                   "DPT-Hybrid is 384 only")
    p.add_argument("--detector-weights", type=Path, help="YOLOv7 / YOLOv7-tiny official .pt or state dict")
    p.add_argument("--detector-variant", choices=["yolov7", "yolov7-tiny"], default="yolov7-tiny",
                   help="architecture for an untrained detector or a plain state dict (default yolov7-tiny)")
    p.add_argument("--detector-nms", action="store_true", help="also put NMS in the detector graph")
    p.add_argument("--frame", action="store_true", help="also write the fused per-frame graph frame.onnx")
    p.add_argument("--no-simplify", action="store_true", help="skip onnxsim")
    p.add_argument("--weights", choices=["auto"],
                   help="auto: take each stage's weights flag left empty from the sharp-weights cache "
                   "($SHARP_HOME); stages with nothing cached are exported UNTRAINED")
    p.add_argument("--download", action="store_true",
                   help="with --weights auto: first fetch the weights the cache lacks (else it never downloads)")
    from export.calibration_data import DEFAULT_FRAMES, HELD_OUT_EVERY

    v = p.add_argument_group("reduced-precision variants (written under the same names into --out)")
    v.add_argument("--precision", choices=["fp32", "fp16"], default="fp32",
                   help="fp16: for GPUs; I/O, pre/post-processing, normalisations and reductions stay fp32")
    v.add_argument("--quantize", choices=["int8"], help="int8: static QDQ, per-channel, for CPUs (needs --calib-data)")
    v.add_argument("--calib-data", type=Path, help="video file or image folder to calibrate and measure drift on")
    v.add_argument("--calib-frames", type=int, default=DEFAULT_FRAMES,
                   help=f"frames sampled evenly from --calib-data (default {DEFAULT_FRAMES}); every "
                   f"{HELD_OUT_EVERY}th is held out of calibration to measure the drift on")
    v.add_argument("--calib-depth", type=Path,
                   help="fp32 depth.onnx whose maps feed pose calibration when depth is not exported in this run")
    v.add_argument("--intrinsics", type=Path, help="cam.json of the --calib-data camera (default: H2O cam4)")
    from export.int8_format import DEFAULT_FORMAT, FORMATS

    v.add_argument("--int8-format", choices=list(FORMATS), default=None,
                   help=f"int8 encoding (default {DEFAULT_FORMAT.name}: 7-bit weights, exact on every CPU; "
                   "u8u8 is exact too and slower; u8s8 and s8s8 saturate on CPUs without VNNI)")
    v.add_argument("--force-variant", action="store_true",
                   help="write a variant even when its drift from fp32 is beyond the bounds (recorded as forced)")
    return p


def selected_stages(args: argparse.Namespace) -> list[str]:
    from runtime.core.validate import ValidationError, stage_list

    if args.all:
        return list(ALL_STAGES) + (["frame"] if args.frame else [])
    if args.stages is None:
        raise SystemExit("sharp-export: error: name --stages (e.g. --stages pose,action) or --all")
    try:
        names = stage_list(args.stages)
    except ValidationError as e:
        raise SystemExit(f"sharp-export: error: {e} (e.g. --stages pose,action)") from None
    if args.frame and "frame" not in names:
        names.append("frame")
    unknown = [s for s in names if s not in STAGES]
    if unknown:
        raise SystemExit(f"sharp-export: error: unknown stage(s) {', '.join(unknown)}; "
                         f"choose from {', '.join(STAGES)}")
    return names


def final_names(args: argparse.Namespace, names: list[str]) -> list[str]:
    """The file names this export writes into --out (each stage's graph, variants, the manifest)."""
    from runtime.core.contract import MANIFEST_NAME

    files = [STAGES[n].file_name for n in names]
    if "detector" in names and args.detector_nms:
        files += STAGES["detector"].extra_files
    return [*files, MANIFEST_NAME]


def check_paths(args: argparse.Namespace, names: list[str]) -> None:
    """Before any export: --out is a folder we can write, and no output replaces one of the inputs."""
    from runtime.core.validate import ValidationError, check_output_folder, int_in_range

    if args.quantize or args.precision != "fp32":
        int_in_range(args.calib_frames, "--calib-frames", 2, 10_000)
    weights = {f"--{dest.replace('_', '-')}": getattr(args, dest) for dest in WEIGHTS_FLAGS}
    for flag, path in weights.items():  # a typo fails now, not after the stages before it were exported
        if path is None:
            continue
        if not path.exists():
            raise ValidationError(f"{path}: no such checkpoint file ({flag})")
        folder_ok = flag == "--depth-weights" and path.is_dir()  # a Hugging Face model folder
        if not path.is_file() and not folder_ok:
            kind = "a folder" if path.is_dir() else "a device, FIFO or socket"
            raise ValidationError(f"{path}: not a file ({kind}); give the checkpoint file itself ({flag})")
    inputs = [*weights.values(), args.calib_data, args.calib_depth, args.intrinsics]
    check_output_folder(args.out, final_names(args, names), inputs)


def check_depth_options(args: argparse.Namespace, names: list[str]) -> None:
    """Refuse --depth-backend / --depth-size values that do not fit before any stage is exported."""
    from export.depth import depth_backend

    try:
        depth_backend(args)
    except ValueError as e:
        raise SystemExit(f"sharp-export: error: {e}") from None


def variant_plan(args: argparse.Namespace, names: list[str]):
    """The VariantPlan for --precision fp16 / --quantize int8, or None for a plain fp32 export."""
    if args.quantize and args.precision != "fp32":
        raise SystemExit("sharp-export: choose one of --precision fp16 and --quantize int8")
    precision = args.quantize or args.precision
    if args.int8_format is not None and precision != "int8":
        raise SystemExit("sharp-export: --int8-format needs --quantize int8")
    if precision == "fp32":
        return None
    if args.calib_data is None:
        raise SystemExit(f"sharp-export: a {precision} variant needs --calib-data VIDEO_OR_FOLDER "
                         "(frames to calibrate on and to measure its drift from fp32)")
    from export.calibration_data import camera, load_calibration_frames
    from export.int8_format import DEFAULT_FORMAT, FORMATS
    from export.variants import VariantPlan

    frames = load_calibration_frames(args.calib_data, args.calib_frames)
    print(f"{precision}: {len(frames.calibration)} calibration and {len(frames.held_out)} drift frame(s) "
          f"from {args.calib_data}")
    depth = None if "depth" in names else args.calib_depth
    return VariantPlan(precision, frames, camera(args.intrinsics, frames.frame_size), force=args.force_variant,
                       depth_model=depth, int8_format=FORMATS[args.int8_format] if args.int8_format else DEFAULT_FORMAT)


def weights_from_cache(args: argparse.Namespace, names: list[str]) -> None:
    """--weights auto: fill the empty weights flags from the sharp-weights cache, one line per stage."""
    if args.weights != "auto":
        if args.download:
            raise SystemExit("sharp-export: --download needs --weights auto")
        return
    from export.weights.auto import fill_from_cache

    fill_from_cache(args, names, download=args.download)


def export(args: argparse.Namespace, names: list[str], stop) -> int:
    """Every stage is written into a private staging folder inside --out and moved in only when all of
    them (and the manifest) are done: a failure or an interrupt leaves --out exactly as it was."""
    from export.writer import export_stage, write_manifest
    from runtime.core.atomic import Staging
    from runtime.core.contract import MANIFEST_NAME

    results = []
    staging = Staging(args.out)
    try:
        check_paths(args, names)
        weights_from_cache(args, names)
        plan = variant_plan(args, names)
        if plan is not None:  # upstream fp32 graphs feed downstream calibration: depth, pose, then action
            names.sort(key=list(STAGES).index)
        staging.open()
        for name in names:
            for stage in resolve(STAGES[name].torch.export)(args):
                if args.no_simplify:
                    stage.simplify = False
                results.append(export_stage(stage, staging.dir, variant=plan))
        write_manifest(args.out, results, staging=staging.dir)
        written = [*(r.path.name for r in results), *(r.verify["canary"] for r in results if r.verify),
                   MANIFEST_NAME]
        staging.adopt(written)
        with stop.critical(raise_after=False):
            staging.commit(written)
    except BaseException:
        with stop.critical(raise_after=False):
            staging.discard()
        raise
    print(f"manifest: {Path(args.out) / MANIFEST_NAME}")
    if any(r.untrained for r in results):
        print("WARNING: UNTRAINED stage(s): " + ", ".join(r.stage for r in results if r.untrained)
              + " -- outputs are meaningless until real weights are given", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """One error line naming the problem (exit 1) or `interrupted` (exit 130), and --out left untouched."""
    args = parser().parse_args(argv)
    names = selected_stages(args)
    check_depth_options(args, names)
    from export.calibration_data import CalibrationDataError
    from export.weights import WeightsError
    from export.writer import ExportError
    from runtime.cli_errors import exit_status
    from runtime.core.intrinsics import IntrinsicsError
    from runtime.core.validate import ValidationError
    from runtime.interrupt import StopOnSignal
    from sharp_ref.checkpoints import CheckpointError

    expected = (CheckpointError, ExportError, CalibrationDataError, IntrinsicsError, ValidationError, WeightsError)
    nothing = f"nothing was written to {args.out}"
    return exit_status("sharp-export", lambda stop: export(args, names, stop), StopOnSignal(), expected,
                       interrupted=f"interrupted; {nothing}", after_error=f"; {nothing}")


if __name__ == "__main__":
    sys.exit(main())
