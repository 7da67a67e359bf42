"""What CPU this is: model name and the ISA features that change numerics or speed of our kernels.

Integer kernels on x86-64 differ by ISA: without AVX-512 VNNI / AVX-VNNI, onnxruntime's u8s8 GEMM uses
VPMADDUBSW, whose 16-bit pair sums saturate; AMX and AVX512-BF16 decide whether a bf16 engine can run.
Export records these features in the manifest and metadata; the runtime compares them with its own.
"""

from __future__ import annotations

import math
import os
import platform
from functools import lru_cache
from pathlib import Path

# Our name -> the /proc/cpuinfo flag(s) that make it (any one suffices).
FEATURE_FLAGS: dict[str, tuple[str, ...]] = {
    "avx2": ("avx2",),
    "avx512f": ("avx512f",),
    "avx512bw": ("avx512bw",),
    "avx512_vnni": ("avx512_vnni",),
    "avx_vnni": ("avx_vnni",),
    "avx512_bf16": ("avx512_bf16",),
    "amx_bf16": ("amx_bf16",),
    "amx_int8": ("amx_int8",),
    "neon": ("asimd", "neon"),
    "arm_dotprod": ("asimddp",),
}


def _cpuinfo(path: Path = Path("/proc/cpuinfo")) -> tuple[str, set[str]]:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "", set()
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "hardware", "cpu model") and not model:
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
    return model, flags


@lru_cache(maxsize=1)
def cpu_info() -> dict:
    """{"model", "machine", "features": {name: bool}, "integer_dot": "vnni"|"pmaddubsw"|"arm"|"unknown"}."""
    model, flags = _cpuinfo()
    features = {name: any(f in flags for f in wanted) for name, wanted in FEATURE_FLAGS.items()}
    machine = platform.machine().lower()
    if features["avx512_vnni"] or features["avx_vnni"] or features["amx_int8"]:
        dot = "vnni"
    elif machine in ("x86_64", "amd64") and features["avx2"]:
        dot = "pmaddubsw"  # u8 x s8 pairs summed in int16: saturates with full-range 8-bit weights
    elif machine in ("aarch64", "arm64"):
        dot = "arm"
    else:
        dot = "unknown"
    return {"model": model or platform.processor() or "unknown", "machine": machine, "features": features,
            "integer_dot": dot}


def has_bf16() -> bool:
    """True where a bf16 engine has native kernels (AMX or AVX512-BF16)."""
    f = cpu_info()["features"]
    return bool(f["amx_bf16"] or f["avx512_bf16"])


def missing_features(recorded: dict[str, bool]) -> list[str]:
    """Features a file was validated with (recorded True) that this CPU lacks."""
    have = cpu_info()["features"]
    return sorted(k for k, v in recorded.items() if v and not have.get(k, False))


def isa_summary() -> dict[str, bool]:
    """The four ISA facts a benchmark figure depends on: AVX2, AVX-512 (F), VNNI (AVX-512 or AVX), AMX."""
    f = cpu_info()["features"]
    return {"avx2": f["avx2"], "avx512": f["avx512f"], "vnni": bool(f["avx512_vnni"] or f["avx_vnni"]),
            "amx": bool(f["amx_int8"] or f["amx_bf16"])}


# --- threads ---------------------------------------------------------------------------------------
CGROUP_ROOT = Path("/sys/fs/cgroup")


def cgroup_cpu_limit(root: Path = CGROUP_ROOT) -> float | None:
    """CPUs allowed by the cgroup quota (v2 cpu.max or v1 cfs quota/period), or None when unlimited."""
    try:
        quota, period = (root / "cpu.max").read_text().split()[:2]
        if quota != "max" and float(period) > 0:
            return float(quota) / float(period)
        return None
    except (OSError, ValueError):
        pass
    try:
        quota_us = float((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period_us = float((root / "cpu" / "cpu.cfs_period_us").read_text())
        if quota_us > 0 and period_us > 0:
            return quota_us / period_us
    except (OSError, ValueError):
        pass
    return None


def available_cpus(cgroup_root: Path = CGROUP_ROOT) -> int:
    """CPUs this process may actually use: its affinity mask, capped by a cgroup CPU quota (at least 1).

    os.cpu_count() reports the host's cores, which in a container or under taskset oversubscribes.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    limit = cgroup_cpu_limit(cgroup_root)
    if limit is not None:
        cpus = min(cpus, max(1, math.ceil(limit)))
    return max(1, cpus)
