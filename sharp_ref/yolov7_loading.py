"""Read official YOLOv7 / YOLOv7-tiny checkpoints without running their code, and build the model.

Official `.pt` files (train.py `last.pt`/`best.pt`, stripped, released, fused) are pickles of the
official `models.yolo.Model`, which `torch.load(weights_only=True)` refuses. `RestrictedUnpickler` maps
exactly the globals those files name to inert stand-ins (a class keeps its BUILD dict, tensors are
rebuilt from the zip's raw storages, numpy only as far as `best_fitness` needs), refuses every other
global, and never calls anything from the file. The state dict is then walked out of the stand-in
module tree in `state_dict()` order. The variant (tiny or full), form (training IDetect or deploy
Detect), fused or not and `nc` are read from the keys themselves, so plain state dicts load too.
"""

from __future__ import annotations

import io
import pickle
import re
import zipfile
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sharp_ref.checkpoints import CheckpointError, load_into, read_state_dict, sha256_file, unwrap_state_dict
from sharp_ref.yolov7 import HEAD_ROW, YOLOv7, build_yolov7

# --- What official files may name --------------------------------------------------------------------
# Module classes of the official yolov7 / yolov7-tiny cfgs (training, deploy, fused) and torch's own.
MODULE_CLASSES: frozenset[tuple[str, str]] = frozenset({
    ("models.yolo", "Model"), ("models.yolo", "Detect"), ("models.yolo", "IDetect"),
    ("models.common", "Conv"), ("models.common", "Concat"), ("models.common", "MP"), ("models.common", "SP"),
    ("models.common", "SPPCSPC"), ("models.common", "RepConv"),
    ("models.common", "ImplicitA"), ("models.common", "ImplicitM"),
    ("torch.nn.modules.container", "Sequential"), ("torch.nn.modules.container", "ModuleList"),
    ("torch.nn.modules.conv", "Conv2d"), ("torch.nn.modules.batchnorm", "BatchNorm2d"),
    ("torch.nn.modules.pooling", "MaxPool2d"), ("torch.nn.modules.upsampling", "Upsample"),
    ("torch.nn.modules.activation", "LeakyReLU"), ("torch.nn.modules.activation", "SiLU"),
})
STORAGE_DTYPES: dict[str, np.dtype] = {
    "HalfStorage": np.dtype("<f2"), "FloatStorage": np.dtype("<f4"), "LongStorage": np.dtype("<i8"),
}
NUMPY_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray")
_NUMPY_KINDS = set("biuf?")  # plain numeric dtypes only; object arrays would carry pickles


class PickledModule:
    """Inert stand-in for a pickled module: its class name and the dict pickle's BUILD gave it."""

    qualname = "?"
    state: dict = {}  # replaced per instance by BUILD; NEWOBJ does not call __init__

    def __init__(self, *args: object) -> None:
        self.state = {}

    def __setstate__(self, state: object) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots) form
            state = state[0] or {}
        if not isinstance(state, dict):
            raise CheckpointError(f"pickled {self.qualname} has a state of type {type(state).__name__}")
        self.state = state

    def __repr__(self) -> str:
        return f"<pickled {self.qualname}>"


class PickledBoundMethod:
    """What `getattr(module, 'fuseforward')` in a fused file stands for; never looked up."""

    def __init__(self, owner: object, name: object) -> None:
        self.owner, self.name = owner, name


class _StorageType:
    def __init__(self, name: str) -> None:
        self.name, self.dtype = name, STORAGE_DTYPES[name]


class _NumpyDType:
    """numpy.dtype(...) as pickled: only numeric kinds become a real dtype."""

    def __init__(self, spec: object, align: object = False, copy: object = False) -> None:
        if not isinstance(spec, str) or not spec or spec[0] not in _NUMPY_KINDS:
            raise CheckpointError(f"refused: pickled numpy dtype {spec!r} is not a plain numeric type")
        self.spec, self.order = spec, "<"

    def __setstate__(self, state: object) -> None:
        if isinstance(state, tuple) and len(state) > 1 and state[1] in ("<", ">", "|", "="):
            self.order = state[1]

    def real(self) -> np.dtype:
        return np.dtype((self.order if self.order in "<>" else "") + self.spec)


class _NumpyArrayMarker:
    """Stands for `numpy.ndarray` as the first argument of `_reconstruct`."""


