"""The ONNX I/O contract: the public interface between `export/` and `runtime/`.

Each stage graph has fixed input/output names, dtypes and shapes (symbolic dims are strings) and a set
of metadata keys. Bump CONTRACT_VERSION on any change to a name, shape, meaning or metadata key; the
runtime refuses files whose major version differs from its own.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from runtime.core.facts import (
    CLIP_LENGTH,
    DEPTH_INPUT_SIZE,
    DETECTOR_INPUT_SIZE,
    FRAME_VECTOR_LENGTH,
    H2O_ACTIONS,
    HEATMAP_SIZE,
    NUM_JOINTS,
    POSE_INPUT_SIZE,
)

CONTRACT_VERSION = "1.2"
# 1.1 (additive; 1.0 files are read unchanged, they just lack what 1.1 adds):
# - manifest entries: `parity` (per output field: error vs float64, torch fp32 noise, bound) and `verify`
#   (the NAME.canary.npz file beside the model, its sha256, kind "parity" | "drift", samples, bounds):
#   runtime.verify / sharp-check; a 1.0 entry has no canary and cannot be verified on the device.
# - variants: metadata `sharp.validated_cpu` and `sharp.int8_format` (below), the same fields in the manifest.
# - depth: the input/output size, backend and resize rule are the file's own facts (see DEPTH below).
# 1.2 (additive; 1.1 and 1.0 files are read unchanged):
# - pose and detector facts add "resample" (runtime.core.facts.RESAMPLE_RULES; both "cv2_linear"), the
#   resize their input was made with, as depth facts have since 1.1; a file without it is read as before
#   (its "resize" text, LEGACY_RESAMPLE, else cv2_linear).
# - frame: the fused graph may hold any depth backend; its depth image and map are at that network's size
#   (frame_contract(size); names unchanged), which its facts' "depth" entry records with the backend.
# - pose facts add "soft_argmax": "marginals" (runtime.core.facts.SOFT_ARGMAX): uv comes from 128-value
#   marginal sums that no engine can merge, so every fp32 engine is held to the recorded parity bounds; a
#   pose or frame file without the key is held to the drift bounds for uv/xyz on engines other than onnxruntime.


class RuntimeModelError(Exception):
    """A model folder, file, provider or thread setting the runtime cannot use; the message says which and why."""


Dim = int | str  # an int is fixed, a string is a symbolic (dynamic) dimension


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[Dim, ...]
    dtype: str = "float32"
    doc: str = ""


@dataclass(frozen=True)
class StageContract:
    stage: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    doc: str = ""
    optional_outputs: tuple[TensorSpec, ...] = field(default_factory=tuple)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.outputs)

    def as_dict(self) -> dict:
        def spec(t: TensorSpec) -> dict:
            return {"name": t.name, "shape": list(t.shape), "dtype": t.dtype}

        return {
            "inputs": [spec(t) for t in self.inputs],
            "outputs": [spec(t) for t in self.outputs],
        }


B = "batch"


def rgb_input(name: str, size: int, how: str) -> TensorSpec:
    """A square (B,3,size,size) RGB input in [0,1]: the frame `how` (resized, squashed) to size x size."""
    return TensorSpec(name, (B, 3, size, size), doc=f"RGB in [0,1], the frame {how} to {size}x{size}")


POSE = StageContract(
    stage="pose",
    doc="SHARP-masked EffHandEgoNet3D with in-graph resize, masking, normalisation and pinhole lifting.",
    inputs=(
        rgb_input("image", POSE_INPUT_SIZE, "already resized"),
        TensorSpec("depth", (B, 1, "depth_h", "depth_w"), doc="relative inverse depth at any size"),
        TensorSpec("K", (B, 3, 3), doc="pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] of the original frame"),
        TensorSpec("image_size", (B, 2), doc="(W, H) of the original frame in pixels"),
        TensorSpec("threshold", (1,), doc="keep pixels with depth / per-image max >= threshold"),
    ),
    outputs=(
        TensorSpec("heatmaps", (B, NUM_JOINTS, HEATMAP_SIZE, HEATMAP_SIZE),
                   doc="sigmoid heatmaps, left hand joints first"),
        TensorSpec("handedness", (B, 2, 2), doc="logits (left, right) x (absent, present)"),
        TensorSpec("z", (B, NUM_JOINTS), doc="per-joint camera-space depth in mm"),
        TensorSpec("uv", (B, NUM_JOINTS, 2), doc="soft-argmax joints in original-frame pixels"),
        TensorSpec("xyz", (B, NUM_JOINTS, 3), doc="camera-space joints in mm"),
    ),
)

ACTION = StageContract(
    stage="action",
    doc=f"SHARP Hand3DActionTransformer over one clip of {CLIP_LENGTH} frame vectors.",
    inputs=(TensorSpec("frames", (B, CLIP_LENGTH, FRAME_VECTOR_LENGTH), doc="frame vectors, layout in metadata"),),
    outputs=(TensorSpec("logits", (B, len(H2O_ACTIONS)), doc="action logits, class index = H2O action_label - 1"),),
)

# 1.1: the depth stage's image/depth size is the file's own (depth_contract(size)); 384 for DPT-Hybrid.
def depth_contract(size: int = DEPTH_INPUT_SIZE,
                   doc: str = "DPT-Hybrid (MiDaS v3) relative inverse depth; the graph applies (x - 0.5) / 0.5."
                   ) -> StageContract:
    """The depth stage at a square input size.

    1.1: the size is the file's own (its graph shape and its facts' "input_size"), per backend: 384 for
    DPT-Hybrid (so every 1.0 file fits), a multiple of 14 for Depth Anything V2. Names are unchanged.
    """
    return StageContract(
        stage="depth",
        doc=doc,
        inputs=(rgb_input("image", size, "squashed"),),
        outputs=(TensorSpec("depth", (B, size, size), doc="relative inverse depth (larger = nearer)"),),
    )


DEPTH = depth_contract()

def frame_contract(depth_size: int = DEPTH_INPUT_SIZE) -> StageContract:
    """The fused per-frame graph; 1.2: its depth image and map are at its depth network's own size (the
    fused file's depth facts say which backend at which size); 384 for DPT-Hybrid, so every older file fits."""
    return StageContract(
        stage="frame",
        doc="Fused per-frame graph: depth + SHARP mask + pose in one graph.",
        inputs=(
            rgb_input("image_depth", depth_size, "squashed"),
            rgb_input("image", POSE_INPUT_SIZE, "resized"),
            TensorSpec("K", (B, 3, 3)),
            TensorSpec("image_size", (B, 2)),
            TensorSpec("threshold", (1,)),
        ),
        outputs=POSE.outputs + (TensorSpec("depth", (B, depth_size, depth_size)),),
    )


