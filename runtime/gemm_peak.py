"""This machine's fp32 GEMM peak, measured with onnxruntime's own MatMul kernel.

`sharp-bench` puts every stage's achieved GFLOP/s beside this figure. The one-node MatMul model is
encoded as protobuf bytes by hand (`runtime.core.onnx_bytes`), so the runtime needs no `onnx` package.
"""

from __future__ import annotations

import time

import numpy as np

from runtime.core.onnx_bytes import FLOAT, model, node, value_info
from runtime.core.ort_session import ort_session


def matmul_model(n: int, opset: int = 17) -> bytes:
    """ModelProto bytes for Y = A @ B with A, B of shape (n, n)."""
    return model([node("MatMul", ("A", "B"), ("Y",))], "gemm_peak",
                 [value_info("A", FLOAT, (n, n)), value_info("B", FLOAT, (n, n))], [value_info("Y", FLOAT, (n, n))],
                 opset=opset)


def _one_size(threads: int, n: int, repeats: int, providers: list[str] | None) -> list[float]:
    sess = ort_session(matmul_model(n), threads, providers=providers)
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    sess.run(None, {"A": a, "B": b})  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(None, {"A": a, "B": b})
        times.append(time.perf_counter() - t)
    return times


SIZES = (1024, 2048, 3072, 4096)


def measure_gemm_peak(threads: int, sizes: tuple[int, ...] = SIZES, repeats: int = 5,
                      providers: list[str] | None = None) -> dict:
    """fp32 GEMM throughput in GFLOP/s with `threads` intra-op threads: the best over a sweep of square
    sizes (MLAS's speed depends on the shape, and a peak should not be an unlucky size)."""
    per_size = {}
    for n in sizes:
        times = _one_size(threads, n, repeats, providers)
        per_size[n] = (2.0 * n**3 / min(times) / 1e9, 2.0 * n**3 / float(np.median(times)) / 1e9)
    best_n = max(per_size, key=lambda n: per_size[n][0])
    return {"n": best_n, "threads": threads, "gflops_best": per_size[best_n][0],
            "gflops_median": per_size[best_n][1],
            "per_size_gflops_best": {str(n): v[0] for n, v in per_size.items()},
            "kernel": "onnxruntime MatMul (MLAS), square fp32, best over sizes"}