class PickledArray:
    """numpy `_reconstruct` + BUILD: rebuilt from raw bytes, numeric dtypes only."""

    value: np.ndarray | None = None

    def __init__(self, *args: object) -> None:
        self.value: np.ndarray | None = None

    def __setstate__(self, state: object) -> None:
        if not (isinstance(state, tuple) and len(state) == 5):
            raise CheckpointError("refused: malformed pickled numpy array")
        _, shape, dtype, _, raw = state
        if not isinstance(dtype, _NumpyDType) or not isinstance(raw, (bytes, bytearray)):
            raise CheckpointError("refused: pickled numpy array is not plain numeric data")
        self.value = np.frombuffer(bytes(raw), dtype=dtype.real()).reshape(shape).copy()


def _reconstruct(subtype: object, shape: object, dtype: object) -> PickledArray:
    if subtype is not _NumpyArrayMarker:
        raise CheckpointError("refused: numpy _reconstruct of something other than ndarray")
    return PickledArray()


def _codecs_encode(text: object, encoding: object = "utf-8") -> bytes:
    """How protocol-2 pickles under Python 3 carry bytes; only latin-1 text is accepted."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise CheckpointError("refused: _codecs.encode used for something other than latin-1 bytes")
    return text.encode("latin-1")


def _make_set(items: object = ()) -> set:
    return set(items)  # type: ignore[arg-type]


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickle `data.pkl` of a torch zip, allowing only the globals official YOLOv7 files name."""

    def __init__(self, data: bytes, read_record, path: str) -> None:
        super().__init__(io.BytesIO(data))
        self._read_record = read_record
        self._path = path
        self._storages: dict[str, torch.Tensor] = {}
        self._stubs: dict[str, type] = {}

    def find_class(self, module: str, name: str):  # noqa: D102 - pickle API
        if (module, name) in MODULE_CLASSES:
            qual = f"{module}.{name}"
            if qual not in self._stubs:
                self._stubs[qual] = type(name, (PickledModule,), {"qualname": qual})
            return self._stubs[qual]
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return self._rebuild_tensor
        if module == "torch._utils" and name == "_rebuild_parameter":
            return self._rebuild_parameter
        if module == "torch" and name in STORAGE_DTYPES:
            return _StorageType(name)
        if module == "collections" and name == "OrderedDict":
            return OrderedDict
        if module in ("__builtin__", "builtins") and name == "set":
            return _make_set
        if module in ("__builtin__", "builtins") and name == "getattr":
            return PickledBoundMethod
        if module in NUMPY_MODULES and name == "_reconstruct":
            return _reconstruct
        if module == "numpy" and name == "ndarray":
            return _NumpyArrayMarker
        if module == "numpy" and name == "dtype":
            return _NumpyDType
        if module == "_codecs" and name == "encode":
            return _codecs_encode
        raise CheckpointError(
            f"{self._path}: refused: the pickle names the global {module}.{name}, which no official "
            "YOLOv7 / YOLOv7-tiny checkpoint contains (other cfgs such as yolov7x/w6/e6 are not supported). "
            "Nothing from the file was run."
        )

    def persistent_load(self, pid: object) -> torch.Tensor:  # noqa: D102 - pickle API
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise CheckpointError(f"{self._path}: refused: unexpected persistent id {pid!r:.80}")
        _, stype, key, _location, numel = pid
        if not isinstance(stype, _StorageType) or not isinstance(key, str) or not isinstance(numel, int):
            raise CheckpointError(f"{self._path}: refused: malformed tensor storage record")
        if key not in self._storages:
            raw = self._read_record(key)
            if len(raw) != numel * stype.dtype.itemsize:
                raise CheckpointError(
                    f"{self._path}: storage {key} holds {len(raw)} bytes, expected {numel} x {stype.dtype.itemsize}")
            self._storages[key] = torch.from_numpy(np.frombuffer(raw, dtype=stype.dtype).astype(stype.dtype.newbyteorder("=")))
        return self._storages[key]

    def _rebuild_tensor(self, storage: object, offset: object, size: object, stride: object, *_rest: object) -> torch.Tensor:
        if not isinstance(storage, torch.Tensor) or not isinstance(offset, int):
            raise CheckpointError(f"{self._path}: refused: malformed tensor record")
        size, stride = tuple(size), tuple(stride)  # type: ignore[arg-type]
        if len(size) != len(stride) or any(not isinstance(v, int) or v < 0 for v in size + stride) or offset < 0:
            raise CheckpointError(f"{self._path}: malformed tensor shape {size} / stride {stride}")
        extent = offset + sum((n - 1) * s for n, s in zip(size, stride)) if all(size) else offset
        if all(size) and extent >= storage.numel() or offset > storage.numel():
            raise CheckpointError(f"{self._path}: a tensor runs past the end of its storage")
        return torch.as_strided(storage, size, stride, offset).clone()

    @staticmethod
    def _rebuild_parameter(data: object, *_rest: object) -> torch.Tensor:
        if not isinstance(data, torch.Tensor):
            raise CheckpointError("refused: a pickled parameter without tensor data")
        return data


