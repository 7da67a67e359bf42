"""The tests' side of runtime.core.parity: judge outputs against a float64 run with bounds from fp32 noise,
and show each field's margin in the test output (run pytest with -s or -rA to see it)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from runtime.core import parity as P


def judge_against_float64(stage: str, got: Mapping[str, np.ndarray], torch32: Mapping[str, np.ndarray],
                          ref64: Mapping[str, np.ndarray], factor: float = P.NOISE_FACTOR) -> list[str]:
    """Fields of `got` beyond `factor` x torch fp32's own error from float64; prints every margin."""
    noise, bounds = P.noise_bounds(stage, torch32, ref64, factor)
    errs = P.errors(stage, got, ref64)
    for k in bounds:
        print(f"[parity] {stage}.{k}: error {errs[k]:.3g}, torch fp32 noise {noise[k]:.3g}, bound {bounds[k]:.3g}, "
              f"margin x{bounds[k] / max(errs[k], 1e-300):.3g}")
    return P.judge(errs, bounds)
