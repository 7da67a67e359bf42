"""Trace a stage to ONNX, keep every contract input, simplify, stamp metadata, check, prove parity, and leave
a canary (a few inputs, the reference outputs and the bounds) so the file can be re-checked where it runs."""

from __future__ import annotations

import io
import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper

from export.flops import count_flops
from export.stage import ExportStage, float64_twin
from runtime import package_version
from runtime.core import contract as C
from runtime.core import parity as P
from runtime.core.atomic import atomic_write_bytes
from runtime.core.facts import stage_facts
from runtime.verify import Canary, canary_name, write_canary

OPSET = 17

_ONNX_DTYPES = {"float32": TensorProto.FLOAT, "int64": TensorProto.INT64, "float16": TensorProto.FLOAT16}


class ExportError(Exception):
    """Export failed in a way the user should hear about (parity, checker, I/O)."""


@dataclass
class ExportResult:
    path: Path
    stage: str
    sha256: str
    max_abs_diff: dict[str, float]
    simplified: bool
    simplify_note: str
    untrained: bool
    weights: str
    source: str
    io: dict
    flops: int = 0
    precision: str = "fp32"
    drift: dict | None = None  # a variant's measured drift from fp32 (export.variants.Drift.as_dict)
    parity_fields: dict | None = None  # per field: error vs float64, torch fp32's own noise, bound
    verify: dict | None = None  # the canary file, its sha256 and the bounds sharp-check applies
    variant_fields: dict | None = None  # 1.1: a variant's validated_cpu and int8_format (export.variants)

    def manifest_entry(self) -> dict:
        entry = {
            "file": self.path.name,
            "stage": self.stage,
            "sha256": self.sha256,
            "contract_version": C.CONTRACT_VERSION,
            "weights": self.weights,
            "untrained": self.untrained,
            "source": self.source,
            "simplified": self.simplified,
            "simplify_note": self.simplify_note,
            "parity_max_abs_diff": self.max_abs_diff,
            "flops_per_item": self.flops,
            "io": self.io,
            "precision": self.precision,
        }
        if self.drift is not None:
            entry["drift"] = self.drift
        if self.parity_fields is not None:
            entry["parity"] = self.parity_fields
        if self.verify is not None:
            entry["verify"] = self.verify
        if self.variant_fields:
            entry.update(self.variant_fields)
        return entry


def versions() -> dict[str, str]:
    import onnxruntime

    return {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__,
            "sharp-edge": package_version(), "opset": str(OPSET)}


def _dynamic_axes(contract: C.StageContract) -> dict[str, dict[int, str]]:
    axes: dict[str, dict[int, str]] = {}
    for t in contract.inputs + contract.outputs:
        dyn = {i: d for i, d in enumerate(t.shape) if isinstance(d, str)}
        if dyn:
            axes[t.name] = dyn
    return axes


def trace(stage: ExportStage) -> onnx.ModelProto:
    """torch -> ONNX with the TorchScript exporter (no onnxscript needed), named per the contract."""
    c = stage.contract
    buf = io.BytesIO()
    stage.module.eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            stage.module,
            stage.example_inputs,
            buf,
            dynamo=False,
            opset_version=OPSET,
            input_names=[t.name for t in c.inputs],
            output_names=[t.name for t in c.outputs],
            dynamic_axes=_dynamic_axes(c),
            do_constant_folding=True,
        )
    model = onnx.load_from_string(buf.getvalue())
    restore_inputs(model, c)
    return model


def restore_inputs(model: onnx.ModelProto, contract: C.StageContract) -> None:
    """Put back contract inputs the tracer pruned as unused, in contract order, with contract shapes."""
    present = {i.name: i for i in model.graph.input}
    wanted = []
    for t in contract.inputs:
        if t.name in present:
            wanted.append(present[t.name])
        else:
            wanted.append(helper.make_tensor_value_info(t.name, _ONNX_DTYPES[t.dtype], list(t.shape)))
    others = [i for i in model.graph.input if i.name not in {t.name for t in contract.inputs}]
    del model.graph.input[:]
    model.graph.input.extend(wanted + others)


def simplify(model: onnx.ModelProto, contract: C.StageContract) -> tuple[onnx.ModelProto, bool, str]:
    """onnxsim where it works; on failure keep the traced graph and say so."""
    try:
        import onnxsim

        simplified, ok = onnxsim.simplify(model)
    except Exception as e:  # onnxsim raises plain RuntimeErrors from C++
        return model, False, f"onnxsim failed, unsimplified graph kept: {str(e).splitlines()[0][:200]}"
    if not ok:
        return model, False, "onnxsim could not validate its result, unsimplified graph kept"
    restore_inputs(simplified, contract)
    return simplified, True, "simplified with onnxsim"


