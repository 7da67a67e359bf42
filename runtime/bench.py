"""`sharp-bench`: per-stage latency, throughput, memory and FLOP efficiency against this machine's peak.

Every figure has its physical limit beside it: FLOPs per item come from the graph (counted at export,
stored in the manifest), the fp32 GEMM peak is measured with onnxruntime's MatMul in the same run and
with the same threads. `--compare-torch` times the torch reference on the same inputs (it needs the
export extra; the rest runs on a torch-free edge install).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from runtime.cli_errors import UsageError
from runtime.core import contract as C
from runtime.core.atomic import atomic_write_bytes, atomic_write_text
from runtime.core.cpu import available_cpus, cpu_info, isa_summary
from runtime.core.validate import ValidationError, stage_list
from runtime.gemm_peak import SIZES, measure_gemm_peak
from runtime.models import depth_backend
from runtime.session import RuntimeModelError, StageSession, open_stage, read_manifest
from runtime.stages import STAGES
from runtime.stages import stage as registry_stage

# Bounds on what one benchmark may ask of the machine: a depth batch of 256 is already ~0.5 GB of input.
MAX_BATCH = 256
MAX_RUNS = 100_000
MAX_MIN_SECONDS = 3600.0


def sample_feeds(stage: StageSession, batch: int = 1, seed: int = 0) -> dict[str, np.ndarray]:
    """The stage's registry feed (`runtime.bench_feeds`): what sharp-run feeds it, from a synthetic frame."""
    entry = registry_stage(stage.stage)
    return entry.bench_feed(stage.facts, [i.name for i in stage.session.get_inputs()], batch, seed)


def _read_hwm_kb() -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_hwm() -> bool:
    """Reset the process's peak-RSS counter (Linux), so each stage's peak is its own."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def time_calls(fn, warmup: int, runs: int, min_seconds: float = 0.0) -> list[float]:
    """Wall times in ms of `runs` calls (more until `min_seconds` have passed) after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < runs or (time.perf_counter() - start) < min_seconds:
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000.0)
    return times


def summarise(times_ms: list[float], batch: int) -> dict:
    a = np.asarray(times_ms)
    med = float(np.median(a))
    return {"runs": len(a), "min_ms": float(a.min()), "median_ms": med, "p95_ms": float(np.percentile(a, 95)),
            "items_per_s": batch * 1000.0 / med}


def engine_brief(engine: dict) -> dict:
    """A bench row's engine: name, version, device, inference precision, and OpenVINO's compiled shapes."""
    return {k: engine.get(k) for k in ("name", "version", "device", "inference_precision")} | \
        ({"shapes": engine["shapes"]} if "shapes" in engine else {})


def bench_stage(models_dir: Path, stage_name: str, manifest, provider: str, threads: int, batch: int,
                warmup: int, runs: int, min_seconds: float, options=None) -> tuple[dict, StageSession]:
    reset = _reset_hwm()
    stage = open_stage(models_dir, stage_name, manifest, provider, threads, options=options)
    feeds = sample_feeds(stage, batch)
    times = time_calls(lambda: stage.session.run(None, feeds), warmup, runs, min_seconds)
    hwm = _read_hwm_kb()
    row = {"stage": stage_name, "file": stage.path.name, "batch": batch, **summarise(times, batch),
           "peak_rss_mb": hwm / 1024 if (hwm is not None and reset) else None,
           "precision": stage.metadata.get(C.META_PRECISION, "fp32"), "untrained": stage.untrained,
           "providers": stage.providers,
           "engine": engine_brief(stage.engine)}
    if stage_name == "depth":  # 1.1: which depth network at which size, so backends compare side by side
        row.update(depth_backend=depth_backend(stage.facts), input_size=stage.facts.get("input_size"))
    flops = stage.manifest_entry.get("flops_per_item")
    if flops:
        row["gflops_per_item"] = flops / 1e9
        row["achieved_gflops"] = flops * batch / (row["median_ms"] / 1000.0) / 1e9
    return row, stage


