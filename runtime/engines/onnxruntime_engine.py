"""onnxruntime: the default engine; providers cpu, cuda and tensorrt, asserted after the session is built.

onnxruntime silently falls back to CPU when a GPU provider cannot load, so the providers a session
actually runs are compared with the ones asked for and a mismatch is an error. It computes in the file's
own precision (fp32, fp16 or int8 QDQ), so it takes no precision hint.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import onnxruntime as ort

from runtime.core.ort_session import ort_session
from runtime.core.ort_session import session_options as core_session_options
from runtime.engines.base import EngineOptions, OpenedModel
from runtime.session import RuntimeModelError

NAME = "onnxruntime"
PROVIDERS: dict[str, str] = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
# What each choice may use for nodes its main provider does not take (never instead of it).
HELPERS: dict[str, tuple[str, ...]] = {
    "cpu": (),
    "cuda": ("CPUExecutionProvider",),
    "tensorrt": ("CUDAExecutionProvider", "CPUExecutionProvider"),
}
DEVICES = {"cpu": "CPU", "cuda": "CUDA GPU", "tensorrt": "TensorRT GPU"}

# Measured with the four pipeline sessions in one process (BENCHMARKS.md, "Threads and spinning"): with
# spinning off a frame is ~20% faster (spinning workers keep the cores busy after a session's run, while
# the next session of the frame needs them); flushing denormals made no measurable difference, so the
# numerics stay exactly the export's.
ALLOW_SPINNING = False
DENORMALS_AS_ZERO = False


def provider_list(choice: str) -> list[str]:
    """The onnxruntime provider list for `choice` (cpu, cuda, tensorrt); errors if this build lacks it."""
    if choice not in PROVIDERS:
        raise RuntimeModelError(f"unknown provider {choice!r} for onnxruntime; choose from {', '.join(PROVIDERS)}")
    main = PROVIDERS[choice]
    available = ort.get_available_providers()
    if main not in available:
        hint = " (install onnxruntime-gpu built for your CUDA version)" if choice != "cpu" else ""
        raise RuntimeModelError(
            f"provider {choice} ({main}) is not available in this onnxruntime {ort.__version__} build; "
            f"available: {', '.join(available)}{hint}"
        )
    return [main, *(p for p in HELPERS[choice] if p in available)]


def session_settings(threads: int, allow_spinning: bool | None = None,
                     denormals_as_zero: bool | None = None) -> dict:
    """The runtime's keywords for runtime.core.ort_session (defaults: the measured choice above)."""
    if threads < 1:
        raise RuntimeModelError(f"--threads must be at least 1, got {threads}")
    return {"threads": threads,
            "allow_spinning": ALLOW_SPINNING if allow_spinning is None else allow_spinning,
            "denormals_as_zero": DENORMALS_AS_ZERO if denormals_as_zero is None else denormals_as_zero}


def session_options(threads: int, allow_spinning: bool | None = None,
                    denormals_as_zero: bool | None = None) -> ort.SessionOptions:
    """The runtime's session options (one inter-op thread, quiet logs), made by runtime.core.ort_session."""
    return core_session_options(**session_settings(threads, allow_spinning, denormals_as_zero))


def check(choice: str, options: EngineOptions) -> None:
    """Cheap checks before any file is read: the provider exists in this build, no precision hint."""
    provider_list(choice)
    if options.precision_hint is not None:
        raise RuntimeModelError(
            f"--precision-hint is for --provider openvino only; onnxruntime ({choice}) computes in the file's "
            "own precision (export an fp16 or int8 variant instead)"
        )


def describe_engine(choice: str, file_precision: str) -> dict:
    return {"name": NAME, "version": ort.__version__, "device": DEVICES[choice],
            "inference_precision": file_precision, "cache": None}


def open_model(path: Path, choice: str, threads: int, options: EngineOptions, sha256: str,
               models_dir: Path) -> OpenedModel:
    """An InferenceSession on the asked providers, or RuntimeModelError (never a silent CPU fall back)."""
    check(choice, options)
    providers = provider_list(choice)
    try:
        with warnings.catch_warnings():  # an unusable provider is reported below, as an error
            warnings.simplefilter("ignore")
            sess = ort_session(path, providers=providers, **session_settings(threads))
    except RuntimeModelError:
        raise
    except Exception as e:  # onnxruntime raises several private exception types
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise RuntimeModelError(f"{path.name}: onnxruntime cannot load it with {choice}: {first}") from None
    active = sess.get_providers()
    if not active or active[0] != providers[0]:
        raise RuntimeModelError(
            f"{path.name}: asked for {providers[0]} but onnxruntime is running {', '.join(active) or 'nothing'}; "
            "refusing to fall back silently (check the GPU driver and CUDA/TensorRT libraries)"
        )
    meta = dict(sess.get_modelmeta().custom_metadata_map)
    from runtime.core import contract as C

    return OpenedModel(session=sess, metadata=meta, providers=list(active),
                       engine=describe_engine(choice, meta.get(C.META_PRECISION, "fp32")))
