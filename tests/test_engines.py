"""The engine layer: selection, OpenVINO against onnxruntime on the sample, the compiled-model cache, the
bf16 refusal and bf16 verification, onnx-free metadata reading, and sharp-bench side by side.

Tests that run OpenVINO skip with a reason where the `openvino` extra is not installed; the rest (the
table, the refusals, the metadata reader, the judging rules) run on every install.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

import runtime.core.cpu
from runtime.check_cli import main as check_main
from runtime.cli import main as run_main
from runtime.core import drift as D
from runtime.core import parity as P
from runtime.engines import (
    ENGINES,
    EngineOptions,
    check_choice,
    engine_for,
    label_of,
    parse_label,
)
from runtime.engines import openvino_engine as OV
from runtime.engines.cache import folder_name
from runtime.engines.onnx_metadata import OnnxMetadataError, read_metadata
from runtime.engines.onnxruntime_engine import session_options
from runtime.session import RuntimeModelError, open_stage, read_manifest
from runtime.verify import judged_bounds
from tests.model_fixtures import SAMPLE_CAM, SAMPLE_VIDEO, copy_models, tiny_models

HAVE_OPENVINO = importlib.util.find_spec("openvino") is not None
needs_openvino = pytest.mark.skipif(not HAVE_OPENVINO, reason="the openvino extra is not installed "
                                    "(pip install -e '.[openvino]')")
needs_bf16 = pytest.mark.skipif(not runtime.core.cpu.has_bf16(), reason="this CPU has neither AMX nor AVX512-BF16")
SKYLAKE = {"model": "Intel(R) Xeon(R) Gold 6148 CPU @ 2.40GHz", "machine": "x86_64", "integer_dot": "pmaddubsw",
           "features": {k: k in ("avx2", "avx512f", "avx512bw") for k in runtime.core.cpu.FEATURE_FLAGS}}


@pytest.fixture(scope="module")
def models() -> Path:
    return tiny_models().models_dir


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def sharp_run(capsys, models: Path, out: Path, *extra: str) -> tuple[int, str]:
    rc = run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(models), "--out", str(out),
                   "--no-progress", *extra])
    return rc, capsys.readouterr().err


# --- selection --------------------------------------------------------------------------------------------
def test_every_provider_choice_maps_to_one_engine_module():
    assert ENGINES == {"cpu": "runtime.engines.onnxruntime_engine", "cuda": "runtime.engines.onnxruntime_engine",
                       "tensorrt": "runtime.engines.onnxruntime_engine", "openvino": "runtime.engines.openvino_engine"}
    assert engine_for("openvino").NAME == "openvino" and engine_for("cuda").NAME == "onnxruntime"
    with pytest.raises(RuntimeModelError, match="unknown provider 'npu'; choose from cpu, cuda, tensorrt, openvino"):
        engine_for("npu")
    assert parse_label("openvino-bf16") == ("openvino", EngineOptions(precision_hint="bf16"))
    assert parse_label("cpu") == ("cpu", EngineOptions())
    assert label_of("openvino", EngineOptions(precision_hint="bf16")) == "openvino-bf16"
    with pytest.raises(RuntimeModelError, match="unknown precision 'fp8'"):
        parse_label("openvino-fp8")


def test_onnxruntime_sessions_describe_their_engine_and_take_no_precision_hint(models):
    manifest = read_manifest(models)
    sess = open_stage(models, "pose", manifest, "cpu", 1)
    assert sess.engine == {"name": "onnxruntime", "version": ort.__version__, "device": "CPU",
                           "inference_precision": "fp32", "cache": None}
    assert sess.describe()["engine"] is sess.engine and sess.judge == "recorded" and not sess.reduced_precision
    with pytest.raises(RuntimeModelError, match="--precision-hint is for --provider openvino only"):
        check_choice("cpu", EngineOptions(precision_hint="f32"))


def test_precision_hint_on_onnxruntime_is_one_clear_error(models, tmp_path, capsys):
    out = tmp_path / "out"
    rc, err = sharp_run(capsys, models, out, "--precision-hint", "bf16")
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("sharp-run: error: --precision-hint is for")
    assert not out.exists()


def test_the_one_session_options_function_sets_spinning_and_denormals():
    so = session_options(2)
    assert so.intra_op_num_threads == 2
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"  # the measured choice
    assert so.get_session_config_entry("session.set_denormal_as_zero") == "0"
    assert session_options(1, allow_spinning=True).get_session_config_entry("session.intra_op.allow_spinning") == "1"


# --- metadata without onnx ----------------------------------------------------------------------------------
def test_metadata_reader_matches_onnxruntime_on_every_file(models):
    names = [e["file"] for e in json.loads((models / "manifest.json").read_text())["files"]]
    assert len(names) == 5
    for name in names:
        want = dict(ort.InferenceSession(str(models / name), providers=["CPUExecutionProvider"])
                    .get_modelmeta().custom_metadata_map)
        got = read_metadata(models / name)
        assert got == want and got["sharp.stage"] == name.removesuffix(".onnx")


def test_metadata_reader_refuses_truncated_and_foreign_files(models, tmp_path):
    data = (models / "pose.onnx").read_bytes()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(OnnxMetadataError, match="past the end"):
        read_metadata(cut)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x0f" * 64)  # wire type 7 does not exist
    with pytest.raises(OnnxMetadataError):
        read_metadata(junk)


# --- judging other engines ------------------------------------------------------------------------------------
def test_judged_bounds_known_answers():
    parity = (D.Bound("heatmaps", 4e-6, "max"), D.Bound("uv", 1.6e-3, "max"), D.Bound("xyz", 9e-6, "max"),
              D.Bound("z", 9e-6, "max"))
    assert judged_bounds("pose", "parity", parity, "recorded") == ("parity", parity)
    assert judged_bounds("pose", "parity", parity, "drift") == ("drift", D.POSE_BOUNDS)
    kind, bounds = judged_bounds("pose", "parity", parity, "engine")
    assert kind == "engine"
    assert [b.describe() for b in bounds] == ["heatmaps <= 4e-06", "z <= 9e-06", "uv_max_px <= 2", "xyz_max_mm <= 20"]
    depth = (D.Bound("depth", 3e-4, "max"),)
    assert judged_bounds("depth", "parity", depth, "engine") == ("engine", depth)  # nothing reduced there
    variant = D.DEPTH_BOUNDS  # an int8 file's own drift canary keeps its bounds on any engine
    assert judged_bounds("depth", "drift", variant, "drift") == ("drift", variant)
    assert set(P.REDUCTION_FIELDS) == {"uv", "xyz"}


# --- bf16 refusal (no openvino needed: refused before it is imported) -------------------------------------------
def test_bf16_is_refused_where_the_cpu_has_neither_amx_nor_avx512_bf16(models, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(runtime.core.cpu, "cpu_info", lambda: SKYLAKE)
    assert runtime.core.cpu.has_bf16() is False
    out = tmp_path / "out"
    rc, err = sharp_run(capsys, models, out, "--provider", "openvino", "--precision-hint", "bf16")
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err
    assert lines[0] == ("sharp-run: error: --precision-hint bf16 needs a CPU with AMX or AVX512-BF16; this CPU "
                        "(Intel(R) Xeon(R) Gold 6148 CPU @ 2.40GHz) has neither, so bf16 would be emulated or fall "
                        "back: use --precision-hint f32")
    assert not out.exists()
    assert check_main([str(models), "--provider", "openvino", "--precision-hint", "bf16"]) == 1
    assert "needs a CPU with AMX or AVX512-BF16" in capsys.readouterr().err
    features = dict(SKYLAKE["features"], avx512_bf16=True)  # Cooper Lake: AVX512-BF16 without AMX
    monkeypatch.setattr(runtime.core.cpu, "cpu_info", lambda: {**SKYLAKE, "features": features})
    assert runtime.core.cpu.has_bf16() and OV.bf16_refusal() is None


def test_a_missing_openvino_package_is_one_clear_error(models, tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino -> ImportError
    monkeypatch.setattr(OV, "_CORE", None)
    rc, err = sharp_run(capsys, models, tmp_path / "out", "--provider", "openvino")
    assert rc == 1 and err.strip() == ("sharp-run: error: provider openvino needs the openvino package "
                                       "(pip install 'sharp-edge[openvino]')")


# --- OpenVINO ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ov_pair(models, tmp_path_factory):
    """sharp-run on the sample with onnxruntime CPU and with OpenVINO f32 (a fresh models copy: a cold cache)."""
    if not HAVE_OPENVINO:
        pytest.skip("the openvino extra is not installed")
    d = tmp_path_factory.mktemp("ov")
    folder = copy_models(models, d / "m", stages=("depth", "pose", "action", "detector"))
    assert run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(folder), "--out",
                     str(d / "ort"), "--window", "8", "--stride", "4", "--no-progress"]) == 0
    assert run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(folder), "--out",
                     str(d / "ov"), "--window", "8", "--stride", "4", "--no-progress", "--provider", "openvino"]) == 0
    return folder, d / "ort", d / "ov"


@needs_openvino
def test_openvino_outputs_equal_onnxruntime_within_fp32_tolerances(ov_pair):
    _, ort_out, ov_out = ov_pair
    a, b = read_jsonl(ort_out / "frames.jsonl"), read_jsonl(ov_out / "frames.jsonl")
    assert len(a) == len(b) == 32
    objects = 0
    for x, y in zip(a, b):
        for hand in ("left", "right"):
            hx, hy = x["hands"][hand], y["hands"][hand]
            # presence is a softmax of handedness logits (fp32 parity bound ~1e-4 logit), rounded to 1e-6
            assert abs(hx["presence"] - hy["presence"]) <= 1e-4 and hx["present"] == hy["present"]
            # uv/xyz from the 1.2 soft-argmax (marginals that no engine can merge into one 16,384-term sum):
            # measured <= 3e-4 px / 2e-4 mm here (frames.jsonl keeps 4 decimals); 0.1 px with the older graph
            assert np.abs(np.subtract(hx["uv"], hy["uv"])).max() <= 1e-3
            assert np.abs(np.subtract(hx["xyz_mm"], hy["xyz_mm"])).max() <= 1e-3
        assert (x["object"] is None) == (y["object"] is None)
        if x["object"] is not None:
            objects += 1
            assert x["object"]["label_id"] == y["object"]["label_id"]
            assert np.abs(np.subtract(x["object"]["box_xyxy"], y["object"]["box_xyxy"])).max() <= 0.02
            assert abs(x["object"]["score"] - y["object"]["score"]) <= 1e-4
    assert objects > 0  # the comparison covered detections, not only empty frames
    acts_a, acts_b = read_jsonl(ort_out / "actions.jsonl"), read_jsonl(ov_out / "actions.jsonl")
    assert len(acts_a) == len(acts_b) == 7
    for p, q in zip(acts_a, acts_b):
        assert p["label_id"] == q["label_id"] and abs(p["probability"] - q["probability"]) <= 1e-5
        assert [t["label_id"] for t in p["top5"]] == [t["label_id"] for t in q["top5"]]


@needs_openvino
def test_openvino_summary_names_engine_version_device_precision_and_verifies(ov_pair):
    import openvino

    _, _, ov_out = ov_pair
    s = json.loads((ov_out / "summary.json").read_text())
    e = s["engine"]
    assert e["name"] == "openvino" and e["version"] == openvino.__version__.split("-")[0]
    assert e["device"] == OV.core().get_property("CPU", "FULL_DEVICE_NAME")
    assert e["inference_precision"] == {"depth": "fp32", "pose": "fp32", "action": "fp32", "detector": "fp32"}
    assert e["compiled_shapes"] == {"depth": "static batch 1", "pose": "dynamic", "action": "static batch 1",
                                    "detector": "static batch 1"}
    for m in s["models"].values():
        assert m["engine"]["name"] == "openvino" and m["providers"] == ["OpenVINO CPU (f32)"]
    # --verify auto checks every file on an engine other than the exporter's: a 1.2 file by its recorded
    # fp32 parity bounds, uv and xyz included
    files = {f["file"]: f for f in s["verification"]["files"]}
    assert set(files) == {"depth.onnx", "pose.onnx", "action.onnx", "detector.onnx"}
    assert all(f["passed"] and f["provider"] == "openvino" for f in files.values())
    assert files["pose.onnx"]["kind"] == "parity" and files["depth.onnx"]["kind"] == "parity"
    assert {m["metric"] for m in files["pose.onnx"]["metrics"]} == {"heatmaps", "handedness", "z", "uv", "xyz"}


@needs_openvino
def test_an_older_pose_file_is_judged_by_the_engine_rule_on_openvino(models, tmp_path):
    """A pose file without 1.2's order-robust soft-argmax: OpenVINO may merge its reductions, so its uv/xyz
    are held to the drift bounds there (runtime.core.parity.REDUCTION_FIELDS); onnxruntime keeps the recorded ones."""
    from runtime.session import open_stage, read_manifest
    from tests.test_sharp_run import restamp

    folder = copy_models(models, tmp_path / "m", stages=("pose",))
    restamp(folder, "pose.onnx", "pose", lambda f: f.pop("soft_argmax"), version="1.1")
    manifest = read_manifest(folder)
    assert open_stage(folder, "pose", manifest, "openvino", 1).judge == "engine"
    assert open_stage(folder, "pose", manifest, "cpu", 1).judge == "recorded"
    assert open_stage(models, "pose", read_manifest(models), "openvino", 1).judge == "recorded"  # a 1.2 file


@needs_openvino
def test_second_start_reuses_the_compiled_models_and_says_so(ov_pair, tmp_path, capsys):
    folder, _, ov_out = ov_pair
    first = json.loads((ov_out / "summary.json").read_text())["engine"]["cache"]
    assert {c["state"] for c in first.values()} == {"written"}  # the fixture's run met an empty cache
    blobs = {name: [f for f in c["files"] if f.endswith(".blob")] for name, c in first.items()}
    assert all(len(b) == 1 for b in blobs.values())
    for name, c in first.items():
        sha = json.loads((folder / "manifest.json").read_text())
        digest = next(e["sha256"] for e in sha["files"] if e["file"] == name)
        assert Path(c["dir"]).parent == folder / ".sharp-cache" / "openvino"
        assert Path(c["dir"]).name.startswith(digest[:16] + "-cpu-f32-t")  # keyed by file sha256 and settings
    before = {p: p.stat().st_mtime_ns for p in (folder / ".sharp-cache").rglob("*.blob")}
    rc, err = sharp_run(capsys, folder, tmp_path / "again", "--provider", "openvino")
    assert rc == 0
    assert "sharp-run: compiled-model cache reused for pose.onnx, depth.onnx, action.onnx, detector.onnx" in err
    again = json.loads((tmp_path / "again" / "summary.json").read_text())["engine"]["cache"]
    assert {c["state"] for c in again.values()} == {"reused"}
    assert {p: p.stat().st_mtime_ns for p in (folder / ".sharp-cache").rglob("*.blob")} == before  # not rewritten
    # other settings are another folder: a second thread count compiles anew, beside the first
    rc, err = sharp_run(capsys, folder, tmp_path / "t1", "--provider", "openvino", "--threads", "1",
                        "--verify", "never")
    assert rc == 0 and "cache written for" in err
    t1 = json.loads((tmp_path / "t1" / "summary.json").read_text())["engine"]["cache"]["pose.onnx"]["dir"]
    assert "-t1-" in Path(t1).name and t1 != first["pose.onnx"]["dir"]


@needs_openvino
def test_cache_dir_and_an_unusable_cache_root(models, tmp_path, capsys):
    folder = copy_models(models, tmp_path / "m", stages=("pose", "action"))
    cache = tmp_path / "cache"
    rc, err = sharp_run(capsys, folder, tmp_path / "o1", "--provider", "openvino", "--no-depth", "--cache-dir",
                        str(cache), "--verify", "never")
    assert rc == 0 and len(list((cache / "openvino").glob("*/*.blob"))) == 2
    assert not (folder / ".sharp-cache").exists()
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    rc, err = sharp_run(capsys, folder, tmp_path / "o2", "--provider", "openvino", "--no-depth", "--cache-dir",
                        str(blocker), "--verify", "never")
    assert rc == 0 and "compiled-model cache disabled for pose.onnx, action.onnx (cannot create" in err
    states = json.loads((tmp_path / "o2" / "summary.json").read_text())["engine"]["cache"]
    assert {c["state"] for c in states.values()} == {"disabled"}


def test_cache_folder_names_are_file_safe_and_ordered():
    assert folder_name("ab" * 32, {"device": "cpu", "precision": "bf16", "v": "ov2026.5.0", "x": "a/b c"}) == \
        "abababababababab-cpu-bf16-ov2026.5.0-a_b_c"


@needs_openvino
def test_openvino_io_shapes_read_like_onnxruntime(models):
    manifest = read_manifest(models)
    for stage in ("depth", "pose", "action", "detector", "frame"):
        a = open_stage(models, stage, manifest, "cpu", 1)
        b = open_stage(models, stage, manifest, "openvino", 1, options=EngineOptions(cache_dir=None))
        assert [(i.name, i.shape) for i in a.session.get_inputs()] == [(i.name, i.shape) for i in b.session.get_inputs()]
        assert [o.name for o in a.session.get_outputs()] == [o.name for o in b.session.get_outputs()]


@needs_openvino
def test_batch_one_graphs_compile_static_and_other_batches_switch_to_the_file_as_it_is(models):
    """Batch-only graphs run a static batch-1 compile; a batch-3 call recompiles the dynamic file once, and both
    answer like onnxruntime. The pose graph (a depth map of any size) stays dynamic."""
    assert OV.batch_one_shapes({"frames": ["batch", 20, 135]}) == {"frames": [1, 20, 135]}
    assert OV.batch_one_shapes({"image": ["batch", 3, 512, 512], "depth": ["batch", 1, "depth_h", "depth_w"]}) is None
    assert OV.batch_one_shapes({"threshold": [1], "images": ["batch", 3, 640, 640]}) == \
        {"threshold": [1], "images": [1, 3, 640, 640]}
    manifest = read_manifest(models)
    assert open_stage(models, "pose", manifest, "openvino", 1,
                      options=EngineOptions(cache_dir=None)).engine["shapes"] == "dynamic"
    ref = open_stage(models, "action", manifest, "cpu", 1).session
    ov = open_stage(models, "action", manifest, "openvino", 1, options=EngineOptions(cache_dir=None))
    assert ov.engine["shapes"] == "static batch 1" and ov.session.shapes == "static batch 1"
    assert [i.shape for i in ov.session.get_inputs()] == [["batch", 20, 135]]  # the file's shapes, as onnxruntime
    frames = np.random.default_rng(3).standard_normal((3, 20, 135)).astype(np.float32)
    for batch in (frames[:1], frames, frames[1:2]):
        want = ref.run(None, {"frames": batch})[0]
        got = ov.session.run(None, {"frames": batch})[0]
        assert got.shape == want.shape == (len(batch), 36)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
    assert ov.session.shapes == ov.engine["shapes"] == "dynamic"  # switched once, at the batch-3 call, and stays
    with pytest.raises(ValueError, match="float64"):
        ov.session.run(None, {"frames": frames.astype(np.float64)})
    for wrong in ((1, 20, 134), (2, 21, 135), (20, 135)):  # never the last call's answer, never a native crash
        with pytest.raises(ValueError, match=r"has shape .* the model takes \['batch', 20, 135\]"):
            ov.session.run(None, {"frames": np.zeros(wrong, np.float32)})
    with pytest.raises(ValueError, match="unknown outputs"):
        ov.session.run(["nope"], {"frames": frames[:1]})


@needs_openvino
def test_files_above_the_static_size_limit_compile_from_their_path(models, monkeypatch):
    monkeypatch.setattr(OV, "STATIC_MAX_BYTES", 0)
    ov = open_stage(models, "action", read_manifest(models), "openvino", 1, options=EngineOptions(cache_dir=None))
    assert ov.engine["shapes"] == "dynamic"
    with pytest.raises(ValueError, match="has shape"):
        ov.session.run(None, {"frames": np.zeros((1, 20, 134), np.float32)})
    assert ov.session.run(None, {"frames": np.zeros((2, 20, 135), np.float32)})[0].shape == (2, 36)


@needs_openvino
def test_a_file_that_cannot_take_its_declared_batch_one_shape_is_compiled_as_it_is(models, monkeypatch):
    monkeypatch.setattr(OV, "batch_one_shapes", lambda declared: {"frames": [1, 20, 134]})  # not the graph's
    ov = open_stage(models, "action", read_manifest(models), "openvino", 1, options=EngineOptions(cache_dir=None))
    assert ov.engine["shapes"] == "dynamic"
    frames = np.zeros((2, 20, 135), np.float32)
    assert ov.session.run(None, {"frames": frames})[0].shape == (2, 36)


# --- bf16 ---------------------------------------------------------------------------------------------------------
@needs_openvino
@needs_bf16
def test_bf16_runs_are_verified_by_the_drift_bounds_by_default(models, tmp_path, capsys):
    folder = copy_models(models, tmp_path / "m", stages=("depth", "pose", "action", "detector"))
    rc, err = sharp_run(capsys, folder, tmp_path / "out", "--provider", "openvino", "--precision-hint", "bf16")
    assert rc == 0, err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(s["engine"]["inference_precision"].values()) == {"bf16"} and s["engine"]["precision_hint"] == "bf16"
    files = {f["file"]: f for f in s["verification"]["files"]}
    assert len(files) == 4 and all(f["kind"] == "drift" and f["provider"] == "openvino-bf16" for f in files.values())
    assert {m["metric"] for m in files["pose.onnx"]["metrics"]} == {"uv_max_px", "xyz_max_mm"}
    assert {m["metric"] for m in files["depth.onnx"]["metrics"]} == {"mask_iou_min"}


@needs_openvino
@needs_bf16
def test_a_bf16_run_beyond_the_drift_bounds_stops_before_the_first_frame(models, tmp_path, capsys):
    from tests.test_verify import alter_weights

    folder = copy_models(models, tmp_path / "m", stages=("pose", "action"))
    alter_weights(folder, "action.onnx", 1.5)  # passes every hash and contract check; only the canary sees it
    out = tmp_path / "out"
    rc, err = sharp_run(capsys, folder, out, "--provider", "openvino", "--precision-hint", "bf16", "--no-depth")
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith("sharp-run: error: on-device verification failed for action.onnx (fp32, provider "
                               "openvino-bf16): logits_max_abs = ")
    assert "(bound <= 0.1)" in lines[0] and lines[0].endswith("(or run this engine with --precision-hint f32)")
    assert not out.exists()
    assert check_main([str(folder), "--provider", "openvino", "--precision-hint", "bf16"]) == 1
    report = capsys.readouterr()
    assert "FAIL action.onnx: logits_max_abs" in report.err and "provider openvino-bf16" in report.out


# --- sharp-bench side by side -----------------------------------------------------------------------------------
@needs_openvino
def test_bench_times_every_stage_under_each_engine_side_by_side(models, tmp_path):
    import cv2

    from runtime.bench import main as bench_main

    labels = "cpu,openvino" + (",openvino-bf16" if runtime.core.cpu.has_bf16() else "")
    rc = bench_main(["--models", str(models), "--providers", labels, "--stages", "pose,action", "--runs", "3",
                     "--min-seconds", "0", "--warmup", "1", "--quick-peak", "--out", str(tmp_path / "r.json"),
                     "--plot", str(tmp_path / "r.png")])
    assert rc == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    side = rep["engines"]
    assert side["columns"] == labels.split(",") and side["baseline"] == "cpu" and side["interleaved"]
    rows = {(r["stage"], r["provider"]): r for r in side["rows"]}
    assert set(rows) == {(s, c) for s in ("pose", "action") for c in labels.split(",")}
    for (stage, col), r in rows.items():
        assert r["runs"] == 3 and 0 < r["min_ms"] <= r["median_ms"]
        base = rows[(stage, "cpu")]["median_ms"]
        assert r["speedup_vs_cpu_fp32"] == pytest.approx(base / r["median_ms"])
        assert r["fraction_of_gemm_peak"] == pytest.approx(r["achieved_gflops"] / rep["gemm_peak"]["gflops_best"])
        assert r["engine"]["name"] == ("onnxruntime" if col == "cpu" else "openvino")
    assert rows[("pose", "openvino")]["vs_cpu_fp32"]["heatmaps"] < 1e-4  # same inputs, fp32 both
    assert rows[("action", "openvino")]["vs_cpu_fp32"]["argmax_agreement"] == 1.0
    assert [r["stage"] for r in rep["stages"]] == ["pose", "action"]  # the baseline in the usual rows
    assert set(side["engine_gemm_peaks"]) == set(labels.split(","))
    img = cv2.imread(str(tmp_path / "r.png"))
    assert img is not None and img.shape[1] == 1000


def test_bench_refuses_mixed_provider_options(models, capsys):
    from runtime.bench import main as bench_main

    assert bench_main(["--models", str(models), "--providers", "cpu,openvino", "--compare-torch"]) == 1
    assert "--providers replaces --provider" in capsys.readouterr().err
    assert bench_main(["--models", str(models), "--providers", "cpu,tpu"]) == 1
    assert "unknown provider 'tpu'" in capsys.readouterr().err


@needs_openvino
@pytest.mark.parametrize("lie, needle", [
    ({"INFERENCE_PRECISION_HINT": "bf16"}, "asked OpenVINO for CPU f32 but the compiled model runs on CPU in bf16"),
    ({"EXECUTION_DEVICES": ["GPU.0"]}, "asked OpenVINO for CPU f32 but the compiled model runs on GPU.0 in f32"),
])
def test_openvino_never_falls_back_silently(models, tmp_path, capsys, monkeypatch, lie, needle):
    """What the compiled model reports is checked: a precision or device other than the one asked is an error."""
    import openvino

    real = OV.core()

    class Compiled:
        def __init__(self, compiled):
            self.compiled = compiled

        def get_property(self, name):
            if name not in lie:
                return self.compiled.get_property(name)
            return getattr(openvino.Type, lie[name]) if name == "INFERENCE_PRECISION_HINT" else lie[name]

        def __getattr__(self, name):
            return getattr(self.compiled, name)

    class Core:
        available_devices = real.available_devices

        def compile_model(self, *args):
            return Compiled(real.compile_model(*args))

        def get_property(self, *args):
            return real.get_property(*args)

    monkeypatch.setattr(OV, "core", lambda: Core())
    out = tmp_path / "out"
    rc, err = sharp_run(capsys, models, out, "--provider", "openvino", "--cache-dir", str(tmp_path / "c"))
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("sharp-run: error: ") and needle in lines[0]
    assert "refusing to fall back silently" in lines[0] and not out.exists()
