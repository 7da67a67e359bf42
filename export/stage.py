"""What one stage hands the exporter: a traceable module, inputs to trace and check with, and tolerances."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn

from runtime.contract import StageContract


@dataclass
class ExportStage:
    """One stage ready to export.

    `module.forward` takes the contract's inputs in order and returns its outputs in order. `reference`
    is the oracle the ONNX graph is checked against after writing (by default the module itself in
    eager mode); `tolerances` maps output name -> atol, or (atol, rtol) for outputs whose scale varies:
    each element must meet |onnx - torch| <= atol + rtol * |torch|.
    """

    contract: StageContract
    module: nn.Module
    example_inputs: tuple[torch.Tensor, ...]
    tolerances: dict[str, float | tuple[float, float]]
    weights: str  # sha256 of the checkpoint file(s), or "untrained"
    source: str  # human-readable: which files, or "deterministic initialisation"
    check_inputs: tuple[torch.Tensor, ...] | None = None  # parity sample; defaults to example_inputs
    reference: Callable[..., tuple[torch.Tensor, ...]] | None = None
    extra_facts: dict = field(default_factory=dict)  # merged into the stage facts (e.g. class names)
    filename: str = ""  # defaults to "<stage>.onnx"
    simplify: bool = True

    @property
    def untrained(self) -> bool:
        return self.weights == "untrained"

    @property
    def file_name(self) -> str:
        return self.filename or f"{self.contract.stage}.onnx"
