"""The `depth` stage: DPT-Hybrid on RGB in [0,1] at 384x384 -> relative inverse depth (B,384,384).

The exported copy has its weight standardisation folded into plain conv weights, so the graph holds
ordinary Convs (no training-mode BatchNormalization on constant weights, which some runtimes and
converters refuse). The parity oracle is the unfolded reference, so the check covers the folding too.

`--depth-backend` picks the network from `runtime.stages.DEPTH_BACKENDS` (`export.depth_anything` for
Depth Anything V2 Small).
"""

from __future__ import annotations

import argparse
import copy

import torch

from export.stage import DepthNetworks, ExportStage, float64_twin
from runtime.core.contract import DEPTH
from runtime.core.facts import DEFAULT_DEPTH_BACKEND, DEPTH_INPUT_SIZE, DPT_HYBRID, depth_facts
from runtime.stages import DEPTH_BACKENDS, resolve
from sharp_ref.dpt_hybrid import DepthStage, build_dpt_hybrid, fold_weight_standardisation

SAMPLE_SEED = 0
TRACE_BATCH = 1
CHECK_BATCH = 2  # checked at another batch than traced: proves the batch axis is really dynamic


def sample_images(batch: int, seed: int = SAMPLE_SEED, size: int = DEPTH_INPUT_SIZE) -> torch.Tensor:
    """Deterministic RGB in [0,1] at size x size: smooth gradients plus noise, so every layer sees structure."""
    g = torch.Generator().manual_seed(seed + batch)
    n = size
    ramp = torch.linspace(0, 1, n)
    base = torch.stack([ramp.view(1, n).expand(n, n), ramp.view(n, 1).expand(n, n), torch.full((n, n), 0.5)])
    noise = torch.rand(batch, 3, n, n, generator=g)
    return (0.5 * base + 0.5 * noise).clamp(0, 1)


class PrecomputedReference:
    """The oracle's answer on the check sample, computed once (a full-size forward is costly on CPU)."""

    def __init__(self, module: torch.nn.Module, inputs: tuple[torch.Tensor, ...]) -> None:
        self.module = module
        self.inputs = inputs
        with torch.no_grad():
            self.outputs = module(*inputs)

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) == len(self.inputs) and all(a is b for a, b in zip(inputs, self.inputs)):
            return self.outputs
        with torch.no_grad():
            return self.module(*inputs)


def depth_backend(args: argparse.Namespace) -> tuple[str, int]:
    """(backend, square input size) from --depth-backend / --depth-size; ValueError naming what does not fit."""
    backend = getattr(args, "depth_backend", None) or DEFAULT_DEPTH_BACKEND
    size = getattr(args, "depth_size", None)
    try:
        facts = depth_facts(backend, size)
    except ValueError as e:
        raise ValueError(f"--depth-size {size}: {e}" if size is not None else str(e)) from None
    return backend, int(facts["input_size"][0])


def build(args: argparse.Namespace) -> list[ExportStage]:
    """depth.onnx of the --depth-backend (`runtime.stages.DEPTH_BACKENDS`) at its --depth-size."""
    backend, size = depth_backend(args)
    return resolve(DEPTH_BACKENDS[backend].torch.export)(args, size)


def dpt_networks(args: argparse.Namespace, size: int = DEPTH_INPUT_SIZE) -> DepthNetworks:
    """DPT-Hybrid from args.depth_weights (seeded init when None); the traced copy has its weight
    standardisation folded into plain conv weights, the unfolded reference stays the oracle."""
    weights = getattr(args, "depth_weights", None)
    model, tag = build_dpt_hybrid(weights)
    exported = DepthStage(copy.deepcopy(model)).eval()
    folded = fold_weight_standardisation(exported)
    return DepthNetworks(
        reference=DepthStage(model).eval(), exported=exported, weights=tag,
        source=f"DPT-Hybrid from {weights}" if weights is not None else "deterministic initialisation",
        facts={
            **depth_facts(DPT_HYBRID, size),
            "architecture": "DPT-Hybrid (MiDaS v3.0), Hugging Face Intel/dpt-hybrid-midas layout",
            "output": "relative inverse depth: larger = nearer, affine-invariant, not metric",
            "weight_standardisation": f"folded into {folded} conv weights before export",
            "preprocess": "runtime.core.resize.preprocess_depth: PIL-exact BILINEAR squash, RGB / 255",
        },
        sample=lambda batch, seed: sample_images(batch, seed, size))


def build_dpt(args: argparse.Namespace, size: int = DEPTH_INPUT_SIZE) -> list[ExportStage]:
    """One ExportStage for DPT-Hybrid's depth.onnx; untrained (seeded init) when args.depth_weights is None."""
    nets = dpt_networks(args, size)
    check = (nets.sample(CHECK_BATCH, SAMPLE_SEED),)
    return [
        ExportStage(
            contract=DEPTH,
            module=nets.exported,
            example_inputs=(nets.sample(TRACE_BATCH, SAMPLE_SEED),),
            check_inputs=check,
            weights=nets.weights,
            source=nets.source,
            reference=PrecomputedReference(nets.reference, check),
            reference64=float64_twin(nets.reference),
            extra_facts=nets.facts,
        )
    ]
