"""On-device verification: re-run each model file's canary on this machine's provider and judge it.

Export checks numerics once, on the exporting CPU. The same file can be wrong elsewhere (an int8 kernel
that saturates without VNNI, a GPU provider, an altered file whose manifest hash was updated), so every
exported file carries a canary: a few inputs, the reference outputs for them, and the bounds the file
must meet (fp32 parity bounds from `runtime.core.parity` for fp32 files, the variant's drift bounds from
`runtime.core.drift` for fp16/int8). The canary file is listed, with its sha256, in the file's manifest entry.
Stored as a NumPy .npz read with allow_pickle=False: numbers only, nothing that can run code.
"""

from __future__ import annotations

import hashlib
import io
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.core import drift as D
from runtime.core import parity as P
from runtime.core.atomic import atomic_write_bytes
from runtime.core.validate import ValidationError, plain_file_name

CANARY_SUFFIX = ".canary.npz"
KINDS = ("parity", "drift")
VERIFY_MODES = ("auto", "always", "never")


class VerificationError(Exception):
    """A canary is missing, unreadable, or the file fails it: the message names the file, metric and bound."""


@dataclass
class Canary:
    """kind "parity" (fields of runtime.core.parity, bound = max) or "drift" (metrics of runtime.core.drift)."""

    kind: str
    samples: list[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]  # (inputs, reference outputs)
    bounds: dict[str, dict]  # metric -> {"limit": x, "kind": "max" | "min"}


def canary_name(onnx_file: str) -> str:
    """`pose.onnx` -> `pose.canary.npz`."""
    return Path(onnx_file).stem + CANARY_SUFFIX


def encode_canary(canary: Canary) -> bytes:
    arrays: dict[str, np.ndarray] = {}
    for i, (inputs, refs) in enumerate(canary.samples):
        arrays.update({f"{i}/in/{k}": np.asarray(v) for k, v in inputs.items()})
        arrays.update({f"{i}/ref/{k}": np.asarray(v) for k, v in refs.items()})
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def write_canary(path: Path, canary: Canary) -> dict:
    """Write the canary atomically; returns the manifest's `verify` record for the model file."""
    data = encode_canary(canary)
    atomic_write_bytes(Path(path), data)
    return {"canary": Path(path).name, "canary_sha256": hashlib.sha256(data).hexdigest(), "kind": canary.kind,
            "samples": len(canary.samples), "bounds": canary.bounds}


def _plain_name(name: object, models_dir: Path) -> Path:
    """The canary's path: a plain file name (runtime.core.validate's rule for manifest names) ending in the suffix."""
    try:
        plain_file_name(name)
    except ValidationError:
        ok = False
    else:
        ok = str(name).endswith(CANARY_SUFFIX)
    if not ok:
        raise VerificationError(f"canary name {name!r} in the manifest is not a plain *{CANARY_SUFFIX} file name")
    return Path(models_dir) / str(name)


def read_canary(models_dir: Path, record: dict) -> Canary:
    """The canary a manifest `verify` record names, checked against its sha256; raises VerificationError."""
    path = _plain_name(record.get("canary"), models_dir)
    kind = record.get("kind")
    if kind not in KINDS or not isinstance(record.get("bounds"), dict):
        raise VerificationError(f"{path.name}: the manifest's verify record is malformed (kind {kind!r})")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise VerificationError(f"{path.name}: cannot read the canary ({e.strerror}); re-export the folder") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != record.get("canary_sha256"):
        raise VerificationError(f"{path.name}: sha256 {digest[:12]}... does not match the manifest; "
                                "the canary was changed after export")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError) as e:
        raise VerificationError(f"{path.name}: not a readable canary ({str(e)[:120]})") from None
    n = int(record.get("samples", 0))
    samples = []
    for i in range(n):
        ins = {k.split("/", 2)[2]: v for k, v in arrays.items() if k.startswith(f"{i}/in/")}
        refs = {k.split("/", 2)[2]: v for k, v in arrays.items() if k.startswith(f"{i}/ref/")}
        if not ins or not refs:
            raise VerificationError(f"{path.name}: sample {i} is missing from the canary")
        samples.append((ins, refs))
    try:
        D.bounds_from_record(record["bounds"])
    except (KeyError, TypeError, ValueError):
        raise VerificationError(f"{path.name}: the manifest's bounds are malformed") from None
    return Canary(kind=kind, samples=samples, bounds=record["bounds"])


def canary_metrics(stage: str, kind: str, refs: Sequence[dict], gots: Sequence[dict]) -> dict[str, float]:
    """The metrics the bounds name: parity fields (worst over samples), the stage's drift metrics, or both
    ("engine")."""
    if kind in ("parity", "engine"):
        per = [P.errors(stage, g, r) for g, r in zip(gots, refs)]
        values = {k: max(p[k] for p in per) for k in per[0]} if per else {}
        if kind == "parity":
            return values
        return {**values, **D.METRICS[stage](list(refs), list(gots))}
    if stage not in D.METRICS:
        raise VerificationError(f"no drift metrics are defined for stage {stage!r}")
    return D.METRICS[stage](list(refs), list(gots))