def compare_torch(stage: str, facts: dict, feeds: dict[str, np.ndarray], threads: int, warmup: int, runs: int,
                  min_seconds: float) -> dict:
    """Time the torch reference of this stage on the same inputs, in its own process (`sharp_ref.bench_torch`,
    the export extra): torch never enters this one, and its memory never counts in onnxruntime's peaks."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="sharp-bench-") as tmp:
        np.savez(Path(tmp) / "feeds.npz", **feeds)
        (Path(tmp) / "facts.json").write_text(json.dumps(facts), encoding="utf-8")
        cmd = [sys.executable, "-m", "sharp_ref.bench_torch", stage, str(Path(tmp) / "feeds.npz"),
               str(Path(tmp) / "facts.json"), "--threads", str(threads), "--warmup", str(warmup), "--runs", str(runs),
               "--min-seconds", str(min_seconds)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        lines = [x for x in proc.stderr.splitlines() if x.strip()]
        last = lines[-1].strip() if lines else f"no output, exit status {proc.returncode}"
        missing = re.fullmatch(r"ModuleNotFoundError: No module named '([\w.]+)'", last)
        if missing and missing.group(1).split(".")[0] in ("torch", "torchvision", "onnx", "onnxsim"):
            raise TorchMissing(missing.group(1))
        raise RuntimeModelError(f"--compare-torch: the torch reference of {stage} failed "
                                f"(exit status {proc.returncode}): {last}")
    times = json.loads(proc.stdout.strip().splitlines()[-1])["times_ms"]
    return summarise(times, next(iter(feeds.values())).shape[0])


class TorchMissing(ModuleNotFoundError):
    """--compare-torch without the export extra installed."""

    def __init__(self, name: str) -> None:
        super().__init__(f"No module named {name!r}", name=name)


def run_bench(args: argparse.Namespace) -> dict:
    models_dir = Path(args.models)
    threads = args.threads or available_cpus()
    manifest = read_manifest(models_dir)
    have = [s for s in STAGES if manifest.entry_for_stage(s)]
    stages = stage_list(args.stages) or have
    missing = [s for s in stages if s not in have]
    if missing:
        raise RuntimeModelError(f"{models_dir}: no {', '.join(missing)} stage in {manifest.path.name}")
    peak = measure_gemm_peak(threads, sizes=(256,) if args.quick_peak else SIZES)
    rows, torch_jobs = [], []
    side = None
    if args.providers:  # every stage under each engine/precision, interleaved (runtime.bench_engines)
        from runtime import bench_engines as engines

        side = engines.measure(args, models_dir, manifest, stages, threads, peak)
        rows = engines.baseline_rows(side)
    options = engine_options(args)
    for name in ([] if side else stages):  # every onnxruntime stage first, so torch's memory never counts in their peaks
        row, stage = bench_stage(models_dir, name, manifest, args.provider, threads, args.batch, args.warmup,
                                 args.runs, args.min_seconds, options)
        if "achieved_gflops" in row:
            row["fraction_of_gemm_peak"] = row["achieved_gflops"] / peak["gflops_best"]
        rows.append(row)
        if args.compare_torch:
            torch_jobs.append((row, stage.stage, stage.facts, sample_feeds(stage, args.batch)))
        else:
            print(format_row(row), file=sys.stderr)
        del stage
    for row, name, facts, feeds in torch_jobs:
        t = compare_torch(name, facts, feeds, threads, args.warmup, args.runs, args.min_seconds)
        row["torch"] = t
        row["ort_speedup_vs_torch"] = t["median_ms"] / row["median_ms"]
        print(format_row(row), file=sys.stderr)
    report = {
        "format": "sharp-bench report",
        "machine": {"cpu": cpu_info()["model"], "isa": isa_summary(), "cpu_features": cpu_info()["features"],
                    "integer_dot": cpu_info()["integer_dot"], "logical_cpus": os.cpu_count(), "threads": threads,
                    "platform": platform.platform()},
        "provider": args.provider,
        "versions": {"onnxruntime": ort.__version__, "numpy": np.__version__, "python": platform.python_version()},
        "gemm_peak": peak,
        "stages": rows,
    }
    if args.nms_candidates:
        report["detector_postprocess"] = detector_postprocess(args, rows)
    if side is not None:
        report["engines"] = side
    elif args.video:
        report["end_to_end"] = end_to_end(args, threads, rows)
    return report


def detector_postprocess(args: argparse.Namespace, rows: list[dict]) -> dict:
    """Time the runtime's detector NMS + box mapping on synthetic predictions with --nms-candidates
    candidates, and put it beside this run's per-frame network time when the stages were measured."""
    from runtime import bench_postprocess as pp

    out = pp.measure(args.nms_candidates, args.warmup, max(args.runs, 20), args.min_seconds)
    for layout, row in out["layouts"].items():
        print(f"detector post-processing ({layout}, {row['above_threshold']} candidates, {row['kept']} kept): "
              f"median {row['median_ms']:.2f} ms  min {row['min_ms']:.2f}  p95 {row['p95_ms']:.2f}  "
              f"(CPU median {row['cpu_median_ms']:.2f} ms)", file=sys.stderr)
    medians = {r["stage"]: r["median_ms"] for r in rows if r["batch"] == 1}
    per_frame = [s for s in (("frame", "detector") if "frame" in medians else ("depth", "pose", "detector"))
                 if s in medians]
    if "detector" in per_frame:
        networks = sum(medians[s] for s in per_frame)
        out["frame_networks_ms"] = {"stages": per_frame, "median_ms": networks}
        out["fraction_of_frame_networks"] = {k: v["median_ms"] / networks for k, v in out["layouts"].items()}
    return out


