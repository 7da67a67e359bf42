"""Compare the CPU (and onnxruntime) a variant file was validated on with the ones sharp-run runs on.

An fp16 or int8 file records (contract 1.1, `sharp.validated_cpu`) the ISA features of the CPU its
drift from fp32 was measured on and the onnxruntime version that measured it, and an int8 file its
number format (`sharp.int8_format`). Where this CPU lacks one of those features, or onnxruntime's
minor version differs, the recorded drift was not measured here: sharp-run says so in one line on
stderr and in summary.json, and says whether the file's int8 format depends on the missing feature (a
saturation-free format gives the same integer sums on every CPU; u8s8 with 8-bit weights clips on CPUs
without VNNI). Files without the key (contract 1.0, fp32 files) are not judged.
"""

from __future__ import annotations

import json

import onnxruntime as ort

from runtime.core import contract as C
from runtime.core import cpu


def _recorded(metadata: dict[str, str], entry: dict, meta_key: str, entry_key: str) -> dict | None:
    raw = metadata.get(meta_key)
    if raw is not None:
        try:
            value = json.loads(raw)
        except ValueError:
            return None
        return value if isinstance(value, dict) else None
    value = entry.get(entry_key)
    return value if isinstance(value, dict) else None


def _minor(version: str) -> str:
    return ".".join(str(version).split(".")[:2])


def file_check(name: str, metadata: dict[str, str], entry: dict, runtime_version: str = ort.__version__) -> dict | None:
    """{file, precision, validated_on, missing, onnxruntime, onnxruntime_differs, int8_format, saturation_free}
    for a file that records its CPU, else None."""
    validated = _recorded(metadata, entry, C.META_VALIDATED_CPU, "validated_cpu")
    if validated is None or not isinstance(validated.get("features"), dict):
        return None
    fmt = _recorded(metadata, entry, C.META_INT8_FORMAT, "int8_format")
    recorded_ort = validated.get("onnxruntime")
    return {
        "file": name,
        "precision": metadata.get(C.META_PRECISION, "fp32"),
        "validated_on": str(validated.get("model", "unknown")),
        "missing": cpu.missing_features({str(k): bool(v) for k, v in validated["features"].items()}),
        "onnxruntime": recorded_ort,
        "onnxruntime_differs": recorded_ort is not None and _minor(recorded_ort) != _minor(runtime_version),
        "int8_format": fmt.get("name") if fmt else None,
        "saturation_free": bool(fmt.get("saturation_free")) if fmt else None,
    }


def warning_line(checks: list[dict], runtime_version: str = ort.__version__) -> str | None:
    """One line about every file validated with a feature this CPU lacks or another onnxruntime; else None."""
    short = [c for c in checks if c["missing"] or c["onnxruntime_differs"]]
    if not short:
        return None
    files = ", ".join(c["file"] + (f" (int8 {c['int8_format']})" if c["int8_format"] else "") for c in short)
    missing = sorted({f for c in short for f in c["missing"]})
    versions = sorted({c["onnxruntime"] for c in short if c["onnxruntime_differs"]})
    what = []
    if missing:
        what.append(f"on a CPU with {', '.join(missing)}, which this CPU ({cpu.cpu_info()['model']}) lacks")
    if versions:
        what.append(f"with onnxruntime {', '.join(versions)} (this is {runtime_version})")
    risky = [c["file"] for c in short if c["missing"] and c["int8_format"] and not c["saturation_free"]]
    if risky:
        why = (f"{', '.join(risky)} use an int8 format whose sums saturate without VNNI, so results may drift "
               "beyond the export's bounds: re-export on this CPU (the default format is exact everywhere) or "
               "use fp32 files")
    elif versions:
        why = ("onnxruntime's fused int8 kernels change between versions (the action stage measured 0.06 and "
               "0.16 logits from fp32 with 1.32 and 1.31); sharp-check MODELS measures the drift here")
    else:
        why = ("their int8 sums are exact on every CPU and fp16 differs only in rounding, so results should "
               "stay within the recorded drift; sharp-check MODELS measures it here")
    return f"{files} validated {' and '.join(what)}: {why}"


def cpu_check(sessions: dict) -> dict:
    """summary.json's `cpu_check`: this CPU, each recording file's verdict and the warning line (or None)."""
    checks = [c for c in (file_check(s.path.name, s.metadata, s.manifest_entry) for s in sessions.values()) if c]
    info = cpu.cpu_info()
    return {"cpu": info["model"], "features": info["features"], "onnxruntime": ort.__version__, "files": checks,
            "warning": warning_line(checks)}
