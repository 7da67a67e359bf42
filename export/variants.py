"""Reduced-precision variants of an exported stage graph (fp16 for GPUs, static int8 for CPUs) and their
drift from the fp32 graph they are derived from.

A variant is derived in memory from the fp32 graph that passed parity, so it inherits the contract and
the metadata; what it changes is arithmetic, and that change is measured, on frames the quantizer never
saw, as the numbers a user sees (mask IoU, joint pixels and millimetres, action logits, detector scores)
and judged against stated bounds. A variant beyond them raises ExportError unless forced.

The conversions are `export.precision` (on `export.graph_surgery`); each stage's calibration and drift
inputs are `export.variant_feeds`, and its drift metrics, bounds and canary size its registry entry
(`runtime.stages`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import onnx

from export import calibration_data as Q
from export.int8_format import DEFAULT_FORMAT, Int8Format
from export.precision import FP16_FP32_OPS, VariantError, integer_kernel_counts, kernel_profile, to_fp16, to_int8
from runtime.core.contract import facts_from_metadata
from runtime.core.drift import Bound
from runtime.core.facts import DEFAULT_THRESHOLD
from runtime.stages import STAGES, resolve
from runtime.verify import Canary


@dataclass
class Drift:
    """Measured differences from fp32 on held-out frames, the bounds they were judged by, and the verdict."""

    precision: str
    metrics: dict[str, float]
    bounds: tuple[Bound, ...]
    samples: int
    forced: bool = False
    notes: list[str] = field(default_factory=list)
    kernels: dict[str, int] = field(default_factory=dict)
    canary_samples: list = field(default_factory=list)  # (feeds, fp32 outputs) re-run by sharp-check

    @property
    def failures(self) -> list[str]:
        return [f"{b.metric} = {self.metrics.get(b.metric, float('nan')):.4g} (bound {b.describe()})"
                for b in self.bounds if not b.holds(self.metrics.get(b.metric, float("nan")))]

    @property
    def within_bounds(self) -> bool:
        return not self.failures

    def as_dict(self) -> dict:
        out = {
            "reference": "fp32 graph of the same export",
            "samples": self.samples,
            "metrics": {k: round(float(v), 6) for k, v in self.metrics.items()},
            "bounds": {b.metric: {"limit": b.limit, "kind": b.kind} for b in self.bounds},
            "within_bounds": self.within_bounds,
            "accepted": self.within_bounds or self.forced,
            "forced": self.forced and not self.within_bounds,
        }
        if self.notes:
            out["notes"] = list(self.notes)
        if self.kernels:
            out["kernels"] = dict(self.kernels)
        return out


def judge(stage: str, precision: str, metrics: dict[str, float], samples: int, force: bool = False,
          notes: Sequence[str] = ()) -> Drift:
    """The verdict on measured metrics; raises VariantError when beyond bounds and not forced."""
    drift = Drift(precision=precision, metrics=dict(metrics), bounds=STAGES[stage].drift_bounds, samples=samples,
                  forced=force, notes=list(notes))
    if not drift.within_bounds and not force:
        raise VariantError(
            f"{stage}: the {precision} variant drifts beyond its bounds from fp32: " + "; ".join(drift.failures)
            + " (nothing written; --force-variant writes it anyway and records the drift)"
        )
    return drift


CONVERTERS = ("fp16", "int8")


def derive(model: onnx.ModelProto, stage: str, precision: str, calibration: Sequence[Q.Feeds],
           drift_feeds: Sequence[Q.Feeds], reference: Sequence[dict] | None = None, force: bool = False,
           convert: Callable[[onnx.ModelProto], onnx.ModelProto] | None = None,
           int8_format: Int8Format = DEFAULT_FORMAT) -> tuple[onnx.ModelProto, Drift]:
    """fp32 graph -> (variant graph, drift). `reference`: the fp32 outputs on `drift_feeds` if known.

    `int8_format` picks the int8 encoding (export.int8_format). `convert` replaces the built-in conversion
    (tests use it to build a deliberately broken variant).
    Raises VariantError when the variant is beyond its bounds and not forced.
    """
    if stage not in STAGES:
        raise VariantError(f"{stage}: no drift measure is defined for this stage; export it as fp32")
    entry = STAGES[stage]
    notes: list[str] = []
    if convert is not None:
        variant = convert(model)
    elif precision == "fp16":
        variant = to_fp16(model)
        notes.append("fp16 trunk, fp32 I/O, pre/post-processing and " + ", ".join(FP16_FP32_OPS[:6]) + ", ...; "
                     "drift measured on onnxruntime CPU")
    elif precision == "int8":
        variant, notes = to_int8(model, calibration, int8_format)
    else:
        raise VariantError(f"unknown precision {precision!r}; choose from {', '.join(CONVERTERS)}")
    data = variant.SerializeToString()
    try:
        got = Q.run_all(data, drift_feeds)
    except Exception as e:
        raise VariantError(f"{stage}: onnxruntime cannot run the {precision} variant: "
                           f"{str(e).strip().splitlines()[0][:200]}") from None
    ref = reference if reference is not None else Q.run_all(model.SerializeToString(), drift_feeds)
    drift = judge(stage, precision, entry.drift_metrics(ref, got), len(drift_feeds), force, notes)
    n = entry.canary_samples
    drift.canary_samples = [(dict(f), dict(r)) for f, r in zip(drift_feeds[:n], ref[:n])]
    if precision == "int8":
        drift.kernels = integer_kernel_counts(kernel_profile(data, drift_feeds[0]))
    return variant, drift


# --- a whole export run --------------------------------------------------------------------------------
@dataclass(frozen=True)
class DerivedVariant:
    """What the writer stamps and writes in place of the fp32 graph."""

    model: onnx.ModelProto
    precision: str
    drift: dict
    canary: Canary | None = None
    metadata: dict[str, str] = field(default_factory=dict)  # extra ONNX metadata_props (contract 1.1 keys)
    manifest: dict = field(default_factory=dict)  # extra manifest entry fields


def validation_record(precision: str, int8_format: Int8Format) -> tuple[dict[str, str], dict]:
    """(ONNX metadata, manifest fields) naming the CPU a variant's drift was measured on and its int8 format.

    sharp-run compares the recorded ISA features with the running CPU's (runtime.validated_cpu).
    """
    import onnxruntime

    from runtime.core import contract as C
    from runtime.core.cpu import cpu_info

    cpu = {**cpu_info(), "onnxruntime": onnxruntime.__version__}  # int8 kernels differ between ORT versions too
    manifest: dict = {"validated_cpu": cpu}
    if precision == "int8":
        manifest["int8_format"] = int8_format.describe()
    keys = {"validated_cpu": C.META_VALIDATED_CPU, "int8_format": C.META_INT8_FORMAT}
    return {keys[k]: C.encode(v) for k, v in manifest.items()}, manifest


def model_facts(model: onnx.ModelProto | bytes | Path) -> dict:
    """A sharp-edge graph's `sharp.facts` metadata (empty when it has none)."""
    if not isinstance(model, onnx.ModelProto):
        model = onnx.load_from_string(model) if isinstance(model, bytes) else onnx.load(str(model))
    return facts_from_metadata({p.key: p.value for p in model.metadata_props})


