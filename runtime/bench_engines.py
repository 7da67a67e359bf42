"""`sharp-bench --providers cpu,openvino,openvino-bf16`: every stage under each engine and precision, side by side.

All the sessions of one stage are open at once and timed round-robin on the same inputs, the order
rotating every round, so load from other processes on a shared machine falls on every column alike.
Each column gets its median, its ratio to onnxruntime CPU fp32 (the baseline the export was checked
with), its fraction of the fp32 GEMM peak onnxruntime measured in the same run, and of its own engine's
GEMM peak at its precision (a bf16 column can pass 100% of the fp32 one), and how far its outputs are
from the baseline's: fp32 parity fields and the drift metrics of runtime.core.drift.
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.core import drift as D
from runtime.core import parity as P
from runtime.engines import (
    BASELINE,
    EngineOptions,
    check_choice,
    open_model,
    parse_label,
)
from runtime.gemm_peak import SIZES, matmul_model
from runtime.session import RuntimeModelError, open_stage

COLOURS = [(200, 120, 40), (40, 160, 60), (60, 60, 200), (160, 60, 160), (30, 150, 200), (120, 120, 120)]


@dataclass(frozen=True)
class Column:
    label: str  # cpu, openvino, openvino-bf16 ...
    choice: str
    options: EngineOptions


def columns(text: str, cache_dir: Path | None = None) -> list[Column]:
    """Parse `--providers`; the onnxruntime CPU baseline is added first when it is not named."""
    labels = [x.strip() for x in text.split(",") if x.strip()]
    if BASELINE not in labels:
        labels.insert(0, BASELINE)
    if len(set(labels)) != len(labels):
        raise RuntimeModelError(f"--providers names a column twice: {text}")
    cols = []
    for label in labels:
        choice, options = parse_label(label, cache_dir)
        check_choice(choice, options)  # unknown providers, a missing extra, bf16 without AMX: refused up front
        cols.append(Column(label, choice, options))
    return cols


def engine_gemm_peak(col: Column, threads: int, sizes: tuple[int, ...], repeats: int = 5) -> dict:
    """Square fp32-in/fp32-out MatMul through the column's engine at its precision: GFLOP/s, best over sizes."""
    tmp = Path(tempfile.mkdtemp(prefix="sharp-gemm-"))
    try:
        per_size = {}
        rng = np.random.default_rng(0)
        for n in sizes:
            path = tmp / f"gemm{n}.onnx"
            path.write_bytes(matmul_model(n))
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            session = open_model(path, col.choice, threads, EngineOptions(col.options.precision_hint, tmp), digest,
                                 tmp).session
            a, b = (rng.standard_normal((n, n), dtype=np.float32) for _ in range(2))
            session.run(None, {"A": a, "B": b})
            best = min(_timed(session.run, None, {"A": a, "B": b}) for _ in range(repeats))
            per_size[n] = 2.0 * n**3 / best / 1e9
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n_best = max(per_size, key=per_size.get)
    return {"n": n_best, "gflops_best": per_size[n_best], "per_size_gflops_best": {str(k): v for k, v in per_size.items()},
            "precision": col.options.precision_hint or "f32"}


def _timed(fn, *args) -> float:
    t = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t


def _engine_brief(engine: dict) -> dict:
    from runtime.bench import engine_brief

    brief = engine_brief(engine)
    cache = engine.get("cache")
    if cache:
        brief["cache"] = cache.get("state")
    return brief


def bench_stage_side_by_side(models_dir: Path, name: str, manifest, cols: list[Column], threads: int,
                             args: argparse.Namespace, fp32_peak: float, engine_peaks: dict) -> list[dict]:
    from runtime.bench import sample_feeds, summarise

    sessions = {c.label: open_stage(models_dir, name, manifest, c.choice, threads, options=c.options) for c in cols}
    try:
        base = sessions[BASELINE]
        feeds = sample_feeds(base, args.batch)
        reference = base.run(feeds)
        for sess in sessions.values():  # at least one untimed call: an engine may compile for these shapes on it
            for _ in range(max(args.warmup, 1)):
                sess.session.run(None, feeds)
        times: dict[str, list[float]] = {c.label: [] for c in cols}
        start, r = time.perf_counter(), 0
        while r < args.runs or time.perf_counter() - start < args.min_seconds:
            for c in cols[r % len(cols):] + cols[:r % len(cols)]:
                times[c.label].append(1000.0 * _timed(sessions[c.label].session.run, None, feeds))
            r += 1
        base_median = float(np.median(times[BASELINE]))
        rows = []
        for c in cols:
            sess = sessions[c.label]
            row = {"stage": name, "provider": c.label, "file": sess.path.name, "batch": args.batch,
                   **summarise(times[c.label], args.batch), "engine": _engine_brief(sess.engine),
                   "precision": sess.metadata.get("sharp.precision", "fp32"), "untrained": sess.untrained,
                   "providers": sess.providers, "speedup_vs_cpu_fp32": None}
            row["speedup_vs_cpu_fp32"] = base_median / row["median_ms"]
            flops = sess.manifest_entry.get("flops_per_item")
            if flops:
                row["gflops_per_item"] = flops / 1e9
                row["achieved_gflops"] = flops * args.batch / (row["median_ms"] / 1000.0) / 1e9
                row["fraction_of_gemm_peak"] = row["achieved_gflops"] / fp32_peak
                row["fraction_of_engine_gemm_peak"] = row["achieved_gflops"] / engine_peaks[c.label]["gflops_best"]
            if c.label != BASELINE:
                got = sess.run(feeds)
                row["vs_cpu_fp32"] = {**P.errors(name, got, reference),
                                      **(D.METRICS[name]([reference], [got]) if name in D.METRICS else {})}
            rows.append(row)
            print(format_side_row(row), file=sys.stderr)
        return rows
    finally:
        sessions.clear()