def read_official_pickle(path: str | Path) -> object:
    """Unpickle a torch zip checkpoint with `RestrictedUnpickler`; returns stand-ins and plain values."""
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise CheckpointError(f"{path}: not a torch zip checkpoint ({e})") from None
    with zf:
        pkls = [n for n in zf.namelist() if n.endswith("/data.pkl")]
        if len(pkls) != 1:
            raise CheckpointError(f"{path}: expected one <stem>/data.pkl in the torch zip, found {len(pkls)}")
        prefix = pkls[0][: -len("data.pkl")]
        names = set(zf.namelist())
        if f"{prefix}byteorder" in names and zf.read(f"{prefix}byteorder").strip() not in (b"little", b""):
            raise CheckpointError(f"{path}: big-endian checkpoints are not supported")

        def read_record(key: str) -> bytes:
            name = f"{prefix}data/{key}"
            if name not in names:
                raise CheckpointError(f"{path}: tensor storage {name} is missing from the zip")
            return zf.read(name)

        try:
            return RestrictedUnpickler(zf.read(pkls[0]), read_record, str(path)).load()
        except CheckpointError:
            raise
        except Exception as e:  # truncated or corrupt pickles raise many types
            raise CheckpointError(f"{path}: cannot be unpickled ({type(e).__name__}: {e})") from None


def module_state_dict(module: PickledModule, prefix: str = "") -> dict[str, torch.Tensor]:
    """`state_dict()` of a pickled module tree: parameters, persistent buffers, then children."""
    st = module.state
    out: dict[str, torch.Tensor] = {}
    for name, p in (st.get("_parameters") or {}).items():
        if p is not None:
            out[prefix + name] = p
    skip = st.get("_non_persistent_buffers_set") or set()
    for name, b in (st.get("_buffers") or {}).items():
        if b is not None and name not in skip:
            out[prefix + name] = b
    for name, child in (st.get("_modules") or {}).items():
        if child is None:
            continue
        if not isinstance(child, PickledModule):
            raise CheckpointError(f"submodule {prefix}{name} is a {type(child).__name__}, not a module")
        out.update(module_state_dict(child, f"{prefix}{name}."))
    return out


# --- What a checkpoint holds ---------------------------------------------------------------------------
@dataclass
class DetectorCheckpoint:
    """A YOLOv7 checkpoint's weights and what they are, as read from the file."""

    state_dict: dict[str, torch.Tensor]
    variant: str  # "yolov7" or "yolov7-tiny"
    form: str  # "training" (IDetect) or "deploy" (Detect)
    fused: bool
    nc: int
    names: list[str] | None
    dtype: torch.dtype  # of the stored float weights
    origin: str  # which entry of the file the weights came from
    path: Path | None = None

    @property
    def sha256(self) -> str:
        return sha256_file(self.path) if self.path is not None else "unknown"


_HEAD_KEY = re.compile(r"^model\.(\d+)\.m\.0\.weight$")