class VariantPlan:
    """Derives every stage of one `sharp-export` run at one precision, from the same sampled frames.

    Stages are fed as the runtime feeds them: pose gets the fp32 depth graph's maps of the same frames
    (from this run, else `depth_model`, else `calibration_data.fallback_depth`), action gets clips of frame
    vectors from the fp32 pose graph's outputs (else seeded synthetic clips). The fp32 graphs of this
    run are kept in memory for that, so export depth before pose before action.
    """

    def __init__(self, precision: str, frames: Q.CalibrationFrames | None, cam=None,
                 threshold: float = DEFAULT_THRESHOLD, force: bool = False, depth_model: Path | None = None,
                 log: Callable[[str], None] = print, int8_format: Int8Format = DEFAULT_FORMAT) -> None:
        if precision not in CONVERTERS:
            raise VariantError(f"unknown precision {precision!r}; choose from {', '.join(CONVERTERS)}")
        if frames is None:
            raise VariantError(f"a {precision} variant needs frames to measure its drift (--calib-data)")
        self.precision = precision
        self.int8_format = int8_format
        self.frames = frames
        self.cam = cam if cam is not None else Q.camera(None, frames.frame_size)
        self.threshold = threshold
        self.force = force
        self.log = log
        self.depth_model: bytes | Path | None = depth_model
        self.depth_facts: dict | None = None  # the depth graph's facts: its input size and resize rule
        self.pose_model: bytes | None = None
        self.pose_facts: dict | None = None
        self._depth_maps: tuple[list, list] | None = None
        self.notes: dict[str, list[str]] = {}

    def depth_maps(self) -> tuple[list, list]:
        """The fp32 depth maps of the (calibration, held-out) frames that pose calibration is fed."""
        if self._depth_maps is None:
            f = self.frames
            if self.depth_model is None:
                self._depth_maps = ([Q.fallback_depth(x) for x in f.calibration],
                                    [Q.fallback_depth(x) for x in f.held_out])
                self.notes.setdefault("pose", []).append(
                    "no fp32 depth graph in this run: pose fed the frames' grey levels as a stand-in depth")
            else:
                if self.depth_facts is None:
                    self.depth_facts = model_facts(self.depth_model)
                self._depth_maps = tuple(  # type: ignore[assignment]
                    [o["depth"] for o in Q.run_all(self.depth_model, Q.depth_feeds(part, self.depth_facts))]
                    for part in (f.calibration, f.held_out))
        return self._depth_maps

    def feeds(self, stage: str, input_names: Sequence[str], facts: dict | None = None
              ) -> tuple[list[Q.Feeds], list[Q.Feeds]]:
        """(calibration, held-out) inputs of one stage's graph, by its registry `calibration` function."""
        if stage not in STAGES:
            raise VariantError(f"{stage}: no calibration feeds are defined for this stage; export it as fp32")
        entry = STAGES[stage]
        return resolve(entry.calibration)(self, entry.facts() if facts is None else facts, input_names)

    def __call__(self, model: onnx.ModelProto, stage: str, input_names: Sequence[str]) -> DerivedVariant:
        """The variant of one stage's fp32 graph; raises VariantError when rejected."""
        data, facts = model.SerializeToString(), model_facts(model)
        if stage == "depth":
            self.depth_model, self._depth_maps, self.depth_facts = data, None, facts
        elif stage == "pose":
            self.pose_model, self.pose_facts = data, facts
        calibration, held = self.feeds(stage, input_names, facts)
        variant, drift = derive(model, stage, self.precision, calibration, held, force=self.force,
                                int8_format=self.int8_format)
        drift.notes.extend(self.notes.get(stage, []))
        d = drift.as_dict()
        shown = ", ".join(f"{b.metric} {drift.metrics[b.metric]:.4g}" for b in drift.bounds)
        self.log(f"{stage}: {self.precision} drift from fp32 on {drift.samples} held-out input(s): {shown}"
                 + ("" if drift.within_bounds else " -- BEYOND BOUNDS, written because --force-variant"))
        canary = Canary(kind="drift", samples=drift.canary_samples,
                        bounds={b.metric: {"limit": b.limit, "kind": b.kind} for b in drift.bounds})
        metadata, manifest = validation_record(self.precision, self.int8_format)
        return DerivedVariant(model=variant, precision=self.precision, drift=d, canary=canary, metadata=metadata,
                              manifest=manifest)
