"""`sharp-train` (pose | action | synth-data) and `sharp-eval` (pose | action).

Defaults are the SHARP authors' recipe; every run folder gets checkpoint_best.pth (their format, for
sharp-export), last.pth (resume: rerun the same command) and metrics.jsonl. User errors end in one
message and exit status 1, never a traceback.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from runtime.core.facts import DEFAULT_THRESHOLD_U8, POSE_INPUT_SIZE
from sharp_ref.h2o import DETECTOR_DIR, PRED_POSE_DIR


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got {text!r}") from None


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", type=Path, help="dataset root in the H2O layout (subjectS/<scene>/<n>/cam4/...)")
    p.add_argument("--splits", type=Path, help="folder with the split lists (default: the dataset root)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1 ... (default auto)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _run_args(p: argparse.ArgumentParser, epochs: int, batch: int, lr: float, milestones: str, seed: int) -> None:
    p.add_argument("--out", type=Path, required=True, help="run folder (resumes from its last.pth)")
    p.add_argument("--epochs", type=int, default=epochs, help=f"default {epochs}")
    p.add_argument("--batch-size", type=int, default=batch, help=f"default {batch}")
    p.add_argument("--lr", type=float, default=lr, help=f"default {lr:g}")
    p.add_argument("--milestones", type=_ints, default=_ints(milestones), help=f"lr halved at these epochs ({milestones})")
    p.add_argument("--seed", type=int, default=seed, help=f"default {seed} (the authors')")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers (default 0)")
    p.add_argument("--no-resume", action="store_true", help="start afresh even if last.pth exists")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--early-stopping", type=int, help="stop after this many epochs without improvement")
    p.add_argument("--init-weights", type=Path, help="start from a checkpoint_best.pth (fine-tuning)")
    p.add_argument("--threads", type=int, help="torch CPU threads")


def train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sharp-train", description="Train SHARP's networks on H2O-layout data.")
    sub = p.add_subparsers(dest="command", required=True)
    pose = sub.add_parser("pose", help="EffHandEgoNet3D: SGD 0.1, momentum 0.9, batch 32, best by val MPJPE")
    _common(pose)
    _run_args(pose, 110, 32, 0.1, "50,60,70,80,90,100", 37)
    pose.add_argument("--input-size", type=int, default=POSE_INPUT_SIZE,
                      help=f"{POSE_INPUT_SIZE} (SHARP); smaller only for experiments")
    pose.add_argument("--backbone-weights", type=Path, help="torchvision EfficientNetV2-S ImageNet file for the trunk")
    pose.add_argument("--freeze-backbone", action="store_true", help="train the heads only")
    pose.add_argument("--trunk", choices=["efficientnet_v2_s", "tiny"], default="efficientnet_v2_s",
                      help="tiny: a CPU test stand-in, not SHARP's network")
    pose.add_argument("--hand-selection", choices=["predicted", "gt"], default="predicted",
                      help="hands the heatmap and z losses use (authors: predicted present)")
    pose.add_argument("--no-mask", action="store_true", help="train on unmasked frames (no pseudo-depth)")
    pose.add_argument("--blur-p", type=float, default=0.0, help="probability of a Gaussian blur (paper; code: 0)")
    pose.add_argument("--optimizer", choices=["sgd", "adamw"], default="sgd", help="sgd (the recipe) or adamw")
    pose.add_argument("--amp", action="store_true", help="fp16 autocast on CUDA, as the authors train")
    pose.add_argument("--max-train", type=int, help="use only the first N training frames")
    pose.add_argument("--max-val", type=int, help="use only the first N validation frames")
    pose.add_argument("--cache-images", action="store_true", help="keep decoded frames in memory")
    action = sub.add_parser("action", help="Hand3DActionTransformer: AdamW 1e-3, batch 64, best by val accuracy")
    _common(action)
    _run_args(action, 1000, 64, 1e-3, "500,700,900,1100", 42)
    _pose_source_args(action)
    action.add_argument("--weight-decay", type=float, default=1e-4)
    synth = sub.add_parser("synth-data", help="write a tiny synthetic dataset in the H2O layout")
    synth.add_argument("out", type=Path)
    synth.add_argument("--seed", type=int, default=0)
    return p


def _pose_source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pose-source", choices=["gt", "pred"], default="gt",
                   help="hand poses from GT annotations or cached network predictions (sharp-eval pose --write-poses)")
    p.add_argument("--pose-root", type=Path, help="root holding the cached predictions (default: the dataset root)")
    p.add_argument("--pose-folder", default=PRED_POSE_DIR, help=f"cam4 folder of cached poses (default {PRED_POSE_DIR})")
    p.add_argument("--object-source", choices=["gt", "detector"], default="gt",
                   help="object box and label from GT or from YOLO --save-txt files")
    p.add_argument("--detector-folder", default=DETECTOR_DIR, help=f"cam4 folder of YOLO txt files (default {DETECTOR_DIR})")


def eval_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sharp-eval", description="SHARP's metrics through torch or ONNX.")
    sub = p.add_subparsers(dest="command", required=True)
    for name, what in (("pose", "MPJPE (mm) per hand"), ("action", "top-1 accuracy or the challenge file")):
        s = sub.add_parser(name, help=what)
        _common(s)
        src = s.add_mutually_exclusive_group(required=True)
        src.add_argument("--weights", type=Path, help="checkpoint_best.pth (torch)")
        src.add_argument("--onnx", type=Path, help=f"{name}.onnx from sharp-export (onnxruntime, no torch)")
        s.add_argument("--split", choices=["train", "val", "test"], default="val")
        s.add_argument("--json", type=Path, help="also write the result here")
        s.add_argument("--limit", type=int, help="only the first N items of the split")
    pose = sub.choices["pose"]
    pose.add_argument("--threshold", type=int, default=DEFAULT_THRESHOLD_U8,
                      help=f"mask threshold on the uint8 map (default {DEFAULT_THRESHOLD_U8})")
    pose.add_argument("--no-mask", action="store_true")
    pose.add_argument("--input-size", type=int, default=POSE_INPUT_SIZE)
    pose.add_argument("--trunk", choices=["efficientnet_v2_s", "tiny"], default="efficientnet_v2_s")
    pose.add_argument("--batch-size", type=int, default=8)
    pose.add_argument("--write-poses", type=Path,
                      help="also write each frame's kpts25d to DIR/<seq>/cam4/hand_pose_3d_own/ for action training")
    action = sub.choices["action"]
    _pose_source_args(action)
    action.add_argument("--submission", type=Path, help=f"write the H2O challenge file ({'action_labels.json'})")
    return p


def _user_errors() -> tuple[type[BaseException], ...]:
    from runtime.core.intrinsics import IntrinsicsError
    from sharp_ref.h2o import H2OError
    from sharp_ref.training import TrainingError

    errors: list[type[BaseException]] = [H2OError, TrainingError, IntrinsicsError, OSError]
    try:
        from sharp_ref.checkpoints import CheckpointError
        errors.append(CheckpointError)
    except ImportError:  # torch-free install: no checkpoints to read
        pass
    return tuple(errors)


def _guarded(prog: str, run) -> int:
    """The project's one exit path (runtime.cli_errors): an interrupt resumes from the last checkpoint."""
    from runtime.cli_errors import exit_status
    from runtime.interrupt import RaiseOnSignal

    return exit_status(prog, lambda _: run(), RaiseOnSignal(), _user_errors(),
                       interrupted="interrupted; rerun the same command to resume")