def describe_state_dict(sd: Mapping[str, torch.Tensor], source: str = "state dict") -> tuple[str, str, bool, int]:
    """(variant, form, fused, nc) from the keys: head row 77 = tiny, 105 = yolov7; `ia.*` = training."""
    heads = [int(m.group(1)) for k in sd if (m := _HEAD_KEY.match(k))]
    by_row = {row: v for v, row in HEAD_ROW.items()}
    if len(heads) != 1 or heads[0] not in by_row:
        raise CheckpointError(
            f"{source}: not a YOLOv7 or YOLOv7-tiny state dict (detection head expected at model.77 or "
            f"model.105, found {sorted(heads) or 'none'})")
    row = heads[0]
    variant = by_row[row]
    form = "training" if f"model.{row}.ia.0.implicit" in sd else "deploy"
    fused = not any(".bn." in k or ".rbr_dense." in k for k in sd)
    rows3 = sd[f"model.{row}.m.0.weight"].shape[0]
    if rows3 % 3 or rows3 // 3 < 6:
        raise CheckpointError(f"{source}: head has {rows3} output rows, not 3 x (nc + 5)")
    return variant, form, fused, rows3 // 3 - 5


def _names(value: object, nc: int) -> list[str] | None:
    if isinstance(value, Mapping):
        value = [value[k] for k in sorted(value)]
    if isinstance(value, (list, tuple)) and len(value) == nc and all(isinstance(n, str) for n in value):
        return list(value)
    return None


def _head_class(attrs: dict) -> str | None:
    """Class name of the last row of a pickled Model, if there is one."""
    seq = (attrs.get("_modules") or {}).get("model")
    rows = list((seq.state.get("_modules") or {}).values()) if isinstance(seq, PickledModule) else []
    return rows[-1].qualname if rows and isinstance(rows[-1], PickledModule) else None


def read_detector_checkpoint(path: str | Path) -> DetectorCheckpoint:
    """Read an official `.pt` (any form), a plain state dict (.pt/.pth/.safetensors) or a train.py dict."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file ({'a folder' if path.is_dir() else 'a device, FIFO or socket'}); "
                              "give the checkpoint file itself")
    attrs: dict = {}
    origin = "state dict"
    if path.suffix != ".safetensors" and zipfile.is_zipfile(path):
        obj = read_official_pickle(path)
        if isinstance(obj, Mapping) and ("model" in obj or "ema" in obj):
            ema = obj.get("ema")
            pick, origin = (ema, "ema") if ema is not None else (obj.get("model"), "model")
        else:
            pick = obj
        if isinstance(pick, PickledModule):
            if pick.qualname != "models.yolo.Model":
                raise CheckpointError(f"{path}: the checkpoint's model is a {pick.qualname}, not models.yolo.Model")
            attrs = pick.state
            sd = module_state_dict(pick)
            origin = f"pickled models.yolo.Model ({origin})"
        else:
            sd = unwrap_state_dict(pick, path)
    else:
        sd = read_state_dict(path)
    variant, form, fused, nc = describe_state_dict(sd, str(path))
    head_class = _head_class(attrs)
    if head_class is not None and head_class != ("models.yolo.IDetect" if form == "training" else "models.yolo.Detect"):
        raise CheckpointError(f"{path}: the head is a {head_class} but its keys are those of the {form} form")
    yaml = attrs.get("yaml") if isinstance(attrs.get("yaml"), Mapping) else {}
    declared = attrs.get("nc", yaml.get("nc"))
    if declared is not None and declared != nc:
        raise CheckpointError(f"{path}: the model says nc={declared} but its head has {nc} classes")
    floats = [v.dtype for v in sd.values() if v.is_floating_point()]
    return DetectorCheckpoint(
        state_dict=sd, variant=variant, form=form, fused=fused, nc=nc, names=_names(attrs.get("names"), nc),
        dtype=floats[0] if floats else torch.float32, origin=origin, path=path,
    )


def model_from_checkpoint(ckpt: DetectorCheckpoint, dtype: torch.dtype = torch.float32) -> YOLOv7:
    """Build the matching architecture, load the weights strictly (anchors from the file), eval mode.

    fp16 weights are cast to `dtype` exactly as stored, as the official CPU path does.
    """
    head = HEAD_ROW[ckpt.variant]
    anchors = ckpt.state_dict.get(f"model.{head}.anchor_grid")
    if anchors is None:
        raise CheckpointError(f"{ckpt.path}: model.{head}.anchor_grid is missing")
    model = build_yolov7(ckpt.variant, ckpt.nc, ckpt.form, anchors_px=anchors.float().reshape(3, 3, 2),
                         names=ckpt.names, seed=None)
    if ckpt.fused:
        model.fuse()
    sd = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in ckpt.state_dict.items()}
    load_into(model, sd, str(ckpt.path or "state dict"))
    return model.to(dtype).eval()
