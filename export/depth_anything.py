"""The `depth` stage with the Depth Anything V2 Small backend (`sharp-export --depth-backend
depth-anything-v2-small --depth-size N`): RGB in [0,1] at NxN -> relative inverse depth (B,N,N).

Same contract as DPT-Hybrid's depth.onnx (names, meaning, dynamic batch) at the file's own size, which its
facts record with the backend, the ImageNet mean/std the graph applies and the resize rule. The exported
copy holds the position embeddings already resized for N (a constant, not a bicubic Resize in the graph).

Parity: the oracle is a float64 run of the reference (the fixed-size copy is not used for it). torch's own
fp32 error against it is the fp32 noise of this network on this input; the exporter allows the ONNX graph
runtime.core.parity.NOISE_FACTOR times that, relative to the map's range, like every other stage.
"""

from __future__ import annotations

import argparse
import copy

import torch

from export.stage import ExportStage
from runtime.core.contract import depth_contract
from runtime.core.facts import DEFAULT_THRESHOLD_U8, DEPTH_ANYTHING_V2_SMALL, depth_facts
from sharp_ref.depth_anything_v2 import DepthAnythingStage, build_depth_anything_v2, fix_input_size

TRACE_BATCH = 1
CHECK_BATCH = 2  # checked at another batch than traced: proves the batch axis is really dynamic
CONTRACT_DOC = "Depth Anything V2 Small relative inverse depth; the graph applies ImageNet (x - mean) / std."


def sample_images(batch: int, size: int, seed: int = 0) -> torch.Tensor:
    """Deterministic RGB in [0,1] at size x size: smooth gradients plus noise, so every layer sees structure."""
    g = torch.Generator().manual_seed(seed + batch)
    ramp = torch.linspace(0, 1, size)
    base = torch.stack([ramp.view(1, size).expand(size, size), ramp.view(size, 1).expand(size, size),
                        torch.full((size, size), 0.5)])
    return (0.5 * base + 0.5 * torch.rand(batch, 3, size, size, generator=g)).clamp(0, 1)


class Float64Reference:
    """The reference stage in fp32 and float64 on the check sample, computed once (a forward is costly)."""

    def __init__(self, stage: DepthAnythingStage, inputs: tuple[torch.Tensor, ...]) -> None:
        self.inputs = inputs
        with torch.no_grad():
            self.fp32 = stage(*inputs)
            self.fp64 = copy.deepcopy(stage).double()(*(x.double() for x in inputs))
        self.torch_noise = float((self.fp32.double() - self.fp64).abs().max())
        self.map_range = float(self.fp64.max() - self.fp64.min())

    def _check(self, inputs: tuple[torch.Tensor, ...]) -> None:
        if len(inputs) != len(self.inputs) or any(a is not b for a, b in zip(inputs, self.inputs)):
            raise ValueError("the oracle answers only for the check sample it was built with")

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        self._check(inputs)
        return self.fp32

    def float64(self, *inputs: torch.Tensor) -> torch.Tensor:
        self._check(inputs)
        return self.fp64


def build(args: argparse.Namespace, size: int) -> list[ExportStage]:
    """One ExportStage for depth.onnx at size x size; untrained (seeded init) when args.depth_weights is None."""
    weights = getattr(args, "depth_weights", None)
    model, tag = build_depth_anything_v2(weights)
    exported = DepthAnythingStage(copy.deepcopy(model)).eval()
    fix_input_size(exported.model, size)
    check = (sample_images(CHECK_BATCH, size),)
    oracle = Float64Reference(DepthAnythingStage(model).eval(), check)
    return [
        ExportStage(
            contract=depth_contract(size, CONTRACT_DOC),
            module=exported,
            example_inputs=(sample_images(TRACE_BATCH, size),),
            check_inputs=check,
            weights=tag,
            source=f"Depth Anything V2 Small from {weights}" if weights is not None else "deterministic initialisation",
            reference=oracle,
            reference64=oracle.float64,
            extra_facts={
                **depth_facts(DEPTH_ANYTHING_V2_SMALL, size),
                "architecture": "Depth Anything V2 Small (DINOv2-S/14 + DPT head), Hugging Face "
                                "depth-anything/Depth-Anything-V2-Small-hf layout",
                "output": "relative inverse depth: larger = nearer, affine-invariant, not metric",
                "position_embeddings": f"resized bicubically from 37x37 to {size // 14}x{size // 14} before export",
                "parity_oracle": {"reference": "float64 torch", "torch_fp32_max_abs_diff": oracle.torch_noise,
                                  "map_range": oracle.map_range},
                "threshold_note": f"default_threshold {DEFAULT_THRESHOLD_U8}/255 was tuned for DPT-Hybrid; "
                                  "re-tune it for this backend",
            },
        )
    ]