def train_main(argv: list[str] | None = None) -> int:
    args = train_parser().parse_args(argv)

    def run() -> int:
        if args.command == "synth-data":
            from sharp_ref.training.synthetic_h2o import make_synthetic_h2o

            layout = make_synthetic_h2o(args.out, seed=args.seed)
            print(f"synthetic H2O layout in {layout.root}")
            return 0
        common = dict(data=args.data, out=args.out, splits=args.splits, epochs=args.epochs, batch_size=args.batch_size,
                      lr=args.lr, milestones=args.milestones, seed=args.seed, workers=args.workers,
                      device=args.device, resume=not args.no_resume, augment=not args.no_augment,
                      early_stopping=args.early_stopping, init_weights=args.init_weights,
                      show_progress=not args.quiet, threads=args.threads)
        if args.command == "pose":
            from sharp_ref.training.train_pose import PoseTrainConfig, train_pose

            summary = train_pose(PoseTrainConfig(
                **common, input_size=args.input_size, backbone_weights=args.backbone_weights,
                freeze_backbone=args.freeze_backbone, trunk=args.trunk, hand_selection=args.hand_selection,
                mask=not args.no_mask, blur_p=args.blur_p, amp=args.amp, optimizer=args.optimizer, max_train=args.max_train,
                max_val=args.max_val, cache_images=args.cache_images))
        else:
            from sharp_ref.training.train_action import ActionTrainConfig, train_action

            summary = train_action(ActionTrainConfig(
                **common, weight_decay=args.weight_decay, pose_source=args.pose_source, pose_root=args.pose_root,
                pose_folder=args.pose_folder, object_source=args.object_source,
                detector_folder=args.detector_folder))
        print(json.dumps(summary, sort_keys=True))
        return 0

    return _guarded("sharp-train", run)


def eval_main(argv: list[str] | None = None) -> int:
    args = eval_parser().parse_args(argv)

    def run() -> int:
        from sharp_ref import h2o
        from sharp_ref.training import atomic_write_text
        from sharp_ref.training import evaluate as ev

        root = h2o.check_root(args.data)
        show = not args.quiet
        if args.command == "pose":
            frames = h2o.read_pose_split(h2o.split_file(args.splits or root, "pose", args.split))[: args.limit]
            if args.onnx:
                result = ev.evaluate_pose_onnx(root, frames, args.onnx, args.threshold, not args.no_mask,
                                               write_poses=args.write_poses, show_progress=show)
            else:
                result = ev.evaluate_pose_torch(root, frames, args.weights, args.input_size, args.trunk,
                                                args.threshold, not args.no_mask, args.batch_size, args.device,
                                                args.write_poses, show)
        else:
            clips = h2o.read_action_split(h2o.split_file(args.splits or root, "action", args.split))[: args.limit]
            kw = dict(pose_source=args.pose_source, object_source=args.object_source, pose_root=args.pose_root,
                      pose_folder=args.pose_folder, detector_folder=args.detector_folder,
                      submission=args.submission, show_progress=show)
            if args.onnx:
                result = ev.evaluate_action_onnx(root, clips, args.onnx, **kw)
            else:
                result = ev.evaluate_action_torch(root, clips, args.weights, **kw)
        text = json.dumps(result, indent=2, sort_keys=True)
        if args.json:
            atomic_write_text(args.json, text + "\n")
        print(text)
        return 0

    return _guarded("sharp-eval", run)
