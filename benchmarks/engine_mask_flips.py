"""Where two engines' end-to-end outputs part: the SHARP mask's threshold, not the networks.

Every stage of an OpenVINO run is within its fp32 parity bound of onnxruntime's (`sharp-check --provider
openvino`), yet `sharp-run` outputs can differ by more: the keep-mask d / max >= t is a step, and a pixel
whose d / max lies within fp32 noise of t can land on either side. This runs the depth and pose stages on
both engines frame by frame and separates the two causes:

- depth: largest difference relative to the map's maximum; the keep-mask the pose graph builds from each
  map (`sharp_ref.masking.mask_from_depth`, in float64: bilinear resize to the pose input, the resized
  map's max, d / max >= t), the pixels that flip, and how far each flipped pixel's d / max was from t (within
  the depth noise: a tie, not an engine error);
- pose on the *same* depth map (the engine alone) and on each engine's own map (end to end).

Usage (a models folder from `sharp-export --all`, the `openvino` extra installed):

    python benchmarks/engine_mask_flips.py MODELS samples/sample.mp4 samples/cam.json [--provider openvino]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from runtime.core import stage_inputs as SI
from runtime.core.cpu import cpu_info
from runtime.core.facts import DEFAULT_THRESHOLD, POSE_INPUT_SIZE
from runtime.core.intrinsics import Intrinsics
from runtime.engines import EngineOptions
from runtime.session import open_stage, read_manifest
from runtime.sources import open_source


def pose_ratio(depth: np.ndarray) -> np.ndarray:
    """d / max of the map resized as the pose graph resizes it (float64): the number its mask thresholds
    (`sharp_ref.masking.mask_from_depth`: bilinear, no antialias, the resized map's max; these maps are > 0)."""
    d = torch.nn.functional.interpolate(torch.from_numpy(depth[None, None]), size=(POSE_INPUT_SIZE,) * 2,
                                        mode="bilinear", align_corners=False)[0, 0].numpy()
    return d / d.max()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", type=Path)
    p.add_argument("video")
    p.add_argument("intrinsics", type=Path)
    p.add_argument("--provider", default="openvino")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    manifest = read_manifest(args.models)
    base, other = "cpu", args.provider
    options = EngineOptions()
    depth = {e: open_stage(args.models, "depth", manifest, e, args.threads, options=options) for e in (base, other)}
    pose = {e: open_stage(args.models, "pose", manifest, e, args.threads, options=options) for e in (base, other)}
    t = DEFAULT_THRESHOLD  # what sharp-run feeds the pose graph unless --threshold
    cam = Intrinsics.from_json(args.intrinsics)
    worst = {"depth_rel": 0.0, "flipped_max_distance_from_threshold": 0.0, "pose_same_depth_uv_px": 0.0,
             "pose_same_depth_xyz_mm": 0.0, "end_to_end_uv_px": 0.0, "end_to_end_xyz_mm": 0.0}
    frames = flips = kept = 0
    for frame in open_source(args.video):
        rgb = frame.rgb
        K = cam.scaled_to(rgb.shape[1], rgb.shape[0]).matrix()
        feeds = SI.depth_inputs(rgb, depth[base].facts)
        maps = {e: depth[e].run(feeds)["depth"][0].astype(np.float64) for e in (base, other)}
        ratio = {e: pose_ratio(m) for e, m in maps.items()}
        keep = {e: r >= t for e, r in ratio.items()}
        flipped = keep[base] != keep[other]
        frames, flips, kept = frames + 1, flips + int(flipped.sum()), kept + int(keep[base].sum())
        worst["depth_rel"] = max(worst["depth_rel"], float(np.abs(maps[other] - maps[base]).max() / maps[base].max()))
        if flipped.any():
            worst["flipped_max_distance_from_threshold"] = max(worst["flipped_max_distance_from_threshold"],
                                                               float(np.abs(ratio[base][flipped] - t).max()))

        def joints(engine: str, depth_map: np.ndarray) -> dict:
            inputs = SI.pose_inputs(rgb, depth_map.astype(np.float32), K, t, facts=pose[engine].facts)
            return pose[engine].run(inputs)

        ref, same, own = joints(base, maps[base]), joints(other, maps[base]), joints(other, maps[other])
        for key, got in (("pose_same_depth", same), ("end_to_end", own)):
            worst[f"{key}_uv_px"] = max(worst[f"{key}_uv_px"], float(np.abs(got["uv"] - ref["uv"]).max()))
            worst[f"{key}_xyz_mm"] = max(worst[f"{key}_xyz_mm"], float(np.abs(got["xyz"] - ref["xyz"]).max()))
    print(json.dumps({"cpu": cpu_info()["model"], "engines": [base, other], "frames": frames, "threshold": t,
                      "mask_pixels_kept": kept, "mask_flips": flips, **worst}, indent=1))


if __name__ == "__main__":
    main()
