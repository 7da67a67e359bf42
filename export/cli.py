"""`sharp-export`: write the stage graphs, their manifest, and prove each against the torch reference."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

# stage name -> "module:function"; the function takes the parsed args and returns a list of ExportStage.
STAGE_BUILDERS: dict[str, str] = {
    "depth": "export.depth:build",
    "pose": "export.pose:build",
    "action": "export.action:build",
    "detector": "export.detector:build",
    "frame": "export.frame:build",  # optional fused depth + pose graph
}
ALL_STAGES = ("depth", "pose", "action", "detector")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sharp-export",
        description="Export SHARP stages to ONNX with metadata, a manifest and a parity check. "
        "Without weights a stage is exported UNTRAINED (deterministic initialisation) and marked so.",
    )
    p.add_argument("--stages", default=None, help=f"comma-separated subset of {','.join(STAGE_BUILDERS)}")
    p.add_argument("--all", action="store_true", help="export every stage")
    p.add_argument("--out", type=Path, default=Path("models"), help="output folder (default: models)")
    p.add_argument("--pose-weights", type=Path, help="authors' EffHandEgoNet3D checkpoint_best.pth")
    p.add_argument("--backbone-weights", type=Path,
                   help="torchvision EfficientNetV2-S ImageNet file to initialise the pose trunk (no pose weights)")
    p.add_argument("--action-weights", type=Path, help="authors' Hand3DActionTransformer checkpoint_best.pth")
    p.add_argument("--depth-weights", type=Path, help="DPT-Hybrid: HF folder, weights file, or MiDaS .pt")
    p.add_argument("--detector-weights", type=Path, help="YOLOv7 / YOLOv7-tiny official .pt or state dict")
    p.add_argument("--detector-variant", choices=["yolov7", "yolov7-tiny"], default="yolov7-tiny",
                   help="architecture for an untrained detector or a plain state dict (default yolov7-tiny)")
    p.add_argument("--detector-nms", action="store_true", help="also put NMS in the detector graph")
    p.add_argument("--frame", action="store_true", help="also write the fused per-frame graph frame.onnx")
    p.add_argument("--no-simplify", action="store_true", help="skip onnxsim")
    return p


def selected_stages(args: argparse.Namespace) -> list[str]:
    if args.all:
        return list(ALL_STAGES) + (["frame"] if args.frame else [])
    if not args.stages:
        raise SystemExit("sharp-export: name --stages (e.g. --stages pose,action) or --all")
    names = [s.strip() for s in args.stages.split(",") if s.strip()]
    if args.frame and "frame" not in names:
        names.append("frame")
    unknown = [s for s in names if s not in STAGE_BUILDERS]
    if unknown:
        raise SystemExit(f"sharp-export: unknown stage(s) {', '.join(unknown)}; choose from {', '.join(STAGE_BUILDERS)}")
    return names


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    names = selected_stages(args)
    from export.writer import ExportError, export_stage, write_manifest
    from sharp_ref.checkpoints import CheckpointError

    results = []
    try:
        for name in names:
            module, func = STAGE_BUILDERS[name].split(":")
            build = getattr(importlib.import_module(module), func)
            for stage in build(args):
                if args.no_simplify:
                    stage.simplify = False
                results.append(export_stage(stage, args.out))
    except (CheckpointError, ExportError, OSError) as e:
        print(f"sharp-export: error: {e}", file=sys.stderr)
        if results:
            write_manifest(args.out, results)
        return 1
    manifest = write_manifest(args.out, results)
    print(f"manifest: {manifest}")
    if any(r.untrained for r in results):
        print("WARNING: UNTRAINED stage(s): " + ", ".join(r.stage for r in results if r.untrained)
              + " -- outputs are meaningless until real weights are given", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
