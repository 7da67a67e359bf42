"""End-to-end timing for `sharp-bench --video`: sharp-run's time per frame against the sum of its stages.

The difference is the pipeline's own overhead: decoding, resizing, pre/post-processing in numpy,
frame vectors, JSON lines. It is measured on the real pipeline, writing to a throw-away folder.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from runtime.camera import Camera
from runtime.core.facts import H2O_INTRINSICS
from runtime.core.intrinsics import Intrinsics
from runtime.outputs import OutputSet
from runtime.pipeline import Pipeline, RunConfig
from runtime.sources import open_source
from runtime.stage_models import load_models

NETWORK_STAGES = ("depth", "pose", "frame", "detector", "action")


def measure(args: argparse.Namespace, threads: int, rows: list[dict], provider: str | None = None,
            engine_options=None, verify: str = "auto") -> dict:
    """`provider`/`engine_options` default to args' (sharp-bench --provider, --precision-hint, --cache-dir)."""
    cam = Intrinsics.from_json(args.intrinsics) if args.intrinsics else Intrinsics(**H2O_INTRINSICS)
    if provider is None:
        from runtime.bench import engine_options as from_args

        provider, engine_options = args.provider, from_args(args)
    models = load_models(args.models, provider, threads, verify=verify, engine_options=engine_options)
    tmp = Path(tempfile.mkdtemp(prefix="sharp-bench-"))
    try:
        cfg = RunConfig(models_dir=Path(args.models), provider=provider, threads=threads, every=args.every,
                        engine_options=engine_options)
        outputs = OutputSet(tmp)
        summary = Pipeline(models, Camera(cam), cfg).run(open_source(str(args.video)), outputs)
        outputs.discard()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    lat = summary["latency"]
    frames = summary["frames"]
    wall_ms = summary["wall_s"] * 1000.0
    stage_ms = {s: lat[s]["mean_ms"] * lat[s]["count"] for s in NETWORK_STAGES if lat.get(s, {}).get("count")}
    in_stages = sum(stage_ms.values())
    return {
        "video": str(args.video), "frames": frames, "every": args.every,
        "wall_ms_per_frame": wall_ms / frames,
        "stages_ms_per_frame": {s: v / frames for s, v in stage_ms.items()},
        "sum_of_stages_ms_per_frame": in_stages / frames,
        "overhead_fraction": (wall_ms - in_stages) / wall_ms,
        "frames_per_second": summary["frames_per_second"],
        "stage_medians_from_bench_ms": {r["stage"]: r["median_ms"] for r in rows},
    }
