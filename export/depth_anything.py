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

from export.depth import SAMPLE_SEED, sample_images
from export.stage import DepthNetworks, ExportStage
from runtime.core.contract import depth_contract
from runtime.core.facts import DEFAULT_THRESHOLD_U8, DEPTH_ANYTHING_V2_SMALL, depth_facts
from sharp_ref.depth_anything_v2 import DepthAnythingStage, build_depth_anything_v2, fix_input_size

TRACE_BATCH = 1
CHECK_BATCH = 2  # checked at another batch than traced: proves the batch axis is really dynamic
CONTRACT_DOC = "Depth Anything V2 Small relative inverse depth; the graph applies ImageNet (x - mean) / std."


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


def networks(args: argparse.Namespace, size: int) -> DepthNetworks:
    """Depth Anything V2 Small from args.depth_weights (seeded init when None); the traced copy holds the
    position embeddings resized for `size`, the reference interpolates them as the upstream model does."""
    weights = getattr(args, "depth_weights", None)
    model, tag = build_depth_anything_v2(weights)
    exported = DepthAnythingStage(copy.deepcopy(model)).eval()
    fix_input_size(exported.model, size)
    return DepthNetworks(
        reference=DepthAnythingStage(model).eval(), exported=exported, weights=tag,
        source=f"Depth Anything V2 Small from {weights}" if weights is not None else "deterministic initialisation",
        facts={
            **depth_facts(DEPTH_ANYTHING_V2_SMALL, size),
            "architecture": "Depth Anything V2 Small (DINOv2-S/14 + DPT head), Hugging Face "
                            "depth-anything/Depth-Anything-V2-Small-hf layout",
            "output": "relative inverse depth: larger = nearer, affine-invariant, not metric",
            "position_embeddings": f"resized bicubically from 37x37 to {size // 14}x{size // 14} before export",
            "threshold_note": f"default_threshold {DEFAULT_THRESHOLD_U8}/255 was tuned for DPT-Hybrid; "
                              "re-tune it for this backend",
        },
        sample=lambda batch, seed: sample_images(batch, seed, size))


def build(args: argparse.Namespace, size: int) -> list[ExportStage]:
    """One ExportStage for depth.onnx at size x size; untrained (seeded init) when args.depth_weights is None."""
    nets = networks(args, size)
    check = (nets.sample(CHECK_BATCH, SAMPLE_SEED),)
    oracle = Float64Reference(nets.reference, check)
    return [
        ExportStage(
            contract=depth_contract(size, CONTRACT_DOC),
            module=nets.exported,
            example_inputs=(nets.sample(TRACE_BATCH, SAMPLE_SEED),),
            check_inputs=check,
            weights=nets.weights,
            source=nets.source,
            reference=oracle,
            reference64=oracle.float64,
            extra_facts={
                **nets.facts,
                "parity_oracle": {"reference": "float64 torch", "torch_fp32_max_abs_diff": oracle.torch_noise,
                                  "map_range": oracle.map_range},
            },
        )
    ]
