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


def _declared_shapes(metadata: dict[str, str], key: str) -> dict[str, list]:
    """name -> shape of the file's `sharp.io` inputs or outputs (symbolic dims by name); {} where unreadable."""
    from runtime.core import contract as C

    try:
        io = json.loads(metadata.get(C.META_IO, "{}"))
        return {t["name"]: list(t["shape"]) for t in io.get(key, [])}
    except (ValueError, TypeError, KeyError, AttributeError):
        return {}


STATIC_MAX_BYTES = 64 * 2**20  # files up to this size are compiled at batch 1 (see batch_one_shapes)


def batch_one_shapes(declared_inputs: dict[str, list]) -> dict[str, list[int]] | None:
    """Every input at batch 1 where the batch is its only symbolic dim (depth, action, detector, frame), else
    None: the pose graph takes a depth map of any size, so it stays dynamic.

    OpenVINO runs a static-shape model faster: the 0.3 ms action graph by 10-20% (no shape inference or
    kernel choice per call), the big graphs by 1-4% (BENCHMARKS.md). But a reshaped model is compiled from
    memory, so a warm start must read the ONNX file and OpenVINO must hash the whole graph to find its
    cached blob: the 485 MB depth file took 2.8 s instead of 1.0 s to open and stayed at 1.3 GB resident
    instead of 0.84 GB. So only files up to STATIC_MAX_BYTES (action, yolov7-tiny) are compiled static."""
    shapes = {}
    for name, dims in declared_inputs.items():
        if not dims or any(isinstance(d, str) for d in dims[1:]) or not isinstance(dims[0], (str, int)):
            return None
        shapes[name] = [1 if isinstance(dims[0], str) else dims[0], *dims[1:]]
    return shapes or None