def stamp(model: onnx.ModelProto, stage: ExportStage, simplify_note: str, precision: str = "fp32") -> None:
    c = stage.contract
    facts = stage_facts(c.stage)
    facts.update(stage.extra_facts)
    meta = {
        C.META_STAGE: c.stage,
        C.META_CONTRACT: C.CONTRACT_VERSION,
        C.META_WEIGHTS: stage.weights,
        C.META_UNTRAINED: "true" if stage.untrained else "false",
        C.META_FACTS: C.encode(facts),
        C.META_VERSIONS: C.encode(versions()),
        C.META_IO: C.encode(c.as_dict()),
        "sharp.source": stage.source,
        "sharp.simplify": simplify_note,
        C.META_PRECISION: precision,
    }
    del model.metadata_props[:]
    for k, v in meta.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    model.producer_name = "sharp-edge"
    model.doc_string = (
        ("UNTRAINED: deterministic initialisation, outputs are meaningless. " if stage.untrained else "")
        + f"SHARP Edge {c.stage} stage, contract {C.CONTRACT_VERSION}. {c.doc}"
    )


def run_onnx(data: bytes | str | Path, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    from runtime.core.ort_session import ort_session

    sess = ort_session(data)
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, inputs)))


def _numpy(outputs) -> tuple[np.ndarray, ...]:
    outputs = outputs if isinstance(outputs, (tuple, list)) else (outputs,)
    return tuple(o.detach().cpu().numpy() if isinstance(o, torch.Tensor) else np.asarray(o) for o in outputs)


@dataclass
class Parity:
    """The post-export comparison: per-field errors of ONNX vs float64, torch fp32's own noise, the bounds."""

    errors: dict[str, float]
    noise: dict[str, float]
    bounds: dict[str, float]
    max_abs_diff: dict[str, float]  # ONNX vs torch fp32, per output (what earlier manifests recorded)
    torch32: dict[str, np.ndarray]
    inputs: dict[str, np.ndarray]

    @property
    def failures(self) -> list[str]:
        return P.judge(self.errors, self.bounds)

    def record(self) -> dict:
        return {k: {"error": float(f"{self.errors[k]:.4g}"), "torch_fp32_noise": float(f"{self.noise[k]:.4g}"),
                    "bound": float(f"{self.bounds[k]:.4g}")} for k in self.bounds}


def parity(model_bytes: bytes, stage: ExportStage) -> Parity:
    """Run the written graph in onnxruntime, the oracle in torch fp32 and float64, on the same sample.

    Each output field's ONNX error from float64 must be within NOISE_FACTOR times torch fp32's own
    (runtime.core.parity): a bound that scales with the weights, never a fixed number below fp32 noise.
    """
    c = stage.contract
    sample = stage.check_inputs or stage.example_inputs
    ref_fn = stage.reference or stage.module
    with torch.no_grad():
        ref32 = _numpy(ref_fn(*sample))
    ref64 = _numpy((stage.reference64 or float64_twin(stage.module))(*sample))
    inputs = {t.name: x.numpy() for t, x in zip(c.inputs, sample)}
    got = run_onnx(model_bytes, inputs)
    names = [t.name for t in c.outputs]
    t32, r64 = dict(zip(names, ref32)), dict(zip(names, ref64))
    diffs: dict[str, float] = {}
    for name in names:
        g, r = got[name], t32[name]
        if g.shape != r.shape:
            raise ExportError(f"{c.stage}: output {name} has shape {g.shape} in ONNX, {r.shape} in torch")
        d = np.abs(g.astype(np.float64) - r.astype(np.float64))
        diffs[name] = float(d.max()) if d.size else 0.0
    noise, bounds = P.noise_bounds(c.stage, t32, r64)
    return Parity(errors=P.errors(c.stage, got, r64), noise=noise, bounds=bounds, max_abs_diff=diffs,
                  torch32=t32, inputs=inputs)


def fp32_canary(stage: ExportStage, result: Parity) -> Canary:
    """The first item of the parity sample, torch fp32's outputs for it, and bounds relative to those outputs.

    On the target the file is compared with torch fp32, not float64: by the triangle inequality the bound
    is the export's bound plus torch fp32's own noise.
    """
    batched = {t.name for t in stage.contract.inputs if t.shape and t.shape[0] == C.B}
    inputs = {k: (v[:1] if k in batched else v) for k, v in result.inputs.items()}
    refs = {}
    for t in stage.contract.outputs:
        r = result.torch32[t.name]
        if t.shape and t.shape[0] == C.B:
            refs[t.name] = r[:1]
        elif t.name == "detections":  # rows [batch index, ...]: those of item 0
            refs[t.name] = r[r[:, 0] == 0]
        else:
            refs[t.name] = r
    bounds = {k: {"limit": float(f"{result.bounds[k] + result.noise[k]:.4g}"), "kind": "max"} for k in result.bounds}
    return Canary(kind="parity", samples=[(inputs, refs)], bounds=bounds)


