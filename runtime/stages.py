"""The stage registry: one entry per stage, holding or pointing to everything about it.

`sharp-export` (stage choices, builders, file names, weights flags), `--weights auto`, the variants code
(calibration feeds, drift metrics and bounds, canary size), `sharp-bench` and its torch comparison iterate
over `STAGES` instead of naming stages; the runtime's pipeline composes the stages' classes by role. A test
checks that every entry has every part. The torch side (reference network, checkpoint reader, export
wrapper, the exporter) is named by import path, "module:name", so that this module, like all of
`runtime/`, never imports torch; `resolve` turns a path into the object, and only the torch side (the
exporter, `sharp_ref`) calls it. `tests/test_layers.py` proves the runtime never imports torch, and
`tests/test_stage_registry.py` resolves every path. Depth networks are a second table, `DEPTH_BACKENDS`:
the depth stage takes whichever backend its file's facts name.

A new stage touches: `runtime/core/facts.py` (its facts), `runtime/core/contract.py` (its I/O),
`runtime/core/parity.py` and `runtime/core/drift.py` (its parity fields, drift metrics and bounds),
`runtime/core/stage_inputs.py` (its inputs from a frame), its runtime class (`runtime/models.py`), one
function each in `runtime/bench_feeds.py` and `export/variant_feeds.py`, its reference network
(`sharp_ref/`), its export module (`export/<stage>.py`), and one entry here.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from runtime import bench_feeds
from runtime.core import contract as C
from runtime.core import drift as D
from runtime.core import facts as F
from runtime.core import parity as P
from runtime.core import stage_inputs
from runtime.models import ActionModel, DepthModel, DetectorModel, FusedFrameModel, PoseModel

Feeds = dict[str, np.ndarray]


@dataclass(frozen=True)
class TorchParts:
    """A stage's or a backend's torch side, by import path ("module:name", see `resolve`)."""

    build: str  # the reference network: (weights path or None, ...) -> (network, weights sha256 or "untrained")
    read_checkpoint: str  # the checkpoint reader of the format(s) the community publishes
    wrapper: str  # the export wrapper: an nn.Module taking the contract's inputs in order, giving its outputs
    graph: str  # (facts) -> that wrapper around an untrained network (sharp-bench --compare-torch)
    export: str  # (argparse.Namespace) -> list[export.stage.ExportStage]


@dataclass(frozen=True)
class Stage:
    """Everything about one stage. `contract`, `facts`, `parity_fields`, `drift_bounds` and `drift_metrics`
    are the core's own definitions; the rest is what the applications built on the core need."""

    name: str
    summary: str
    contract: C.StageContract  # its default-size contract; a depth file's own size: C.depth_contract(size)
    facts: Callable[[], dict]  # the facts the exporter writes into the file (runtime reads them back)
    model: type  # the runtime class: session + pre/post-processing (runtime.models)
    inputs: Callable  # the one function that builds its graph inputs from a frame (detector: and its letterbox)
    parity_fields: tuple[P.Field, ...]  # ONNX vs float64 per output field, bounds from fp32 noise
    drift_metrics: Callable[..., dict]  # what a variant (or another engine) changes, in user-facing numbers
    drift_bounds: tuple[D.Bound, ...]
    bench_feed: Callable[..., Feeds]  # (facts, graph input names, batch, seed) -> valid inputs for timing
    torch: TorchParts
    calibration: str  # "module:name" of its int8-calibration / drift feeds (export.variant_feeds)
    in_all: bool = True  # written by `sharp-export --all` (the fused frame graph is opt-in: --frame)
    canary_samples: int = 1  # held-out inputs kept as a variant's on-device canary (runtime.verify)
    extra_files: tuple[str, ...] = ()  # optional second graphs of the stage (detector_nms.onnx)
    weights_flags: tuple[str, ...] = ()  # sharp-export options (argparse dests) that carry its checkpoints
    weights_of: tuple[str, ...] = ()  # for a composite graph: the stages whose weights it is built from

    @property
    def file_name(self) -> str:
        return f"{self.name}.onnx"


@dataclass(frozen=True)
class DepthBackend:
    """One depth network under the depth contract: its facts at a size, and its torch side."""

    name: str
    summary: str
    torch: TorchParts
    networks: str  # "module:name" of (args, size) -> export.stage.DepthNetworks, for depth.onnx and frame.onnx

    def facts(self, size: int | None = None) -> dict:
        """Its depth facts at a square input size (its own default when None): runtime.core.facts.depth_facts."""
        return F.depth_facts(self.name, size)


def _stage(name: str, summary: str, model: type, inputs: Callable[..., Feeds], **kw) -> Stage:
    """An entry whose core parts are the core's tables under the same name."""
    return Stage(name=name, summary=summary, contract=C.STAGES[name], facts=lambda: F.stage_facts(name), model=model,
                 inputs=inputs, parity_fields=P.FIELDS[name], drift_metrics=D.METRICS[name],
                 drift_bounds=D.BOUNDS[name], bench_feed=getattr(bench_feeds, name),
                 calibration=f"export.variant_feeds:{name}", **kw)