class OpenVINOSession:
    """A compiled model behind onnxruntime's session interface: get_inputs(), get_outputs(), run(names, feeds).

    A model compiled at batch 1 (`static`, see batch_one_shapes) serves batch-1 calls; the first
    call at another shape the file takes compiles the file as it is (dynamic, through the cache) in its place,
    once. A shape the file itself does not take is a ValueError, as onnxruntime's is an error."""

    def __init__(self, compiled, inputs: list[IOInfo], outputs: list[IOInfo],
                 static: dict[str, list[int]] | None = None, compile_dynamic=None) -> None:
        self._inputs, self._outputs = inputs, outputs
        self._names = {i.name for i in inputs}
        # the file's own input shapes: what any call may feed, whichever compile serves it
        self._accepts = {i.name: (_ov().PartialShape([d if isinstance(d, int) else -1 for d in i.shape]), i.shape)
                         for i in inputs}
        self._compile_dynamic = compile_dynamic
        self.record: dict | None = None  # the engine record that reports `shapes`; kept true when they change
        self._use(compiled, static)

    def _use(self, compiled, static: dict[str, list[int]] | None) -> None:
        """Run `compiled` from now on; a static model's input tensors keep their memory, so their arrays are held."""
        request = compiled.create_infer_request()
        self.compiled, self._request = compiled, request
        self._out_index = {o.get_any_name(): k for k, o in enumerate(compiled.outputs)}
        self._views = {n: request.get_tensor(n).data for n in static} if static else None

    def get_inputs(self) -> list[IOInfo]:
        return list(self._inputs)

    def get_outputs(self) -> list[IOInfo]:
        return list(self._outputs)

    @property
    def shapes(self) -> str:
        """What the next call runs on: `static batch 1` or `dynamic`."""
        return "static batch 1" if self._views is not None else "dynamic"

    def _check_shapes(self, feeds: dict[str, np.ndarray]) -> None:
        for name, value in feeds.items():
            accepts, declared = self._accepts[name]
            if not accepts.compatible(_ov().PartialShape(list(value.shape))):
                raise ValueError(f"input {name!r} has shape {list(value.shape)}; the model takes {declared}")

    def run(self, output_names: list[str] | None, input_feed: dict, run_options=None) -> list[np.ndarray]:
        if input_feed.keys() != self._names:
            unknown = [k for k in input_feed if k not in self._names]
            missing = [k for k in self._names if k not in input_feed]
            raise ValueError(f"feeds do not match the model's inputs (unknown {unknown}, missing {missing})")
        names = output_names or [o.name for o in self._outputs]
        if any(n not in self._out_index for n in names):
            raise ValueError(f"unknown outputs {[n for n in names if n not in self._out_index]}; the model has "
                             f"{[o.name for o in self._outputs]}")
        feeds = {k: np.asarray(v) for k, v in input_feed.items()}
        views = self._views
        other_batch = views is not None and any(v.shape != views[k].shape for k, v in feeds.items())
        if views is None or other_batch:
            self._check_shapes(feeds)
        if other_batch:
            self._use(self._compile_dynamic(), None)  # another batch: the file as it is, from now on
            views = None
            if self.record is not None:
                self.record["shapes"] = self.shapes
        # copied into the request's own tensors: cheaper per call than infer(dict), which matters on small graphs
        for name, value in feeds.items():
            if views is not None:
                target = views[name]
            else:
                tensor = self._request.get_tensor(name)
                if tuple(tensor.shape) != value.shape:
                    tensor.shape = value.shape
                target = tensor.data
            if value.dtype != target.dtype:
                raise ValueError(f"input {name!r} is {value.dtype}, the model takes {target.dtype}")
            target[...] = value
        self._request.infer()
        return [self._request.get_output_tensor(self._out_index[n]).data.copy() for n in names]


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

    def compile_from(source):
        """`source` (the file's path, or its model reshaped) compiled and checked, through OpenVINO's own cache."""
        return _checked(path, _compile_step(path, lambda: core().compile_model(source, DEVICE, config)), hint)

    declared_inputs = _declared_shapes(metadata, "inputs")
    declared = {**declared_inputs, **_declared_shapes(metadata, "outputs")}
    static = batch_one_shapes(declared_inputs)
    reshaped = _batch_one_model(path, static, declared) if static and path.stat().st_size <= STATIC_MAX_BYTES else None
    if reshaped is not None:
        model, inputs, outputs = reshaped
        compiled = compile_from(model)
        del model, reshaped
    else:
        static, compiled = None, compile_from(str(path))
        inputs, outputs = _io(compiled.inputs, declared), _io(compiled.outputs, declared)
    try:
        loaded = bool(compiled.get_property("LOADED_FROM_CACHE"))
    except Exception:  # older releases lack the property: judge by the folder alone
        loaded = None
    after = folder.snapshot()
    used = compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()
    session = OpenVINOSession(compiled, inputs, outputs, static, lambda: compile_from(str(path)))
    engine = {"name": NAME, "version": version(), "device": core().get_property(DEVICE, "FULL_DEVICE_NAME"),
              "inference_precision": PRECISION_NAMES[used], "threads": threads, "shapes": session.shapes,
              "cache": cache_state(folder, before, after, loaded)}
    session.record = engine
    return OpenedModel(session=session, metadata=metadata, providers=[f"OpenVINO {DEVICE} ({used})"], engine=engine)


def _batch_one_model(path: Path, static: dict[str, list[int]], declared: dict[str, list]):
    """(model reshaped to `static`, the file's inputs, outputs), or None where its inputs are not the ones its
    metadata names or do not take those shapes: the dynamic compile's I/O then meets the stage contract's
    check and its message."""
    model = _compile_step(path, lambda: core().read_model(str(path)))
    if {p.get_any_name() for p in model.inputs} != set(static):
        return None
    inputs, outputs = _io(model.inputs, declared), _io(model.outputs, declared)
    try:
        model.reshape(static)
    except Exception:
        return None
    return model, inputs, outputs


def _compile_step(path: Path, step):
    """Run one OpenVINO call on `path`; its native multi-line errors become one RuntimeModelError line."""
    try:
        return step()
    except Exception as e:  # OpenVINO raises RuntimeError with multi-line native messages
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise RuntimeModelError(f"{path.name}: OpenVINO cannot compile it for {DEVICE}: {first}") from None


def _checked(path: Path, compiled, hint: str):
    """`compiled`, if it runs where and how it was asked; no silent fallback."""
    devices = list(compiled.get_property("EXECUTION_DEVICES"))
    used = compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()
    if devices != [DEVICE] or used != hint:
        raise RuntimeModelError(
            f"{path.name}: asked OpenVINO for {DEVICE} {hint} but the compiled model runs on "
            f"{', '.join(devices) or 'nothing'} in {used}; refusing to fall back silently"
        )
    return compiled