@dataclass
class FileCheck:
    """The verdict on one model file: one row per bounded metric."""

    file: str
    stage: str
    precision: str
    provider: str
    kind: str = ""
    rows: list[dict] = field(default_factory=list)  # {"metric", "value", "bound", "kind", "ok"}
    seconds: float = 0.0
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and bool(self.rows) and all(r["ok"] for r in self.rows)

    def failures(self) -> list[str]:
        if self.error:
            return [self.error]
        return [f"{r['metric']} = {r['value']:.4g} (bound {'>=' if r['kind'] == 'min' else '<='} {r['bound']:.4g})"
                for r in self.rows if not r["ok"]]

    def as_dict(self) -> dict:
        return {"file": self.file, "stage": self.stage, "precision": self.precision, "provider": self.provider,
                "kind": self.kind, "passed": self.ok, "seconds": round(self.seconds, 3), "error": self.error,
                "metrics": [{**r, "value": float(f"{r['value']:.6g}")} for r in self.rows]}


JUDGES = ("recorded", "engine", "drift")


def judged_bounds(stage: str, kind: str, bounds: tuple[D.Bound, ...], judge: str) -> tuple[str, tuple[D.Bound, ...]]:
    """(kind, bounds) an fp32 file's parity canary is judged by on an engine other than the exporter's.

    "recorded": as exported. "drift": the engine computes the fp32 file in reduced precision (OpenVINO
    bf16), so it is judged like a variant, by the stage's drift metrics and bounds (runtime.core.drift.BOUNDS)
    against the canary's fp32 reference outputs. "engine": another fp32 engine (OpenVINO f32) on a pose or
    frame file older than contract 1.2: the recorded parity bounds, except for the fields its whole-heatmap
    reduction makes (runtime.core.parity.REDUCTION_FIELDS), which are judged by their drift bounds (see
    there); a file whose pose facts say "soft_argmax": "marginals" (1.2) is "recorded" on every fp32 engine
    (runtime.session.StageSession.judge).
    """
    if judge not in JUDGES:
        raise ValueError(f"unknown judge {judge!r}; choose from {', '.join(JUDGES)}")
    if kind != "parity" or judge == "recorded":
        return kind, bounds
    if stage not in D.BOUNDS:
        raise VerificationError(f"no drift bounds are defined for stage {stage!r}")
    if judge == "drift":
        return "drift", D.BOUNDS[stage]
    swapped = {P.REDUCTION_FIELDS[b.metric] for b in bounds if b.metric in P.REDUCTION_FIELDS}
    kept = tuple(b for b in bounds if b.metric not in P.REDUCTION_FIELDS)
    return "engine", kept + tuple(b for b in D.BOUNDS[stage] if b.metric in swapped)


def check_file(run: Callable[[dict], dict], entry: dict, models_dir: Path, provider: str,
               judge: str = "recorded") -> FileCheck:
    """Run one file's canary through `run` (feeds -> outputs) and judge it against its bounds
    (`judge`: the recorded ones, or those of another engine, see judged_bounds)."""
    check = FileCheck(file=str(entry.get("file")), stage=str(entry.get("stage")),
                      precision=str(entry.get("precision", "fp32")), provider=provider)
    record = entry.get("verify")
    if not isinstance(record, dict):
        check.error = (f"{check.file} has no canary (exported by an older sharp-export); re-export it to verify "
                       "it on this machine")
        return check
    try:
        canary = read_canary(models_dir, record)
        kind, bounds = judged_bounds(check.stage, canary.kind, D.bounds_from_record(canary.bounds), judge)
        check.kind = kind
        start = time.perf_counter()
        gots = [run(dict(inputs)) for inputs, _ in canary.samples]
        check.seconds = time.perf_counter() - start
        values = canary_metrics(check.stage, kind, [r for _, r in canary.samples], gots)
    except VerificationError as e:
        check.error = str(e)
        return check
    except Exception as e:  # onnxruntime raises several private types on a bad feed
        check.error = f"{check.file}: running the canary failed: {str(e).strip().splitlines()[0][:200]}"
        return check
    for bound in bounds:
        value = float(values.get(bound.metric, float("nan")))
        check.rows.append({"metric": bound.metric, "value": value, "bound": bound.limit, "kind": bound.kind,
                           "ok": bound.holds(value)})
    return check


def needs_verification(mode: str, precision: str, provider: str) -> bool:
    """--verify auto: reduced-precision files or engines, and every provider but onnxruntime's cpu (the engine
    the export was checked with; OpenVINO counts as another engine); always / never as said."""
    if mode not in VERIFY_MODES:
        raise ValueError(f"unknown verify mode {mode!r}; choose from {', '.join(VERIFY_MODES)}")
    if mode == "never":
        return False
    return mode == "always" or precision != "fp32" or provider != "cpu"


def format_table(checks: Sequence[FileCheck]) -> str:
    """One line per metric: file, precision, provider, metric, value, bound, pass/FAIL."""
    head = ("file", "precision", "provider", "metric", "value", "bound", "result")
    rows = [head]
    for c in checks:
        if c.error is not None:
            rows.append((c.file, c.precision, c.provider, "-", "-", "-", f"FAIL: {c.error}"))
        for r in c.rows:
            rows.append((c.file, c.precision, c.provider, r["metric"], f"{r['value']:.4g}",
                         f"{'>=' if r['kind'] == 'min' else '<='} {r['bound']:.4g}", "pass" if r["ok"] else "FAIL"))
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(head) - 1)]
    return "\n".join("  ".join(str(v).ljust(w) for v, w in zip(r[:-1], widths)) + "  " + str(r[-1]) for r in rows)


def failure_message(check: FileCheck) -> str:
    """The one line sharp-run stops with."""
    return (f"on-device verification failed for {check.file} ({check.precision}, provider {check.provider}): "
            + "; ".join(check.failures())
            + ". Re-export it on this kind of CPU, use the fp32 files, or pass --verify never to run anyway")
