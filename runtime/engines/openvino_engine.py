"""OpenVINO on Intel CPUs: the same ONNX files, fp32 by default, bf16 where the CPU has AMX or AVX512-BF16.

Optional (`pip install 'sharp-edge[openvino]'`); imported only when `--provider openvino` is asked for.
OpenVINO picks bf16 by itself on AMX CPUs unless told otherwise, so the precision is always set
explicitly (f32 unless `--precision-hint bf16`) and read back from the compiled model, as are the
execution devices: what was asked is what runs, or the start is an error. Compiled models are cached
per file sha256 and settings (`runtime.engines.cache`); a second start imports the blob instead of
compiling. The ONNX metadata is read from the file itself (`runtime.engines.onnx_metadata`), so a model
loaded from the cache is still checked against the file's stage, contract and I/O.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from runtime.engines.base import PRECISION_HINTS, EngineOptions, IOInfo, OpenedModel
from runtime.engines.cache import cache_folder, cache_state, cpu_tag
from runtime.engines.onnx_metadata import OnnxMetadataError, read_metadata
from runtime.session import RuntimeModelError

NAME = "openvino"
DEVICE = "CPU"
INSTALL_HINT = "pip install 'sharp-edge[openvino]'"
PRECISION_NAMES = {"f32": "fp32", "bf16": "bf16"}  # OpenVINO's element type -> the runtime's precision words


def _ov():
    try:
        import openvino
    except ImportError:
        raise RuntimeModelError(f"provider openvino needs the openvino package ({INSTALL_HINT})") from None
    return openvino


_CORE = None


def core():
    """One ov.Core per process (it owns the plugins and their thread pools)."""
    global _CORE
    if _CORE is None:
        _CORE = _ov().Core()
    return _CORE


def version() -> str:
    return _ov().__version__.split("-")[0]


def bf16_refusal() -> str | None:
    """Why bf16 cannot run here, or None where it can (runtime.core.cpu.has_bf16: AMX or AVX512-BF16)."""
    from runtime.core.cpu import cpu_info, has_bf16

    if has_bf16():
        return None
    return (f"--precision-hint bf16 needs a CPU with AMX or AVX512-BF16; this CPU ({cpu_info()['model']}) has "
            "neither, so bf16 would be emulated or fall back: use --precision-hint f32")


def check(choice: str, options: EngineOptions) -> None:
    """Cheap checks: the package, a known hint, bf16 only where the CPU has it, OpenVINO sees a CPU."""
    hint = options.precision_hint or "f32"
    if hint not in PRECISION_HINTS:
        raise RuntimeModelError(f"unknown --precision-hint {hint!r}; choose from {', '.join(PRECISION_HINTS)}")
    if hint == "bf16" and (why := bf16_refusal()):
        raise RuntimeModelError(why)
    devices = core().available_devices
    if DEVICE not in devices:
        raise RuntimeModelError(f"OpenVINO {version()} sees no CPU device (available: {', '.join(devices) or 'none'})")


def _shape(partial, names: list | None) -> list:
    """OpenVINO's partial shape as onnxruntime shows it: fixed dims as ints, dynamic ones by the contract's name."""
    dims = []
    for k, d in enumerate(partial):
        if d.is_static:
            dims.append(d.get_length())
        else:
            name = names[k] if names and k < len(names) and isinstance(names[k], str) else None
            dims.append(name)
    return dims


def _io(ports, declared: dict[str, list]) -> list[IOInfo]:
    return [IOInfo(p.get_any_name(), _shape(p.get_partial_shape(), declared.get(p.get_any_name())))
            for p in ports]


def _declared_shapes(metadata: dict[str, str]) -> dict[str, list]:
    """name -> shape from the file's `sharp.io` (symbolic dims by name), for inputs and outputs alike."""
    from runtime.core import contract as C

    try:
        io = json.loads(metadata.get(C.META_IO, "{}"))
        return {t["name"]: list(t["shape"]) for key in ("inputs", "outputs") for t in io.get(key, [])}
    except (ValueError, TypeError, KeyError):
        return {}


