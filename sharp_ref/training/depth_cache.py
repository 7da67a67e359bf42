"""`sharp-depth-cache`: write SHARP's pseudo-depth PNG for every frame of an H2O-layout dataset.

For `.../cam4/rgb/000123.png` it writes `.../cam4/depth_est_low/000123.png`: DPT-Hybrid's 384x384
relative inverse depth quantised as the authors store it (uint8(d * 255 / max d), `quantise_depth`).
Frames whose PNG exists are skipped, so an interrupted run resumes. The depth model runs through
onnxruntime from `depth.onnx` (sharp-export --stages depth; no torch needed) or, with `--torch-weights`,
through the torch reference. Each PNG is written to a temporary name and renamed. A depth.onnx of another
backend (Depth Anything V2) is fed at its own size and resize rule, read from its metadata.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from runtime.core.atomic import atomic_path
from runtime.core.resize import preprocess_depth
from sharp_ref import h2o
from sharp_ref.masking import quantise_depth

DepthFn = Callable[[np.ndarray], np.ndarray]  # (B,3,384,384) RGB [0,1] -> (B,384,384)
PrepareFn = Callable[[np.ndarray], np.ndarray]  # (H,W,3) uint8 RGB frame -> (3,h,w) float32 RGB [0,1]


def onnx_depth(path: Path) -> tuple[DepthFn, PrepareFn]:
    """The file's depth function and its frame preparation (size and resize rule from its sharp.facts)."""
    from runtime.core import stage_inputs
    from runtime.core.contract import facts_from_metadata
    from sharp_ref.training.evaluate import onnx_session

    session = onnx_session(path)
    if [i.name for i in session.get_inputs()] != ["image"] or "depth" not in [o.name for o in session.get_outputs()]:
        raise h2o.H2OError(f"{path}: not a depth stage (expected input 'image' and output 'depth')")
    facts = facts_from_metadata(session.get_modelmeta().custom_metadata_map)
    return (lambda batch: session.run(["depth"], {"image": batch})[0],
            lambda frame: stage_inputs.depth_inputs(frame, facts)["image"][0])


def torch_depth(weights: Path | None) -> DepthFn:
    import torch

    from sharp_ref.dpt_hybrid import DepthStage, build_dpt_hybrid

    stage = DepthStage(build_dpt_hybrid(weights)[0]).eval()

    def run(batch: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return stage(torch.from_numpy(batch)).numpy()

    return run


def frames_to_do(root: Path, splits: list[str], split_dir: Path | None) -> list[h2o.PoseFrame]:
    """The frames of the given pose splits, or every rgb/*.png under root when no split is named."""
    if splits:
        frames: list[h2o.PoseFrame] = []
        for s in splits:
            frames += h2o.read_pose_split(h2o.split_file(split_dir or root, "pose", s))
    else:
        frames = [h2o.PoseFrame(p.relative_to(root).as_posix())
                  for p in sorted(root.glob(f"**/{h2o.CAMERA}/{h2o.RGB_DIR}/*.png"))]
    seen: set[str] = set()
    return [f for f in frames if not (f.rgb in seen or seen.add(f.rgb))]


def write_png(path: Path, image: np.ndarray) -> None:
    with atomic_path(path, suffix=".png") as tmp:  # cv2 picks the encoder from the suffix
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"{path}: could not write the PNG")


def cache_depth(root: Path, frames: list[h2o.PoseFrame], depth: DepthFn, batch_size: int = 1,
                show_progress: bool = True, prepare: PrepareFn = preprocess_depth) -> dict[str, int]:
    """Write the missing PNGs; returns {"written", "skipped"}."""
    from runtime.progress import Progress

    todo = [f for f in frames if not (root / f.sibling(h2o.DEPTH_CACHE_DIR, ".png")).exists()]
    bar = Progress(len(frames), enabled=show_progress)
    done = len(frames) - len(todo)
    bar.update(done)
    for start in range(0, len(todo), batch_size):
        chunk = todo[start:start + batch_size]
        batch = np.stack([prepare(h2o.read_rgb(root / f.rgb)) for f in chunk])
        maps = np.asarray(depth(batch))
        for f, d in zip(chunk, maps):
            write_png(root / f.sibling(h2o.DEPTH_CACHE_DIR, ".png"), quantise_depth(d))
        done += len(chunk)
        bar.update(done)
    bar.close()
    return {"written": len(todo), "skipped": len(frames) - len(todo)}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sharp-depth-cache", description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path, help="dataset root in the H2O layout")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--onnx", type=Path, help="depth.onnx from sharp-export (onnxruntime)")
    src.add_argument("--torch-weights", type=Path, help="DPT-Hybrid weights for the torch reference")
    p.add_argument("--split", action="append", default=[], choices=list(h2o.SPLITS),
                   help="only the frames of this pose split (repeatable; default: every rgb frame)")
    p.add_argument("--splits", type=Path, help="folder with the split lists (default: the dataset root)")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        root = h2o.check_root(args.data)
        frames = frames_to_do(root, args.split, args.splits)
        if not frames:
            raise h2o.H2OError(f"{root}: no frames found (expected .../{h2o.CAMERA}/{h2o.RGB_DIR}/*.png)")
        depth, prepare = onnx_depth(args.onnx) if args.onnx else (torch_depth(args.torch_weights), preprocess_depth)
        counts = cache_depth(root, frames, depth, args.batch_size, not args.quiet, prepare)
    except KeyboardInterrupt:
        print("sharp-depth-cache: interrupted; rerun to continue (finished frames are kept)", file=sys.stderr)
        return 130
    except Exception as e:  # user errors: missing files, bad model, unreadable frames
        from sharp_ref.training import TrainingError

        known = (h2o.H2OError, TrainingError, OSError)
        try:
            from sharp_ref.checkpoints import CheckpointError
            known = known + (CheckpointError,)
        except ImportError:
            pass
        if not isinstance(e, known):
            raise
        print(f"sharp-depth-cache: error: {e}", file=sys.stderr)
        return 1
    print(f"sharp-depth-cache: {counts['written']} written, {counts['skipped']} already there")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