def export_stage(stage: ExportStage, out_dir: Path, *, log=print, variant=None) -> ExportResult:
    """The whole path for one stage; raises ExportError (nothing written) if parity fails.

    `variant(model, stage_name, input_names)`, when given, derives a reduced-precision graph from the
    fp32 one that passed parity (an object with .model, .precision, .drift; export.variants.VariantPlan);
    that graph is written instead of the fp32 one, under the same name.
    """
    import hashlib

    c = stage.contract
    if stage.untrained:
        log(f"WARNING: {c.stage}: no weights given, exporting an UNTRAINED model (deterministic init)")
    model = trace(stage)
    note = "simplification disabled"
    simplified = False
    if stage.simplify:
        model, simplified, note = simplify(model, c)
    stamp(model, stage, note)
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as e:
        raise ExportError(f"{c.stage}: onnx.checker rejected the graph: {e}") from None
    names = [i.name for i in model.graph.input]
    if names[: len(c.inputs)] != [t.name for t in c.inputs]:
        raise ExportError(f"{c.stage}: graph inputs {names} do not match the contract")
    data = model.SerializeToString()
    checked = parity(data, stage)
    if checked.failures:
        raise ExportError(
            f"{c.stage}: ONNX output differs from the float64 reference beyond {P.NOISE_FACTOR:g}x torch fp32's "
            "own error (fields: normalised error vs bound): " + ", ".join(checked.failures)
        )
    diffs = checked.max_abs_diff
    flops = count_flops(model)
    precision, drift, variant_fields = "fp32", None, None
    canary = fp32_canary(stage, checked)
    if variant is not None:
        derived = variant(model, c.stage, [i.name for i in model.graph.input])
        model, precision, drift = derived.model, derived.precision, derived.drift
        canary = derived.canary or canary
        stamp(model, stage, note, precision)
        for key, value in getattr(derived, "metadata", {}).items():  # 1.1 keys: validated CPU, int8 format
            model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
        variant_fields = getattr(derived, "manifest", None)
        try:
            onnx.checker.check_model(model, full_check=True)
        except Exception as e:
            raise ExportError(f"{c.stage}: onnx.checker rejected the {precision} graph: {e}") from None
        data = model.SerializeToString()
    path = Path(out_dir) / stage.file_name
    verify = write_canary(Path(out_dir) / canary_name(stage.file_name), canary)
    atomic_write_bytes(path, data)
    shown = "" if precision == "fp32" else f"{precision} variant, fp32 graph's "
    log(f"{c.stage}: wrote {path.name} ({len(data) / 1e6:.1f} MB, {note}); {shown}parity max |diff| "
        + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()))
    return ExportResult(
        path=path, stage=c.stage, sha256=hashlib.sha256(data).hexdigest(), max_abs_diff=diffs,
        simplified=simplified, simplify_note=note, untrained=stage.untrained, weights=stage.weights,
        source=stage.source, io=c.as_dict(), flops=flops, precision=precision, drift=drift,
        parity_fields=checked.record(), verify=verify, variant_fields=variant_fields,
    )


def write_manifest(out_dir: Path, results: list[ExportResult], staging: Path | None = None) -> Path:
    """Merge into DIR/manifest.json so stages exported in separate runs stay listed.

    With `staging` (sharp-export's private folder, where `results` were written) the merged manifest is
    written there, to be moved into DIR with the graphs. Old entries keep only plain file names.
    """
    from runtime.core.validate import MANIFEST_FILE_CAP, plain_file_name, read_text_capped

    path = Path(out_dir) / C.MANIFEST_NAME
    entries: dict[str, dict] = {}
    if path.exists():
        try:
            old = json.loads(read_text_capped(path, MANIFEST_FILE_CAP, "manifest"))
            for e in old.get("files", []):
                try:
                    entries[plain_file_name(e["file"])] = e
                except (ValueError, KeyError, TypeError):
                    print(f"WARNING: {path}: dropped an entry that is not a plain file name: {e!r:.80}", file=sys.stderr)
        except (ValueError, TypeError, AttributeError):
            print(f"WARNING: {path} was unreadable and is rewritten", file=sys.stderr)
            entries = {}
    for r in results:  # by file name: one stage may have several files (detector.onnx, detector_nms.onnx)
        entries[r.path.name] = r.manifest_entry()
    new = {r.path.name for r in results}
    entries = {f: e for f, e in entries.items() if f in new or (Path(out_dir) / f).is_file()}  # forget deleted files
    for e in entries.values():  # a canary deleted by hand: the file can no longer be verified
        canary = str(e.get("verify", {}).get("canary", ""))
        if "verify" in e and not any((Path(d) / canary).is_file() for d in (out_dir, staging) if d and canary):
            del e["verify"]
    path = Path(staging or out_dir) / C.MANIFEST_NAME
    doc = {
        "format": "sharp-edge manifest",
        "contract_version": C.CONTRACT_VERSION,
        "versions": versions(),
        "untrained": any(e.get("untrained") for e in entries.values()),
        "files": sorted(entries.values(), key=lambda e: e["file"]),
    }
    atomic_write_bytes(path, (json.dumps(doc, indent=2) + "\n").encode())
    return path