def engine_options(args: argparse.Namespace):
    """--precision-hint and --cache-dir for the single-provider run (runtime.engines)."""
    from runtime.engines import EngineOptions

    return EngineOptions(precision_hint=args.precision_hint, cache_dir=args.cache_dir)


def end_to_end(args: argparse.Namespace, threads: int, rows: list[dict]) -> dict:
    """Run sharp-run's pipeline on a video and compare its time per frame with the sum of its stages."""
    from runtime import bench_pipeline as e2e

    return e2e.measure(args, threads, rows)


def format_row(row: dict) -> str:
    s = f"{row['stage']:>9}: median {row['median_ms']:8.1f} ms  min {row['min_ms']:8.1f}  p95 {row['p95_ms']:8.1f}"
    if "depth_backend" in row:
        s += f"  [{row['depth_backend']} {'x'.join(map(str, row.get('input_size') or []))}]"
    if "achieved_gflops" in row:
        s += f"  {row['achieved_gflops']:6.1f} GFLOP/s ({100 * row.get('fraction_of_gemm_peak', 0):4.1f}% of peak)"
    if "ort_speedup_vs_torch" in row:
        s += f"  torch {row['torch']['median_ms']:.1f} ms (ORT x{row['ort_speedup_vs_torch']:.2f})"
    return s