FRAME = frame_contract()

DETECTOR = StageContract(
    stage="detector",
    doc=f"YOLOv7 decoded pre-NMS predictions on a {DETECTOR_INPUT_SIZE}x{DETECTOR_INPUT_SIZE} letterboxed frame.",
    inputs=(TensorSpec("images", (B, 3, DETECTOR_INPUT_SIZE, DETECTOR_INPUT_SIZE), doc="RGB in [0,1], letterboxed"),),
    outputs=(
        TensorSpec("predictions", (B, "anchors", "5+nc"), doc="xywh (input px), objectness, class scores"),
    ),
)

DETECTOR_NMS = StageContract(
    stage="detector",
    doc="YOLOv7 decoded predictions plus class-aware NMS (onnxruntime NonMaxSuppression) in the graph.",
    inputs=(
        DETECTOR.inputs[0],
        TensorSpec("conf_threshold", (1,), doc="keep detections with objectness x class score > this"),
        TensorSpec("iou_threshold", (1,), doc="suppress same-class boxes whose IoU with a kept one > this"),
    ),
    outputs=(
        DETECTOR.outputs[0],
        TensorSpec("detections", ("detections", 7),
                   doc="[batch index, x1, y1, x2, y2 (input px), score, class], by batch then score descending"),
    ),
)
"""Optional second detector file (`detector_nms.onnx`, `sharp-export --detector-nms`): same stage, NMS inside."""

STAGES: dict[str, StageContract] = {c.stage: c for c in (DEPTH, POSE, ACTION, DETECTOR, FRAME)}

# --- Metadata ----------------------------------------------------------------------------------------
# Every ONNX file carries these keys in metadata_props; values are strings (JSON where structured).
META_STAGE = "sharp.stage"
META_CONTRACT = "sharp.contract_version"
META_WEIGHTS = "sharp.weights"  # sha256 of the source checkpoint, or "untrained"
META_UNTRAINED = "sharp.untrained"  # "true" / "false"
META_FACTS = "sharp.facts"  # JSON: the stage's constants (normalisation, sizes, thresholds, names, layout)
META_VERSIONS = "sharp.versions"  # JSON: torch / onnx / sharp-edge versions used to export
META_IO = "sharp.io"  # JSON: the contract's inputs and outputs
META_PRECISION = "sharp.precision"  # "fp32", "fp16" or "int8" (variants from export.variants)
META_VALIDATED_CPU = "sharp.validated_cpu"  # 1.1: JSON, variants only: the CPU their drift was measured on
META_INT8_FORMAT = "sharp.int8_format"  # 1.1: JSON, int8 only: export.int8_format.Int8Format.describe()
# 1.1: depth facts add "backend" (runtime.core.facts.DEPTH_BACKENDS) and "resample" (RESAMPLE_RULES); without them a
# 1.1: depth file is DPT-Hybrid and its resize rule comes from its exact "resize" text (LEGACY_RESAMPLE).
UNTRAINED = "untrained"
REQUIRED_META = (META_STAGE, META_CONTRACT, META_WEIGHTS, META_UNTRAINED, META_FACTS, META_VERSIONS, META_IO)

MANIFEST_NAME = "manifest.json"


def major(version: str) -> int:
    return int(version.split(".")[0])


def encode(value: object) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


def facts_from_metadata(meta: dict[str, str]) -> dict:
    """A graph's `sharp.facts` from its metadata map ({} when absent or not JSON: the caller's defaults apply)."""
    try:
        facts = json.loads(meta.get(META_FACTS, "{}"))
    except ValueError:
        return {}
    return facts if isinstance(facts, dict) else {}
