"""The one place onnxruntime sessions are made: the runtime's engine, export checks, calibration, bench, NMS.

Every caller states only what it needs (threads, spinning, optimisation level, providers); what it leaves
out stays onnxruntime's own default, so a caller that never set an option behaves as before. Logs are
quiet (errors only) everywhere: onnxruntime's warnings about unused initialisers and fallbacks are noise
to a user, and the runtime reports a provider mismatch itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import onnxruntime as ort

QUIET_LOG_LEVEL = 3  # onnxruntime severities: 0 verbose, 1 info, 2 warning, 3 error, 4 fatal
CPU_PROVIDERS: tuple[str, ...] = ("CPUExecutionProvider",)
OPTIMIZATION_LEVELS: dict[str, ort.GraphOptimizationLevel] = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,  # onnxruntime's default
}

Model = bytes | str | Path


def session_options(threads: int | None = None, *, inter_threads: int | None = None,
                    allow_spinning: bool | None = None, denormals_as_zero: bool | None = None,
                    optimization: str | None = None, log_level: int = QUIET_LOG_LEVEL,
                    profile_prefix: str | None = None) -> ort.SessionOptions:
    """onnxruntime session options; None leaves onnxruntime's default.

    `threads` is the intra-op pool; giving it also makes the inter-op pool one thread unless
    `inter_threads` says otherwise (graphs run sequentially, a second pool would only compete).
    `optimization` is a key of OPTIMIZATION_LEVELS; `profile_prefix` turns profiling on, writing there.
    """
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    so = ort.SessionOptions()
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL  # onnxruntime's default, stated
    so.log_severity_level = log_level
    if threads is not None:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1 if inter_threads is None else inter_threads
    elif inter_threads is not None:
        so.inter_op_num_threads = inter_threads
    if allow_spinning is not None:
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    if denormals_as_zero is not None:
        so.add_session_config_entry("session.set_denormal_as_zero", "1" if denormals_as_zero else "0")
    if optimization is not None:
        if optimization not in OPTIMIZATION_LEVELS:
            raise ValueError(f"optimization must be one of {', '.join(OPTIMIZATION_LEVELS)}, got {optimization!r}")
        so.graph_optimization_level = OPTIMIZATION_LEVELS[optimization]
    if profile_prefix is not None:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return so


def ort_session(model: Model, threads: int | None = None, *, providers: Sequence[str] | None = None,
                provider_options: Sequence[dict] | None = None, **options) -> ort.InferenceSession:
    """An InferenceSession on a file path or ModelProto bytes (CPU unless `providers` says otherwise).

    `options` are session_options' keywords (inter_threads, allow_spinning, denormals_as_zero,
    optimization, log_level, profile_prefix).
    """
    so = session_options(threads, **options)
    source = model if isinstance(model, bytes) else str(model)
    kwargs = {} if provider_options is None else {"provider_options": list(provider_options)}
    return ort.InferenceSession(source, so, providers=list(providers or CPU_PROVIDERS), **kwargs)
