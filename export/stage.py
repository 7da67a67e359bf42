"""What one stage hands the exporter: a traceable module, inputs to trace and check with, and its oracles.

Parity bounds are not listed here: they are derived per output field from fp32 noise at export
(`runtime.core.parity`), by running the oracle in float32 and in float64 on the same inputs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn

from runtime.core.contract import StageContract


@dataclass
class ExportStage:
    """One stage ready to export.

    `module.forward` takes the contract's inputs in order and returns its outputs in order. `reference`
    is the fp32 oracle (by default the module itself in eager mode); `reference64` the same arithmetic in
    float64 (by default a float64 copy of `module`; give it where the oracle is another network, e.g. the
    unfolded or unfused model). The ONNX graph may differ from float64 by a small multiple of the fp32
    oracle's own distance from it, field by field (`runtime.core.parity`).
    """

    contract: StageContract
    module: nn.Module
    example_inputs: tuple[torch.Tensor, ...]
    weights: str  # sha256 of the checkpoint file(s), or "untrained"
    source: str  # human-readable: which files, or "deterministic initialisation"
    check_inputs: tuple[torch.Tensor, ...] | None = None  # parity sample; defaults to example_inputs
    reference: Callable[..., tuple[torch.Tensor, ...]] | None = None
    reference64: Callable[..., tuple[torch.Tensor, ...]] | None = None
    extra_facts: dict = field(default_factory=dict)  # merged into the stage facts (e.g. class names)
    filename: str = ""  # defaults to "<stage>.onnx"
    simplify: bool = True

    @property
    def untrained(self) -> bool:
        return self.weights == "untrained"

    @property
    def file_name(self) -> str:
        return self.filename or f"{self.contract.stage}.onnx"


@dataclass
class DepthNetworks:
    """One depth backend's torch side for an export at one size (`runtime.stages.DEPTH_BACKENDS[...].networks`):
    the reference stage (the oracle), the stage as traced (folded or size-fixed for export), its weights tag
    and source, its facts at this size, and deterministic sample images. depth.onnx and the fused frame.onnx
    are both built from it, so a new backend serves both."""

    reference: nn.Module
    exported: nn.Module
    weights: str
    source: str
    facts: dict
    sample: Callable[[int, int], torch.Tensor]  # (batch, seed) -> RGB in [0,1] at the backend's size


def float64_twin(module: nn.Module) -> Callable[..., tuple[torch.Tensor, ...]]:
    """A float64 copy of `module` that takes the float32 contract inputs (floats cast up, ints kept)."""
    import copy

    twin = copy.deepcopy(module).double().eval()

    def run(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        with torch.no_grad():
            out = twin(*(x.double() if x.is_floating_point() else x for x in inputs))
        return out if isinstance(out, (tuple, list)) else (out,)

    return run