def format_side_row(row: dict) -> str:
    s = f"{row['stage']:>9} {row['provider']:>14}: median {row['median_ms']:8.1f} ms  min {row['min_ms']:8.1f}" \
        f"  x{row['speedup_vs_cpu_fp32']:.2f} vs cpu fp32"
    if "fraction_of_gemm_peak" in row:
        s += f"  {row['achieved_gflops']:6.1f} GFLOP/s ({100 * row['fraction_of_gemm_peak']:.0f}% of fp32 peak, " \
             f"{100 * row['fraction_of_engine_gemm_peak']:.0f}% of its own)"
    return s


def end_to_end_each(args: argparse.Namespace, cols: list[Column], threads: int, rows: list[dict]) -> dict:
    """sharp-run's pipeline on --video once per column (verification off: this times frames, not starts)."""
    from runtime.bench_pipeline import measure

    out = {}
    for c in cols:
        own = [r for r in rows if r["provider"] == c.label]
        out[c.label] = measure(args, threads, own, provider=c.choice, engine_options=c.options, verify="never")
    base = out[BASELINE]["wall_ms_per_frame"]
    for c in cols:
        out[c.label]["speedup_vs_cpu_fp32"] = base / out[c.label]["wall_ms_per_frame"]
    return out


def measure(args: argparse.Namespace, models_dir: Path, manifest, stages: list[str], threads: int,
            fp32_peak: dict) -> dict:
    cols = columns(args.providers, args.cache_dir)
    sizes = (256,) if args.quick_peak else SIZES
    engine_peaks = {c.label: (fp32_peak if c.label == BASELINE else engine_gemm_peak(c, threads, sizes)) for c in cols}
    rows = []
    for name in stages:
        rows += bench_stage_side_by_side(models_dir, name, manifest, cols, threads, args, fp32_peak["gflops_best"],
                                         engine_peaks)
    report = {"baseline": BASELINE, "columns": [c.label for c in cols], "interleaved": True,
              "engine_gemm_peaks": engine_peaks, "rows": rows}
    if args.video:
        report["end_to_end"] = end_to_end_each(args, cols, threads, rows)
    return report


def baseline_rows(side: dict) -> list[dict]:
    """The baseline column in the shape of sharp-bench's single-provider rows."""
    return [{k: v for k, v in r.items() if k != "speedup_vs_cpu_fp32"} for r in side["rows"]
            if r["provider"] == side["baseline"]]


def plot(report: dict, path: Path) -> None:
    """Per stage one bar per column, scaled to the stage's slowest column (stages differ by 1000x)."""
    import cv2

    from runtime.core.atomic import atomic_write_bytes

    side = report["engines"]
    cols = side["columns"]
    stages = list(dict.fromkeys(r["stage"] for r in side["rows"]))
    bar, gap = 18, 26
    w, left, top = 1000, 110, 70
    h = top + len(stages) * (len(cols) * bar + gap) + 20
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, f"sharp-bench: median ms per item, side by side ({report['machine']['threads']} threads; "
                "bars scaled per stage; xN = speedup vs cpu fp32)", (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1, cv2.LINE_AA)
    for k, c in enumerate(cols):
        x = 10 + 160 * k
        cv2.rectangle(img, (x, 40), (x + 14, 54), COLOURS[k % len(COLOURS)], -1)
        cv2.putText(img, c, (x + 20, 52), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    y = top
    for stage in stages:
        rows = {r["provider"]: r for r in side["rows"] if r["stage"] == stage}
        vmax = max(r["median_ms"] for r in rows.values())
        cv2.putText(img, stage, (10, y + bar), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        for k, c in enumerate(cols):
            r = rows[c]
            length = int((w - left - 330) * r["median_ms"] / vmax)
            cv2.rectangle(img, (left, y), (left + length, y + bar - 3), COLOURS[k % len(COLOURS)], -1)
            text = f"{r['median_ms']:.1f} ms x{r['speedup_vs_cpu_fp32']:.2f}"
            if "fraction_of_gemm_peak" in r:
                text += f" ({100 * r['fraction_of_gemm_peak']:.0f}% of fp32 peak)"
            cv2.putText(img, text, (left + length + 6, y + bar - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                        cv2.LINE_AA)
            y += bar
        y += gap
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise OSError("could not encode the chart as PNG")
    atomic_write_bytes(path, png.tobytes())
