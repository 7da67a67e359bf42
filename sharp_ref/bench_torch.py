"""The torch reference of each stage as a timed module, for `sharp-bench --compare-torch`.

Same architecture, same inputs, eager mode, `torch.inference_mode`, the same thread count as the
onnxruntime session. Weights do not change the cost, so untrained builds are used: timing only.
`sharp-bench` runs this module as its own process (`python -m sharp_ref.bench_torch`), so torch never
enters the runtime's process and its memory never counts in the onnxruntime figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

import numpy as np
import torch

from runtime.bench import time_calls
from runtime.core.facts import DPT_HYBRID
from sharp_ref import stages as S


def depth_graph(facts: dict) -> torch.nn.Module:
    """The depth file's own backend (its 1.1 "backend" fact; DPT-Hybrid for 1.0 files), by its registry entry."""
    from runtime.stages import backend, resolve

    entry = backend(str(facts.get("backend", DPT_HYBRID)))  # KeyError naming the backends there are
    network, _ = resolve(entry.torch.build)()
    return resolve(entry.torch.wrapper)(network).eval()


def pose_graph(facts: dict) -> torch.nn.Module:
    from sharp_ref.effhandegonet3d import build_effhandegonet3d

    return S.PoseStage(build_effhandegonet3d()[0]).eval()


def frame_graph(facts: dict) -> torch.nn.Module:
    return S.FrameStage(depth_graph(facts.get("depth", {})), pose_graph(facts.get("pose", {}))).eval()


def action_graph(facts: dict) -> torch.nn.Module:
    from sharp_ref.action_transformer import build_action_transformer

    return S.ActionStage(build_action_transformer()[0]).eval()


def detector_graph(facts: dict) -> torch.nn.Module:
    """The exported graph is the fused deploy model: time the same."""
    from sharp_ref.yolov7 import build_yolov7

    return build_yolov7(facts.get("variant", "yolov7-tiny"), int(facts.get("nc", 8))).fuse().eval()


def reference_call(stage: str, facts: dict, feeds: dict[str, np.ndarray], threads: int) -> Callable[[], object]:
    """A no-argument call of the stage's torch graph (the registry's `torch.graph`) on `feeds`."""
    from runtime.stages import resolve
    from runtime.stages import stage as registry_stage

    torch.set_num_threads(threads)
    module = resolve(registry_stage(stage).torch.graph)(facts)
    inputs = tuple(torch.from_numpy(v) for v in feeds.values())

    def call() -> object:
        with torch.inference_mode():
            return module(*inputs)

    return call


def main(argv: list[str] | None = None) -> int:
    """`python -m sharp_ref.bench_torch STAGE FEEDS.npz FACTS.json --threads N ...`: prints the call times
    in ms as one JSON line (what `runtime.bench.compare_torch` reads back)."""
    p = argparse.ArgumentParser(prog="sharp_ref.bench_torch")
    p.add_argument("stage")
    p.add_argument("feeds")
    p.add_argument("facts")
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--min-seconds", type=float, default=0.0)
    args = p.parse_args(argv)
    with np.load(args.feeds, allow_pickle=False) as z:
        feeds = {k: z[k] for k in z.files}
    with open(args.facts, encoding="utf-8") as f:
        facts = json.load(f)
    fn = reference_call(args.stage, facts, feeds, args.threads)
    print(json.dumps({"times_ms": time_calls(fn, args.warmup, args.runs, args.min_seconds)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