# Export order: upstream graphs first, so int8 calibration of a stage is fed what the fp32 stage before it makes.
# DPT-Hybrid's torch side: the depth stage's (whose exporter dispatches on --depth-backend) and its backend's.
_DPT_HYBRID = TorchParts(build="sharp_ref.dpt_hybrid:build_dpt_hybrid",
                         read_checkpoint="sharp_ref.dpt_loading:read_dpt_hybrid_checkpoint",
                         wrapper="sharp_ref.dpt_hybrid:DepthStage",
                         graph="sharp_ref.bench_torch:depth_graph", export="export.depth:build_dpt")

STAGES: dict[str, Stage] = {s.name: s for s in (
    _stage("depth", "relative inverse depth (DPT-Hybrid, or another backend of DEPTH_BACKENDS)", DepthModel,
           stage_inputs.depth_inputs, torch=replace(_DPT_HYBRID, export="export.depth:build"),
           weights_flags=("depth_weights",)),
    _stage("pose", "EffHandEgoNet3D with SHARP masking, soft-argmax and pinhole lifting", PoseModel,
           stage_inputs.pose_inputs,
           torch=TorchParts(build="sharp_ref.effhandegonet3d:build_effhandegonet3d",
                            read_checkpoint="sharp_ref.checkpoints:read_state_dict",
                            wrapper="sharp_ref.stages:PoseStage",
                            graph="sharp_ref.bench_torch:pose_graph", export="export.pose:build"),
           weights_flags=("pose_weights", "backbone_weights")),
    _stage("action", "Hand3DActionTransformer over a clip of frame vectors", ActionModel,
           stage_inputs.action_inputs,
           torch=TorchParts(build="sharp_ref.action_transformer:build_action_transformer",
                            read_checkpoint="sharp_ref.checkpoints:read_state_dict",
                            wrapper="sharp_ref.stages:ActionStage",
                            graph="sharp_ref.bench_torch:action_graph", export="export.action:build"),
           weights_flags=("action_weights",),
           canary_samples=4),  # a few clips: the action verdict includes argmax agreement
    _stage("detector", "YOLOv7 decoded predictions (optionally NMS in the graph: detector_nms.onnx)", DetectorModel,
           stage_inputs.detector_inputs,
           torch=TorchParts(build="sharp_ref.yolov7:build_yolov7",
                            read_checkpoint="sharp_ref.yolov7_loading:read_detector_checkpoint",
                            wrapper="sharp_ref.yolov7:YOLOv7",  # the deploy model: images -> predictions
                            graph="sharp_ref.bench_torch:detector_graph", export="export.detector:build"),
           weights_flags=("detector_weights",), extra_files=("detector_nms.onnx",)),
    _stage("frame", "depth + mask + pose fused in one graph (sharp-export --frame), any depth backend",
           FusedFrameModel, stage_inputs.frame_inputs,
           torch=TorchParts(build="sharp_ref.effhandegonet3d:build_effhandegonet3d",
                            read_checkpoint="sharp_ref.checkpoints:read_state_dict",
                            wrapper="sharp_ref.stages:FrameStage",
                            graph="sharp_ref.bench_torch:frame_graph", export="export.frame:build"),
           weights_of=("depth", "pose"), in_all=False),
)}

DEPTH_BACKENDS: dict[str, DepthBackend] = {b.name: b for b in (
    DepthBackend(F.DPT_HYBRID, "DPT-Hybrid (MiDaS v3), the paper's; 384x384", _DPT_HYBRID,
                 networks="export.depth:dpt_networks"),
    DepthBackend(F.DEPTH_ANYTHING_V2_SMALL, "Depth Anything V2 Small (DINOv2-S/14 + DPT head); multiples of 14",
                 TorchParts(build="sharp_ref.depth_anything_v2:build_depth_anything_v2",
                            read_checkpoint="sharp_ref.depth_anything_loading:read_depth_anything_checkpoint",
                            wrapper="sharp_ref.depth_anything_v2:DepthAnythingStage",
                            graph="sharp_ref.bench_torch:depth_graph", export="export.depth_anything:build"),
                 networks="export.depth_anything:networks"),
)}

ALL_STAGES: tuple[str, ...] = tuple(name for name, s in STAGES.items() if s.in_all)
WEIGHTS_FLAGS: dict[str, str] = {flag: name for name, s in STAGES.items() for flag in s.weights_flags}  # -> stage


def weights_needed(name: str) -> tuple[str, ...]:
    """The stages whose weights exporting `name` takes (itself, or what a composite graph is built from)."""
    entry = stage(name)
    return entry.weights_of or ((name,) if entry.weights_flags else ())


def stage(name: str) -> Stage:
    """The registry entry of `name`; KeyError naming the stages there are."""
    try:
        return STAGES[name]
    except KeyError:
        raise KeyError(f"unknown stage {name!r}; the stages are {', '.join(STAGES)}") from None


def backend(name: str) -> DepthBackend:
    """The DEPTH_BACKENDS entry of `name`; KeyError naming the backends there are."""
    try:
        return DEPTH_BACKENDS[name]
    except KeyError:
        raise KeyError(f"unknown depth backend {name!r}; choose from {', '.join(DEPTH_BACKENDS)}") from None


def resolve(path: str) -> object:
    """The object an import path "package.module:name" of the registry names (for the torch side)."""
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)
