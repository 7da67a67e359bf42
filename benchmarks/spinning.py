"""Measure onnxruntime's intra-op spinning and denormals-as-zero with the pipeline's four sessions in one process.

Two designs. `--mode runs`: each configuration runs the real `sharp-run` pipeline end to end on the clip,
configurations rotated round by round. On a shared machine whose load changes by several times within
minutes that is dominated by the load, so `--mode paired` (default) loads the four sessions of every
configuration at once and, frame by frame, runs each configuration's depth -> pose -> detector -> action
on the same decoded frame in rotating order: every configuration's frame time is measured next to the
others', and the verdict is the median of per-frame ratios to the default (spinning on, denormals kept).
Usage:

    python benchmarks/spinning.py MODELS VIDEO [--mode paired|runs] [--rounds 2] [--out report.json]
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import platform
import shutil
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort

from runtime.camera import Camera
from runtime.core.cpu import available_cpus, cpu_info
from runtime.core.facts import H2O_INTRINSICS
from runtime.core.intrinsics import Intrinsics
from runtime.engines import onnxruntime_engine as E
from runtime.outputs import OutputSet
from runtime.pipeline import Pipeline, RunConfig
from runtime.sources import open_source
from runtime.stage_models import load_models

# The first is onnxruntime's own default (spinning on, denormals kept): the reference of the ratios.
CONFIGS = [{"allow_spinning": s, "denormals_as_zero": d} for s, d in itertools.product((True, False), (False, True))]


def one_run(models_dir: Path, video: Path, threads: int, config: dict) -> dict:
    E.ALLOW_SPINNING, E.DENORMALS_AS_ZERO = config["allow_spinning"], config["denormals_as_zero"]
    models = load_models(models_dir, "cpu", threads, verify="never")
    tmp = Path(tempfile.mkdtemp(prefix="sharp-spin-"))
    try:
        cfg = RunConfig(models_dir=models_dir, threads=threads)
        outputs = OutputSet(tmp)
        summary = Pipeline(models, Camera(Intrinsics(**H2O_INTRINSICS)), cfg).run(open_source(str(video)), outputs)
        outputs.discard()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        del models
        gc.collect()
    lat = summary["latency"]
    return {**config, "frames": summary["frames"], "wall_ms_per_frame": summary["wall_s"] * 1000 / summary["frames"],
            "stage_mean_ms": {s: lat[s]["mean_ms"] for s in ("depth", "pose", "detector", "action") if s in lat}}


def paired(models_dir: Path, video: Path, threads: int) -> dict:
    """Per frame, each configuration's four sessions on the same frame, in rotating order."""
    import time

    cam = Intrinsics(**H2O_INTRINSICS)
    loaded = []
    for config in CONFIGS:
        E.ALLOW_SPINNING, E.DENORMALS_AS_ZERO = config["allow_spinning"], config["denormals_as_zero"]
        loaded.append(load_models(models_dir, "cpu", threads, verify="never"))
    clip = np.zeros((loaded[0].action.clip_length, loaded[0].action.vector_length), np.float32)
    times: list[list[float]] = [[] for _ in CONFIGS]
    source = open_source(str(video))
    try:
        for k, frame in enumerate(source):
            K = cam.scaled_to(*frame.rgb.shape[1::-1]).matrix()
            for i in [(k + j) % len(CONFIGS) for j in range(len(CONFIGS))]:
                m = loaded[i]
                t = time.perf_counter()
                m.pose(frame.rgb, m.depth(frame.rgb), K)
                m.detector(frame.rgb)
                m.action(clip)
                times[i].append(1000.0 * (time.perf_counter() - t))
    finally:
        source.close()
    base = np.asarray(times[0])
    table = [{**config, "median_frame_ms": float(np.median(t)), "min_frame_ms": float(np.min(t)),
              "median_ratio_to_default": float(np.median(np.asarray(t) / base)), "frames": len(t)}
             for config, t in zip(CONFIGS, times)]
    return {"design": "paired per frame", "default": CONFIGS[0], "table": table,
            "per_frame_ms": [[round(x, 1) for x in t] for t in times],
            "fastest": min(table, key=lambda t: t["median_ratio_to_default"])}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", type=Path)
    p.add_argument("video", type=Path)
    p.add_argument("--mode", choices=("paired", "runs"), default="paired")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    threads = args.threads or available_cpus()
    if args.mode == "paired":
        report = {"format": "sharp spinning/denormals report", "cpu": cpu_info(), "threads": threads,
                  "onnxruntime": ort.__version__, "python": platform.python_version(), "video": args.video.name,
                  **paired(args.models, args.video, threads)}
        if args.out:
            args.out.write_text(json.dumps(report, indent=2) + "\n")
        print(json.dumps(report["table"], indent=1))
        return
    runs = []
    for r in range(args.rounds):
        order = CONFIGS[r % len(CONFIGS):] + CONFIGS[:r % len(CONFIGS)]  # rotate: no config always first
        for config in order:
            row = one_run(args.models, args.video, threads, config)
            row["round"] = r
            runs.append(row)
            print(json.dumps(row), flush=True)
    table = []
    for config in CONFIGS:
        walls = [x["wall_ms_per_frame"] for x in runs if all(x[k] == v for k, v in config.items())]
        table.append({**config, "median_wall_ms_per_frame": float(np.median(walls)), "min_wall_ms_per_frame": min(walls),
                      "runs": len(walls)})
    best = min(table, key=lambda t: t["median_wall_ms_per_frame"])
    report = {"format": "sharp spinning/denormals report", "cpu": cpu_info(), "threads": threads,
              "onnxruntime": ort.__version__, "python": platform.python_version(), "video": args.video.name,
              "runs": runs, "table": table, "fastest": best}
    text = json.dumps(report, indent=2) + "\n"
    if args.out:
        args.out.write_text(text)
    print(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
