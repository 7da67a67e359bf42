"""fp16 and int8 variants: calibration frames and feeds, drift metrics with known answers, the bounds
logic (reject, force), the manifest and metadata a variant folder carries, and that int8 really runs
integer kernels.

Cost control: the full-size DPT-Hybrid is not quantized here (about a minute a frame of calibration
on two cores); depth goes through the same path with the seeded stand-in of `tests.model_fixtures`
(its real DepthStage wrapper and contract). Pose is checked at full size (EfficientNetV2-S, fp32 traced
once in memory, `slow`) on 3 calibration frames and 1 drift frame; action at full size through the CLI.

Drift figures are checked against their bounds with a margin (tests/drift_margins.py) and listed at the
end of the run. The int8 format is exact on every CPU (export.int8_format), so these figures are the
same on a CPU with VNNI/AMX as on one without; kernel checks ask that integer kernels ran, not how many.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import cv2
import numpy as np
import onnx
import onnxruntime
import pytest
from onnx import TensorProto, helper, numpy_helper

from export import calibration_data as Q
from export import graph_surgery as GS
from export import precision as PR
from export import variants as V
from export.int8_format import DEFAULT_FORMAT
from export.writer import ExportError, export_stage, write_manifest
from runtime.core import contract as C
from runtime.core import drift as D
from runtime.core.contract import META_PRECISION
from runtime.core.cpu import cpu_info
from runtime.core.facts import CLIP_LENGTH, DEFAULT_THRESHOLD, FRAME_VECTOR_LENGTH, H2O_INTRINSICS
from tests.drift_margins import check_drift
from tests.model_fixtures import SAMPLE_CAM, SAMPLE_VIDEO, tiny_stages


def quiet(*_a, **_k) -> None:
    pass


def meta(path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def op_types(model: onnx.ModelProto) -> set[str]:
    return {n.op_type for n in model.graph.node}


# --- calibration frames and feeds -------------------------------------------------------------------
def test_even_indices_and_split():
    assert Q.even_indices(32, 4) == [0, 10, 21, 31]
    assert Q.even_indices(3, 8) == [0, 1, 2]
    frames = [np.full((2, 2, 3), i, np.uint8) for i in range(16)]
    s = Q.split_frames(frames, "x")
    assert [int(f[0, 0, 0]) for f in s.held_out] == [3, 7, 11, 15]
    assert [int(f[0, 0, 0]) for f in s.calibration] == [i for i in range(16) if i % 4 != 3]


def test_read_frames_from_video_and_folder(tmp_path):
    frames = Q.read_frames(SAMPLE_VIDEO, 4)  # the sample has 32 frames: indices 0, 10, 21, 31
    assert len(frames) == 4 and frames[0].shape == (720, 1280, 3) and frames[0].dtype == np.uint8
    cap = cv2.VideoCapture(str(SAMPLE_VIDEO))
    for _ in range(10):
        cap.read()
    ok, bgr = cap.read()
    cap.release()
    assert ok and np.array_equal(frames[1], cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    folder = tmp_path / "rgb"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"{i:06d}.png"), np.full((6, 8, 3), 40 * i, np.uint8))
    got = Q.read_frames(folder, 3)
    assert [int(f[0, 0, 0]) for f in got] == [0, 80, 160]


def test_bad_calibration_input_is_a_clear_error(tmp_path):
    with pytest.raises(Q.CalibrationDataError, match="no such file"):
        Q.read_frames(tmp_path / "missing.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(Q.CalibrationDataError, match="no images"):
        Q.read_frames(tmp_path / "empty")
    with pytest.raises(Q.CalibrationDataError, match="at least 2"):
        Q.read_frames(SAMPLE_VIDEO, 1)


def test_stage_feeds_follow_the_contracts():
    frame = np.random.default_rng(0).integers(0, 256, (360, 640, 3), np.uint8)
    cam = Q.camera(None, (640, 360))  # H2O's 1280x720 camera at half size
    assert cam.fx == pytest.approx(H2O_INTRINSICS["fx"] / 2)
    assert cam.cx == pytest.approx((H2O_INTRINSICS["cx"] + 0.5) / 2 - 0.5)
    (d,) = Q.depth_feeds([frame])
    assert d["image"].shape == (1, 3, 384, 384) and d["image"].dtype == np.float32
    (p,) = Q.pose_feeds([frame], [np.ones((1, 384, 384), np.float32)], cam)
    assert list(p) == [t.name for t in C.POSE.inputs] and all(v.dtype == np.float32 for v in p.values())
    assert p["image"].shape == (1, 3, 512, 512) and p["depth"].shape == (1, 1, 384, 384)
    expected = cv2.resize(frame, (512, 512), interpolation=cv2.INTER_LINEAR).transpose(2, 0, 1) / 255.0
    np.testing.assert_allclose(p["image"][0], expected, atol=1e-7)
    np.testing.assert_allclose(p["K"][0], cam.matrix(), rtol=1e-6)
    assert p["image_size"].tolist() == [[640.0, 360.0]] and p["threshold"][0] == np.float32(DEFAULT_THRESHOLD)
    # clips from pose outputs: joint 0 of frame i at u = 10 i px -> frame vector u / W
    outs = [{"uv": np.full((1, 42, 2), 10.0 * i, np.float32), "z": np.full((1, 42), 500.0, np.float32)}
            for i in range(5)]
    clips = Q.action_feeds(outs, (640, 360))
    assert len(clips) == 5 and clips[0]["frames"].shape == (1, CLIP_LENGTH, FRAME_VECTOR_LENGTH)
    np.testing.assert_allclose(clips[0]["frames"][0, :, 0], 10.0 * ((np.arange(20) * 5) // 20) / 640, atol=1e-7)
    np.testing.assert_allclose(clips[0]["frames"][0, :, 2], 0.5)
    synth = Q.synthetic_action_feeds(3)
    assert len(synth) == 3 and all(0 < f["frames"][0, 0, 134] < 9 for f in synth)


# --- metrics and bounds --------------------------------------------------------------------------------
def test_mask_iou_known_answer():
    a = np.array([[[1.0, 2.0], [3.0, 4.0]]])  # max 4, t 0.5: keeps 2, 3, 4
    b = np.array([[[0.0, 0.0], [3.0, 4.0]]])  # keeps 3, 4
    assert D.mask_iou(D.keep_mask(a, 0.5), D.keep_mask(b, 0.5))[0] == pytest.approx(2 / 3)
    zero = np.zeros((1, 2, 2))  # max 0 keeps everything (the graph's rule)
    assert D.keep_mask(zero).all()
    m = D.depth_metrics([{"depth": a}], [{"depth": b}], threshold=0.5)
    assert m["mask_iou_min"] == pytest.approx(2 / 3) and m["depth_max_rel_diff"] == pytest.approx(0.5)


def test_pose_and_action_metrics_known_answers():
    ref = {"uv": np.zeros((1, 42, 2)), "xyz": np.zeros((1, 42, 3)), "z": np.zeros((1, 42)),
           "handedness": np.zeros((1, 2, 2)), "heatmaps": np.zeros((1, 42, 2, 2))}
    got = {k: v.copy() for k, v in ref.items()}
    got["uv"][0, 7] = [3.0, 4.0]
    got["xyz"][0, 40] = [2.0, 3.0, 6.0]
    m = D.pose_metrics([ref], [got])
    assert m["uv_max_px"] == pytest.approx(5.0) and m["xyz_max_mm"] == pytest.approx(7.0)
    assert m["uv_mean_px"] == pytest.approx(5.0 / 42)
    a = D.action_metrics([{"logits": np.array([[0.0, 1.0, 0.5], [2.0, 0.0, 0.0]])}],
                         [{"logits": np.array([[0.0, 1.05, 0.5], [0.0, 2.5, 0.0]])}])
    assert a["logits_max_abs"] == pytest.approx(2.5) and a["argmax_agreement"] == pytest.approx(0.5)


def test_detector_metrics_known_answer():
    ref = np.zeros((1, 2, 7))  # 2 anchors, nc = 2: xywh, obj, cls0, cls1
    ref[0, 0] = [100, 100, 20, 20, 0.9, 0.8, 0.1]  # score 0.72: a detection
    ref[0, 1] = [300, 300, 20, 20, 0.1, 0.5, 0.5]  # score 0.05: not
    got = ref.copy()
    got[0, 0, 0] += 3.0
    got[0, 1, 1] += 50.0  # a box that is no detection does not count
    got[0, 0, 5] = 0.75  # score 0.675
    m = D.detector_metrics([{"predictions": ref}], [{"predictions": got}])
    assert m["box_max_px"] == pytest.approx(3.0) and m["score_max_abs"] == pytest.approx(0.045)


def test_judge_rejects_beyond_bounds_unless_forced():
    good = V.judge("pose", "int8", {"uv_max_px": 1.9, "xyz_max_mm": 12.0}, samples=4)
    assert good.as_dict()["accepted"] and not good.as_dict()["forced"]
    with pytest.raises(ExportError, match=r"uv_max_px = 2\.5 \(bound uv_max_px <= 2\)"):
        V.judge("pose", "int8", {"uv_max_px": 2.5, "xyz_max_mm": 12.0}, samples=4)
    with pytest.raises(V.VariantError, match="mask_iou_min"):
        V.judge("depth", "int8", {"mask_iou_min": 0.94}, samples=4)
    with pytest.raises(V.VariantError, match="xyz_max_mm = nan"):
        V.judge("pose", "fp16", {"uv_max_px": 0.1, "xyz_max_mm": float("nan")}, samples=4)
    forced = V.judge("depth", "int8", {"mask_iou_min": 0.5}, samples=4, force=True).as_dict()
    assert forced["accepted"] and forced["forced"] and not forced["within_bounds"]
    assert forced["bounds"] == {"mask_iou_min": {"limit": 0.95, "kind": "min"}}


# --- which nodes stay fp32 --------------------------------------------------------------------------------
def _chain_model() -> onnx.ModelProto:
    """x -> Div -> Conv -> Relu -> Conv -> Sigmoid -> ReduceSum -> y (one of each, names known)."""
    w = numpy_helper.from_array(np.ones((2, 2, 1, 1), np.float32), "w")
    two = numpy_helper.from_array(np.array(2.0, np.float32), "two")
    nodes = [
        helper.make_node("Div", ["x", "two"], ["a"], name="pre"),
        helper.make_node("Conv", ["a", "w"], ["b"], name="conv1"),
        helper.make_node("Relu", ["b"], ["c"], name="mid"),
        helper.make_node("Conv", ["c", "w"], ["d"], name="conv2"),
        helper.make_node("Sigmoid", ["d"], ["e"], name="post"),
        helper.make_node("ReduceSum", ["e"], ["y"], name="sum", keepdims=0),
    ]
    g = helper.make_graph(nodes, "chain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 4, 4])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [])], [w, two])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_boundary_nodes_are_pre_and_post_processing():
    assert GS.boundary_nodes(_chain_model()) == {"pre", "post", "sum"}


def test_fp16_keeps_io_and_boundary_fp32():
    half = PR.to_fp16(_chain_model())
    assert half.graph.input[0].type.tensor_type.elem_type == TensorProto.FLOAT
    assert half.graph.output[0].type.tensor_type.elem_type == TensorProto.FLOAT
    assert numpy_helper.to_array([i for i in half.graph.initializer if i.name == "w"][0]).dtype == np.float16
    x = np.random.default_rng(0).random((1, 2, 4, 4), np.float32)
    ref = Q.run_all(_chain_model().SerializeToString(), [{"x": x}])[0]["y"]
    got = Q.run_all(half.SerializeToString(), [{"x": x}])[0]["y"]
    assert got.dtype == np.float32 and abs(float(got) - float(ref)) < 1e-2 * abs(float(ref))


def _deconv_model(kernel: int, stride: int) -> onnx.ModelProto:
    rng = np.random.default_rng(1)
    w = numpy_helper.from_array(rng.standard_normal((3, 5, kernel, kernel)).astype(np.float32), "w")
    b = numpy_helper.from_array(rng.standard_normal(5).astype(np.float32), "b")
    node = helper.make_node("ConvTranspose", ["x", "w", "b"], ["y"], name="up", kernel_shape=[kernel, kernel],
                            strides=[stride, stride])
    g = helper.make_graph([node], "up", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4, 6])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], [w, b])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_stride_deconv_rewrite_is_the_same_arithmetic():
    x = {"x": np.random.default_rng(2).standard_normal((1, 3, 4, 6)).astype(np.float32)}
    for kernel in (2, 4):  # 2x2 / 4x4 kernels at their own stride: non-overlapping
        model = _deconv_model(kernel, kernel)
        ref = Q.run_all(model.SerializeToString(), [x])[0]["y"]
        assert GS.deconvs_as_pixel_shuffle(model) == 1
        assert [n.op_type for n in model.graph.node] == ["Conv", "DepthToSpace"]
        got = Q.run_all(model.SerializeToString(), [x])[0]["y"]
        assert got.shape == ref.shape == (1, 5, 4 * kernel, 6 * kernel)
        np.testing.assert_allclose(got, ref, atol=1e-5, rtol=1e-5)
    overlapping = _deconv_model(3, 2)
    assert GS.deconvs_as_pixel_shuffle(overlapping) == 0 and overlapping.graph.node[0].op_type == "ConvTranspose"


# --- a deliberately broken variant --------------------------------------------------------------------
def _logits_model(scale: float = 1.0) -> onnx.ModelProto:
    """frames (B,20,135) -> Flatten -> Gemm -> logits (B,36): the action contract's I/O, seeded weights.

    Logits within about +-2 on the synthetic clips. One 2700-long dot product of a per-tensor u8 input
    is the worst case for input rounding: its drift grows with the weights' scale.
    """
    rng = np.random.default_rng(3)
    w = numpy_helper.from_array((rng.standard_normal((2700, 36)) * 0.02 * scale).astype(np.float32), "w")
    b = numpy_helper.from_array(np.zeros(36, np.float32), "b")
    nodes = [helper.make_node("Flatten", ["frames"], ["f"], name="flat"),
             helper.make_node("Gemm", ["f", "w", "b"], ["logits"], name="fc")]
    g = helper.make_graph(nodes, "logits", [helper.make_tensor_value_info("frames", TensorProto.FLOAT, ["B", 20, 135])],
                          [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["B", 36])], [w, b])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_broken_variant_is_rejected_and_forced_one_recorded():
    clips = Q.synthetic_action_feeds(6)
    broken = lambda m: _logits_model(scale=1.5)  # noqa: E731 - every logit 1.5x the fp32 one
    with pytest.raises(V.VariantError, match="logits_max_abs"):
        V.derive(_logits_model(), "action", "int8", clips[:4], clips[4:], convert=broken)
    _, drift = V.derive(_logits_model(), "action", "int8", clips[:4], clips[4:], convert=broken, force=True)
    d = drift.as_dict()
    assert d["forced"] and d["accepted"] and d["metrics"]["logits_max_abs"] > 0.1
    # the real int8 conversion of the same graph stays within bounds and runs an integer Gemm
    q, drift = V.derive(_logits_model(), "action", "int8", clips[:4], clips[4:])
    check_drift("toy Gemm 2700x36 int8", drift.as_dict())
    assert "QuantizeLinear" in op_types(q)
    assert drift.kernels.get("QGemm", 0) + drift.kernels.get("MatMulIntegerToFloat", 0) >= 1


# --- every stage through the writer with a VariantPlan (seeded stand-ins) ------------------------------
@pytest.fixture(scope="module")
def calib_frames() -> Q.CalibrationFrames:
    return Q.load_calibration_frames(SAMPLE_VIDEO, 8)  # 6 calibrate, 2 measure drift


TINY_STAGES = ("depth", "pose", "action", "detector", "frame")


@pytest.fixture(scope="module", params=["int8", "fp16"])
def tiny_variant_dir(request, tmp_path_factory, calib_frames):
    out = tmp_path_factory.mktemp(f"tiny-{request.param}")
    plan = V.VariantPlan(request.param, calib_frames, force=True, log=quiet)
    stages = {s.contract.stage: s for s in tiny_stages()[0]}
    results = [export_stage(stages[n], out, log=quiet, variant=plan) for n in TINY_STAGES]
    write_manifest(out, results)
    return out, request.param, plan


def test_variant_folder_has_manifest_precision_drift_and_metadata(tiny_variant_dir):
    out, precision, _ = tiny_variant_dir
    doc = json.loads((out / C.MANIFEST_NAME).read_text())
    files = {e["stage"]: e for e in doc["files"]}
    assert set(files) == set(TINY_STAGES)
    for stage, e in files.items():
        assert e["file"] == f"{stage}.onnx" and e["precision"] == precision
        drift = e["drift"]
        assert set(drift["bounds"]) == {b.metric for b in D.BOUNDS[stage]}
        assert set(drift["bounds"]) <= set(drift["metrics"]) and drift["samples"] >= 2
        assert drift["accepted"] and drift["within_bounds"] == all(
            b.holds(drift["metrics"][b.metric]) for b in D.BOUNDS[stage])
        m = meta(out / e["file"])
        assert m[META_PRECISION] == precision and set(C.REQUIRED_META) <= set(m)
        # contract 1.1: the CPU the drift was measured on, and the int8 format, in metadata and manifest alike
        validated = json.loads(json.dumps({**cpu_info(), "onnxruntime": onnxruntime.__version__}))
        assert json.loads(m[C.META_VALIDATED_CPU]) == e["validated_cpu"] == validated
        if precision == "int8":
            opsets = onnx.load(str(out / e["file"]), load_external_data=False).opset_import
            assert {o.domain for o in opsets} <= {"", "com.microsoft"}  # loadable by older onnxruntime
            assert json.loads(m[C.META_INT8_FORMAT]) == e["int8_format"] == DEFAULT_FORMAT.describe()
            assert e["int8_format"]["saturation_free"] and e["int8_format"]["weight_range"] == [-64, 64]
        else:
            assert C.META_INT8_FORMAT not in m and "int8_format" not in e
        model = onnx.load(str(out / e["file"]))
        assert [i.name for i in model.graph.input] == [t.name for t in C.STAGES[stage].inputs]
        assert all(i.type.tensor_type.elem_type == TensorProto.FLOAT for i in model.graph.input)
        if precision == "int8":
            assert "QuantizeLinear" in op_types(model)
        else:
            assert any(i.data_type == TensorProto.FLOAT16 for i in model.graph.initializer)


def test_pose_is_calibrated_on_the_fp32_depth_maps_of_the_same_run(tiny_variant_dir, calib_frames):
    _, _, plan = tiny_variant_dir
    assert isinstance(plan.depth_model, bytes)  # the fp32 depth graph of this run, not the variant
    depth = Q.run_all(plan.depth_model, Q.depth_feeds(calib_frames.held_out))
    _, held = plan.feeds("pose", [t.name for t in C.POSE.inputs])
    np.testing.assert_array_equal(held[0]["depth"][0, 0], depth[0]["depth"][0])


def test_pose_calibration_depth_from_a_given_graph_or_the_fallback(tiny_variant_dir, calib_frames, tmp_path):
    _, _, plan = tiny_variant_dir
    given = tmp_path / "depth.onnx"
    given.write_bytes(plan.depth_model)
    names = [t.name for t in C.POSE.inputs]
    from_file = V.VariantPlan("int8", calib_frames, depth_model=given, log=quiet)
    np.testing.assert_array_equal(from_file.feeds("pose", names)[1][0]["depth"], plan.feeds("pose", names)[1][0]["depth"])
    fallback = V.VariantPlan("int8", calib_frames, log=quiet)
    _, held = fallback.feeds("pose", names)
    np.testing.assert_array_equal(held[0]["depth"], Q.fallback_depth(calib_frames.held_out[0]))
    assert any("stand-in depth" in n for n in fallback.notes["pose"])


def test_runtime_opens_the_variant_folder_unchanged(tiny_variant_dir):
    from runtime.session import open_stage, read_manifest

    out, precision, _ = tiny_variant_dir
    manifest = read_manifest(out)
    for stage in TINY_STAGES:
        s = open_stage(out, stage, manifest, "cpu", 1)
        assert s.metadata[META_PRECISION] == precision


def test_sharp_run_warns_once_when_this_cpu_lacks_a_validated_feature(tiny_variant_dir, tmp_path, monkeypatch,
                                                                     capsys):
    from runtime.cli import main as sharp_run
    from runtime.core import cpu

    out, precision, _ = tiny_variant_dir
    # the tiny variants are forced beyond their drift bounds, so their canaries fail by design: --verify never
    args = [str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(out), "--window", "8",
            "--stride", "8", "--verify", "never"]
    assert sharp_run(args + ["--out", str(tmp_path / "here")]) == 0  # the CPU the drift was measured on
    assert "warning" not in capsys.readouterr().err
    check = json.loads((tmp_path / "here" / "summary.json").read_text())["cpu_check"]
    assert check["warning"] is None and len(check["files"]) == 4 and not any(f["missing"] for f in check["files"])
    had = sorted(k for k, v in cpu_info()["features"].items() if v)
    if not had:
        pytest.skip("this CPU has none of runtime.core.cpu.FEATURE_FLAGS, so no CPU can lack one of them")
    bare = {"model": "a CPU without any listed ISA extension", "machine": "x86_64", "integer_dot": "unknown",
            "features": {k: False for k in cpu.FEATURE_FLAGS}}
    monkeypatch.setattr(cpu, "cpu_info", lambda: bare)
    assert sharp_run(args + ["--out", str(tmp_path / "there")]) == 0
    lines = [x for x in capsys.readouterr().err.splitlines() if "warning" in x]
    summary = json.loads((tmp_path / "there" / "summary.json").read_text())["cpu_check"]
    assert len(lines) == 1 and lines[0] == f"sharp-run: warning: {summary['warning']}"
    assert f"validated on a CPU with {', '.join(had)}, which this CPU" in lines[0]
    assert "exact on every CPU" in lines[0] and "re-export" not in lines[0]
    assert all(f["missing"] == had for f in summary["files"])
    assert {f["int8_format"] for f in summary["files"]} == ({DEFAULT_FORMAT.name} if precision == "int8" else {None})


# --- full-size pose: drift, kernels -------------------------------------------------------------------
@pytest.fixture(scope="module")
def pose_fp32() -> onnx.ModelProto:
    """The untrained full-size pose graph, traced and simplified in memory (no parity run)."""
    from export.pose import build
    from export.writer import simplify, trace

    (stage,) = build(argparse.Namespace())
    return simplify(trace(stage), stage.contract)[0]


@pytest.fixture(scope="module")
def pose_feeds(calib_frames) -> tuple[list, list]:
    cam = Q.camera(SAMPLE_CAM, calib_frames.frame_size)
    depth = [Q.fallback_depth(f) for f in calib_frames.calibration[:3] + calib_frames.held_out[:1]]
    feeds = Q.pose_feeds(calib_frames.calibration[:3] + calib_frames.held_out[:1], depth, cam)
    return feeds[:3], feeds[3:]


def numpy_uv(heatmaps: np.ndarray, size_wh: tuple[float, float]) -> np.ndarray:
    """Soft-argmax in float64 (sharp_ref.geometry's definition), pixels of a W x H frame."""
    h = heatmaps.astype(np.float64)
    col, row = h.sum(-2), h.sum(-1)
    total = col.sum(-1)
    x = (col * np.arange(h.shape[-1])).sum(-1) / (total * h.shape[-1])
    y = (row * np.arange(h.shape[-2])).sum(-1) / (total * h.shape[-2])
    return np.stack([x * size_wh[0], y * size_wh[1]], -1)


def assert_tail_is_fp32(model: onnx.ModelProto, feeds: list) -> None:
    """uv from the variant graph equals float64 soft-argmax of the variant's own heatmaps (fp32 noise)."""
    (out,) = Q.run_all(model.SerializeToString(), feeds[:1])
    w, h = feeds[0]["image_size"][0]
    np.testing.assert_allclose(out["uv"], numpy_uv(out["heatmaps"], (w, h)), atol=2e-3)


@pytest.mark.slow
def test_int8_pose_runs_integer_kernels_within_bounds(pose_fp32, pose_feeds):
    q, drift = V.derive(pose_fp32, "pose", "int8", *pose_feeds, force=True)
    d = drift.as_dict()
    print("pose int8 drift", d["metrics"], "kernels", d["kernels"])
    check_drift(f"pose int8 {DEFAULT_FORMAT.name} (EfficientNetV2-S)", d)
    # kernels onnxruntime ran (from its profile; no timing is asserted): every conv and deconv of the fp32
    # graph (the deconvs as 1x1 convs) ran as an integer QLinearConv and none as a float Conv; SiLU's
    # sigmoid and product and the handedness/z heads ran as integer kernels too
    k = d["kernels"]
    convs = sum(n.op_type in ("Conv", "ConvTranspose") for n in pose_fp32.graph.node)
    assert convs >= 172 + 6 and k.get("QLinearConv", 0) >= convs
    assert "Conv" not in k and "ConvTranspose" not in k
    assert k.get("QLinearSigmoid", 0) >= 1 and k.get("QLinearMul", 0) >= 1
    assert k.get("QGemm", 0) + k.get("MatMulIntegerToFloat", 0) >= 1
    # masking (ReduceMax, GreaterOrEqual) and soft-argmax (ReduceSum) read float tensors, never a DequantizeLinear
    dequantized = {n.output[0] for n in q.graph.node if n.op_type == "DequantizeLinear"}
    tail = [n for n in q.graph.node if n.op_type in ("ReduceSum", "ReduceMax", "GreaterOrEqual")]
    assert len(tail) >= 3 and not any(set(n.input) & dequantized for n in tail)
    assert all(n.op_type != "QuantizeLinear" or n.input[0] not in ("uv", "xyz", "z") for n in q.graph.node)
    assert_tail_is_fp32(q, pose_feeds[1])


@pytest.mark.slow
def test_fp16_pose_runs_on_cpu_within_bounds(pose_fp32, pose_feeds):
    half, drift = V.derive(pose_fp32, "pose", "fp16", [], pose_feeds[1])
    d = drift.as_dict()
    print("pose fp16 drift", d["metrics"])
    check_drift("pose fp16 (EfficientNetV2-S)", d)
    assert d["metrics"]["uv_max_px"] < 0.05, d["metrics"]  # the fp32 tail: uv in fp16 would step 0.5 px
    assert_tail_is_fp32(half, pose_feeds[1])
    # soft-argmax sums reach ~2e6: they must have stayed fp32, while the trunk's convs are fp16
    typed = onnx.shape_inference.infer_shapes(half)
    dtype = {v.name: v.type.tensor_type.elem_type for v in list(typed.graph.value_info) + list(typed.graph.input)}
    sums = [n for n in half.graph.node if n.op_type == "ReduceSum"]
    assert sums and all(dtype.get(n.input[0]) == TensorProto.FLOAT for n in sums)
    convs = [n for n in half.graph.node if n.op_type == "Conv"]
    assert sum(dtype.get(n.input[0]) == TensorProto.FLOAT16 for n in convs) >= len(convs) - 2


# --- the CLI ------------------------------------------------------------------------------------------------
ORT_VERSION = tuple(int(x) for x in onnxruntime.__version__.split(".")[:2])
needs_ort_1_32 = pytest.mark.skipif(
    ORT_VERSION < (1, 32),
    reason=f"onnxruntime {onnxruntime.__version__} < 1.32: its fused int8 kernels put the action transformer's "
    "logits 0.13-0.16 from fp32 (measured with 1.17, 1.20, 1.26 and 1.31; 1.32 and the same QDQ graph run "
    "unfused: 0.06), beyond the 0.1 bound, so sharp-export refuses the variant; 1.17 also writes int8 weights "
    "for per-channel tensors, so no u8u8 variant can be made there")


def run_cli(*argv: str) -> int:
    from export.cli import main

    return main(list(argv))


@needs_ort_1_32
def test_cli_action_int8_then_rejection_and_force(tmp_path, monkeypatch, capsys):
    out = tmp_path / "models-int8"
    common = ["--stages", "action", "--quantize", "int8", "--calib-data", str(SAMPLE_VIDEO),
              "--calib-frames", "8", "--out", str(out)]
    assert run_cli(*common) == 0
    entry = json.loads((out / C.MANIFEST_NAME).read_text())["files"][0]
    assert entry["precision"] == "int8" and entry["drift"]["accepted"] and not entry["drift"]["forced"]
    check_drift(f"action int8 {DEFAULT_FORMAT.name} (CLI, synthetic clips)", entry["drift"])
    assert any("synthetic" in n for n in entry["drift"]["notes"])  # no pose in this run
    assert entry["int8_format"]["name"] == DEFAULT_FORMAT.name and entry["int8_format"]["saturation_free"]
    assert meta(out / "action.onnx")[META_PRECISION] == "int8"
    # a bound no variant can meet: rejected, nothing new written, one clear message
    from runtime.stages import STAGES

    monkeypatch.setitem(STAGES, "action", dataclasses.replace(STAGES["action"],
                                                               drift_bounds=(D.Bound("logits_max_abs", 0.0, "max"),)))
    (out / "action.onnx").unlink()
    capsys.readouterr()
    assert run_cli(*common) == 1
    err = capsys.readouterr().err
    assert "beyond its bounds" in err and "--force-variant" in err and "Traceback" not in err
    assert not (out / "action.onnx").exists()
    assert run_cli(*common, "--force-variant") == 0
    entry = json.loads((out / C.MANIFEST_NAME).read_text())["files"][0]
    assert entry["drift"]["forced"] and not entry["drift"]["within_bounds"]


@needs_ort_1_32
def test_cli_int8_format_option(tmp_path):
    out = tmp_path / "u8u8"
    assert run_cli("--stages", "action", "--quantize", "int8", "--int8-format", "u8u8", "--calib-data",
                   str(SAMPLE_VIDEO), "--calib-frames", "8", "--out", str(out)) == 0
    entry = json.loads((out / C.MANIFEST_NAME).read_text())["files"][0]
    assert entry["int8_format"]["name"] == "u8u8" and entry["int8_format"]["weights"] == "uint8"
    check_drift("action int8 u8u8 (CLI, synthetic clips)", entry["drift"])
    with pytest.raises(SystemExit, match="--int8-format needs --quantize int8"):
        run_cli("--stages", "action", "--int8-format", "u8u8", "--out", str(tmp_path))


def test_cli_refuses_contradictory_or_missing_options(tmp_path):
    with pytest.raises(SystemExit, match="--calib-data"):
        run_cli("--stages", "action", "--quantize", "int8", "--out", str(tmp_path))
    with pytest.raises(SystemExit, match="one of"):
        run_cli("--stages", "action", "--quantize", "int8", "--precision", "fp16", "--calib-data",
                str(SAMPLE_VIDEO), "--out", str(tmp_path))
    assert run_cli("--stages", "action", "--quantize", "int8", "--calib-data", str(tmp_path / "nope.mp4"),
                   "--out", str(tmp_path)) == 1