class OpenVINOSession:
    """A compiled model behind onnxruntime's session interface: get_inputs(), get_outputs(), run(names, feeds)."""

    def __init__(self, compiled, metadata: dict[str, str]) -> None:
        declared = _declared_shapes(metadata)
        self.compiled = compiled
        self._inputs = _io(compiled.inputs, declared)
        self._outputs = _io(compiled.outputs, declared)
        self._request = compiled.create_infer_request()

    def get_inputs(self) -> list[IOInfo]:
        return list(self._inputs)

    def get_outputs(self) -> list[IOInfo]:
        return list(self._outputs)

    def run(self, output_names: list[str] | None, input_feed: dict, run_options=None) -> list[np.ndarray]:
        known = {i.name for i in self._inputs}
        unknown = [k for k in input_feed if k not in known]
        missing = [k for k in known if k not in input_feed]
        if unknown or missing:
            raise ValueError(f"feeds do not match the model's inputs (unknown {unknown}, missing {missing})")
        # inputs are read in place (the call is synchronous); outputs come back as fresh copies
        result = self._request.infer({k: np.ascontiguousarray(v) for k, v in input_feed.items()}, share_inputs=True)
        names = output_names or [o.name for o in self._outputs]
        return [result[n] for n in names]


def settings(hint: str, threads: int) -> dict[str, object]:
    """What a compiled blob depends on besides the file; also names its cache folder."""
    return {"device": DEVICE.lower(), "precision": hint, "threads": f"t{threads}", "openvino": f"ov{version()}",
            "cpu": cpu_tag()}


def open_model(path: Path, choice: str, threads: int, options: EngineOptions, sha256: str,
               models_dir: Path) -> OpenedModel:
    """Compile (or import from the cache) `path` for the CPU at the asked precision; RuntimeModelError if not."""
    if threads < 1:
        raise RuntimeModelError(f"--threads must be at least 1, got {threads}")
    check(choice, options)
    hint = options.precision_hint or "f32"
    try:
        metadata = read_metadata(path)
    except (OnnxMetadataError, OSError) as e:
        raise RuntimeModelError(f"{path.name}: not a readable ONNX file ({e})") from None
    folder = cache_folder(models_dir, options.cache_dir, NAME, sha256, settings(hint, threads))
    config: dict[str, object] = {"INFERENCE_PRECISION_HINT": hint, "INFERENCE_NUM_THREADS": threads,
                                 "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1}
    if folder.path is not None:
        config["CACHE_DIR"] = str(folder.path)
    before = folder.snapshot()
    try:
        compiled = core().compile_model(str(path), DEVICE, config)
    except Exception as e:  # OpenVINO raises RuntimeError with multi-line native messages
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise RuntimeModelError(f"{path.name}: OpenVINO cannot compile it for {DEVICE}: {first}") from None
    after = folder.snapshot()
    devices = list(compiled.get_property("EXECUTION_DEVICES"))
    used = compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()
    if devices != [DEVICE] or used != hint:
        raise RuntimeModelError(
            f"{path.name}: asked OpenVINO for {DEVICE} {hint} but the compiled model runs on "
            f"{', '.join(devices) or 'nothing'} in {used}; refusing to fall back silently"
        )
    try:
        loaded = bool(compiled.get_property("LOADED_FROM_CACHE"))
    except Exception:  # older releases lack the property: judge by the folder alone
        loaded = None
    engine = {"name": NAME, "version": version(), "device": core().get_property(DEVICE, "FULL_DEVICE_NAME"),
              "inference_precision": PRECISION_NAMES[used], "threads": threads,
              "cache": cache_state(folder, before, after, loaded)}
    return OpenedModel(session=OpenVINOSession(compiled, metadata), metadata=metadata,
                       providers=[f"OpenVINO {DEVICE} ({used})"], engine=engine)