def plot(report: dict, path: Path) -> None:
    """A bar chart of median latency per stage (ORT, and torch when measured), drawn with OpenCV."""
    import cv2

    if "engines" in report:
        from runtime import bench_engines

        return bench_engines.plot(report, path)
    rows = report["stages"]
    w, h, left, top, bar = 900, 110 + 60 * len(rows), 140, 60, 22
    img = np.full((h, w, 3), 255, np.uint8)
    vmax = max([r["median_ms"] for r in rows] + [r["torch"]["median_ms"] for r in rows if "torch" in r] + [1.0])
    scale = (w - left - 200) / vmax
    cv2.putText(img, f"sharp-bench: median ms per item ({report['machine']['threads']} threads, "
                f"{report['provider']})", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for k, r in enumerate(rows):
        y = top + 60 * k
        cv2.putText(img, r["stage"], (10, y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(img, (left, y), (left + int(r["median_ms"] * scale), y + bar), (200, 120, 40), -1)
        label = f"ORT {r['median_ms']:.1f} ms"
        if "fraction_of_gemm_peak" in r:
            label += f" ({100 * r['fraction_of_gemm_peak']:.0f}% peak)"
        cv2.putText(img, label, (left + int(r["median_ms"] * scale) + 6, y + 16), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (0, 0, 0), 1, cv2.LINE_AA)
        if "torch" in r:
            y2 = y + bar + 4
            cv2.rectangle(img, (left, y2), (left + int(r["torch"]["median_ms"] * scale), y2 + bar // 2),
                          (60, 60, 200), -1)
            cv2.putText(img, f"torch {r['torch']['median_ms']:.1f} ms", (left + int(r["torch"]["median_ms"] * scale)
                        + 6, y2 + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise OSError("could not encode the chart as PNG")
    atomic_write_bytes(path, png.tobytes())


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sharp-bench", description=__doc__.splitlines()[0])
    p.add_argument("--models", type=Path, default=Path("models"))
    p.add_argument("--stages", help="comma-separated (default: every stage in the manifest)")
    p.add_argument("--provider", default="cpu", choices=["cpu", "cuda", "tensorrt", "openvino"])
    p.add_argument("--precision-hint", choices=("f32", "bf16"), default=None, help="--provider openvino only")
    p.add_argument("--cache-dir", type=Path, default=None, help="compiled-model caches (default MODELS/.sharp-cache)")
    p.add_argument("--providers", default=None,
                   help="side by side in one run, e.g. cpu,openvino,openvino-bf16: every stage under each, "
                   "interleaved, with ratios against cpu (onnxruntime fp32)")
    p.add_argument("--threads", type=int, help="default: the CPUs this process may use")
    p.add_argument("--oversubscribe", action="store_true",
                   help="allow --threads above the CPUs this process may use (at most 8 per CPU)")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--min-seconds", type=float, default=1.0,
                   help="keep timing each stage at least this long (default 1: hundreds of calls of a sub-ms graph)")
    p.add_argument("--compare-torch", action="store_true", help="also time the torch reference (export extra)")
    p.add_argument("--video", type=Path, help="also time sharp-run end to end on this video")
    p.add_argument("--intrinsics", type=Path, help="cam.json for --video (default: H2O cam4)")
    p.add_argument("--every", type=int, default=1, help="light mode for the end-to-end run")
    p.add_argument("--quick-peak", action="store_true", help="measure the GEMM peak at one small size (tests)")
    p.add_argument("--nms-candidates", type=int, default=25000,
                   help="time detector post-processing on synthetic predictions with this many candidates (0: skip)")
    p.add_argument("--out", type=Path, help="write the report as JSON")
    p.add_argument("--plot", type=Path, help="write a PNG chart")
    return p


def validate_args(args: argparse.Namespace) -> None:
    """Every option and path checked before the first model is loaded (runtime.core.validate)."""
    from runtime.core.validate import check_output_file, int_in_range, positive_finite, regular_file, thread_count

    args.threads = thread_count(args.threads, args.oversubscribe)
    int_in_range(args.batch, "--batch", 1, MAX_BATCH)
    int_in_range(args.runs, "--runs", 1, MAX_RUNS)
    int_in_range(args.warmup, "--warmup", 0, MAX_RUNS)
    int_in_range(args.every, "--every", 1)
    int_in_range(args.nms_candidates, "--nms-candidates", 0, 10_000_000)
    if args.min_seconds != 0:
        positive_finite(args.min_seconds, "--min-seconds")
        if args.min_seconds > MAX_MIN_SECONDS:
            raise ValidationError(f"--min-seconds must be at most {MAX_MIN_SECONDS:g}, got {args.min_seconds:g}")
    stage_list(args.stages)
    if args.video is not None and not Path(args.video).is_dir():
        regular_file(args.video, "video")
    if args.intrinsics is not None:
        from runtime.core.intrinsics import Intrinsics

        Intrinsics.from_json(args.intrinsics)
    inputs = [args.video, args.intrinsics, Path(args.models) / C.MANIFEST_NAME]
    try:
        inputs += [Path(args.models) / name for name in read_manifest(Path(args.models)).entries]
    except RuntimeModelError:
        pass  # reported by run_bench
    if args.out is not None:
        check_output_file(args.out, inputs, "--out")
    if args.plot is not None:
        check_output_file(args.plot, [*inputs, args.out], "--plot")


def check_engine_args(args: argparse.Namespace) -> None:
    """--providers excludes the single-provider options and --compare-torch; --provider is checked cheaply."""
    from runtime.engines import check_choice

    if args.providers:
        if args.provider != "cpu" or args.precision_hint or args.compare_torch:
            raise RuntimeModelError("--providers replaces --provider/--precision-hint (write openvino-bf16) "
                                    "and does not combine with --compare-torch")
    else:
        check_choice(args.provider, engine_options(args))


def bench(args: argparse.Namespace) -> int:
    validate_args(args)
    check_engine_args(args)
    try:
        report = run_bench(args)
    except TorchMissing as e:
        raise UsageError(f"{e.name} is not installed (--compare-torch needs the export extra)") from None
    text = json.dumps(report, indent=2) + "\n"
    if args.out:
        atomic_write_text(args.out, text)
    else:
        print(text)
    if args.plot:
        plot(report, args.plot)
    return 0


def main(argv: list[str] | None = None) -> int:
    from runtime.cli_errors import UsageError, exit_status
    from runtime.interrupt import StopOnSignal
    from runtime.sources import SourceError

    args = parser().parse_args(argv)
    # ValidationError and IntrinsicsError are ValueErrors
    return exit_status("sharp-bench", lambda _: bench(args), StopOnSignal(),
                       (UsageError, RuntimeModelError, ValueError, SourceError))


if __name__ == "__main__":
    sys.exit(main())
