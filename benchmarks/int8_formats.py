"""Drift, speed and VPMADDUBSW saturation of each int8 format, per stage, on this machine's CPU.

    PYTHONPATH=. python benchmarks/int8_formats.py --stages pose,action --out /tmp/int8-formats
    PYTHONPATH=. python benchmarks/int8_formats.py --stages depth --frames 4 --out /tmp/int8-formats

Builds each stage's untrained full-size fp32 graph in memory (traced and simplified, no parity run),
derives one int8 variant per format of export.int8_format.FORMATS from the same calibration frames of
samples/sample.mp4, and records for each: the export.variants drift metrics against their bounds, the
emulated saturation of the u8 x s8 pair sums (tests/int8_emulation.py) that a CPU without VNNI would
clip, and onnxruntime latency (2 threads, every file of a stage timed in turn, `--reps` rounds, min and
median). Stages are fed as sharp-export feeds them (pose gets the fp32 depth maps when depth is in the
run, else the grey-level stand-in; action gets seeded synthetic clips, and clips of the fp32 pose
outputs when pose is in the run). Results merge into OUT/int8_formats.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from export import calibration_data as Q
from export import variants as V
from export.int8_format import FORMATS
from runtime.core.cpu import cpu_info
from tests.int8_emulation import saturation_report
from tests.model_fixtures import SAMPLE_CAM, SAMPLE_VIDEO

ORDER = ("depth", "pose", "action", "detector")


def fp32_graph(stage: str):
    from export.writer import simplify, trace
    from runtime.stages import STAGES, resolve

    ns = argparse.Namespace(detector_variant="yolov7-tiny")
    (built,) = [s for s in resolve(STAGES[stage].torch.export)(ns) if s.file_name == f"{stage}.onnx"]
    return simplify(trace(built), built.contract)[0]


def _input_names(path: Path) -> list[str]:
    import onnx

    return [i.name for i in onnx.load(str(path), load_external_data=False).graph.input]


def latency(models: dict[str, bytes], feeds: dict, reps: int) -> dict[str, dict[str, float]]:
    sessions = {k: Q.session(v, threads=2) for k, v in models.items()}
    times: dict[str, list[float]] = {k: [] for k in sessions}
    for s in sessions.values():
        s.run(None, feeds)  # warm-up
    names = list(sessions)
    for r in range(reps):
        for k in names[r % len(names):] + names[:r % len(names)]:  # rotate who goes first
            t0 = time.perf_counter()
            sessions[k].run(None, feeds)
            times[k].append(1000 * (time.perf_counter() - t0))
    return {k: {"min_ms": min(v), "median_ms": statistics.median(v)} for k, v in times.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stages", default="pose,action")
    p.add_argument("--frames", type=int, default=16, help="frames from the sample clip (every 4th held out)")
    p.add_argument("--formats", default=",".join(FORMATS))
    p.add_argument("--reps", type=int, default=7)
    p.add_argument("--positions", type=int, default=128, help="conv output locations sampled per layer")
    p.add_argument("--latency-only", action="store_true",
                   help="re-time the files an earlier run left in OUT (e.g. on a quieter machine)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    report_path = args.out / "int8_formats.json"
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    report["cpu"] = cpu_info()
    frames = Q.load_calibration_frames(SAMPLE_VIDEO, args.frames)
    plan = V.VariantPlan("int8", frames, cam=Q.camera(SAMPLE_CAM, frames.frame_size), log=print)
    stages = [s for s in ORDER if s in args.stages.split(",")]
    formats = [FORMATS[f] for f in args.formats.split(",")]
    if args.latency_only:
        for stage in stages:
            (held,) = [plan.feeds(stage, names)[1] for names in [_input_names(args.out / f"{stage}_fp32.onnx")]]
            files = {"fp32": (args.out / f"{stage}_fp32.onnx").read_bytes()}
            files.update({f.name: (args.out / f"{stage}_{f.name}.onnx").read_bytes() for f in formats})
            report.setdefault(stage, {})["latency"] = latency(files, held[0], args.reps)
            report[stage]["latency_reps"] = args.reps
            print(stage, json.dumps(report[stage]["latency"]))
            report_path.write_text(json.dumps(report, indent=1))
        return
    for stage in stages:
        t0 = time.time()
        model = fp32_graph(stage)
        data = model.SerializeToString()
        (args.out / f"{stage}_fp32.onnx").write_bytes(data)
        print(f"{stage}: fp32 graph in {time.time() - t0:.0f} s")
        names = [i.name for i in model.graph.input]
        if stage == "action":  # synthetic clips, as the CLI test; clips of the fp32 pose outputs when pose ran
            pose, plan.pose_model = plan.pose_model, None
            runs = [(stage, plan.feeds(stage, names))]
            if pose is not None:
                plan.pose_model = pose
                runs.append(("action-pose-clips", plan.feeds(stage, names)))
        else:
            runs = [(stage, plan.feeds(stage, names))]
        if stage == "depth":
            plan.depth_model, plan._depth_maps = data, None
        if stage == "pose":
            plan.pose_model = data
        for key, (cal, held) in runs:
            ref = Q.run_all(data, held)
            entry = {"calibration_inputs": len(cal), "held_out_inputs": len(held), "formats": {}}
            files = {"fp32": data}
            for f in formats:
                t0 = time.time()
                q, drift = V.derive(model, stage, "int8", cal, held, reference=ref, force=True, int8_format=f)
                qd = q.SerializeToString()
                (args.out / f"{key}_{f.name}.onnx").write_bytes(qd)
                files[f.name] = qd
                sat = saturation_report(q, held[0], positions=args.positions).summary()
                d = drift.as_dict()
                entry["formats"][f.name] = {
                    "format": f.describe(), "metrics": d["metrics"], "bounds": d["bounds"],
                    "within_bounds": d["within_bounds"],
                    "integer_time_percent": d.get("kernels", {}).get("integer_time_percent"),
                    "emulated_pmaddubsw": sat, "seconds_to_derive": round(time.time() - t0, 1)}
                shown = ", ".join(f"{b.metric} {drift.metrics[b.metric]:.4g}" for b in drift.bounds)
                print(f"{key} {f.name}: {shown}; saturated pairs {sat['saturated']}/{sat['pairs']} "
                      f"in {sat['layers_hit']}/{sat['layers']} layers ({time.time() - t0:.0f} s)")
            entry["latency"] = latency(files, held[0], args.reps)
            entry["latency_reps"] = args.reps
            print(key, json.dumps(entry["latency"]))
            report[key] = entry
            report_path.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
