"""sharp-bench: the report's fields, the GEMM-peak graph, the chart, and clear errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import onnxruntime as ort
import pytest

from runtime.bench import main
from runtime.gemm_peak import matmul_model
from tests.model_fixtures import SAMPLE_CAM, SAMPLE_VIDEO, tiny_models


def test_hand_encoded_matmul_model_is_valid_and_correct():
    import onnx

    onnx.checker.check_model(onnx.load_from_string(matmul_model(8)))
    sess = ort.InferenceSession(matmul_model(8), providers=["CPUExecutionProvider"])
    a, b = np.random.default_rng(0).standard_normal((2, 8, 8), dtype=np.float32)
    assert np.allclose(sess.run(None, {"A": a, "B": b})[0], a @ b, atol=1e-5)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    rc = main(["--models", str(tiny_models().models_dir), "--runs", "3", "--min-seconds", "0", "--warmup", "1",
               "--compare-torch",
               "--stages", "pose,action", "--quick-peak", "--video", str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM),
               "--out", str(d / "report.json"), "--plot", str(d / "report.png")])
    assert rc == 0
    return json.loads((d / "report.json").read_text()), d


def test_report_has_every_figure_with_its_limit(report):
    rep, _ = report
    assert rep["gemm_peak"]["gflops_best"] > 1.0 and rep["machine"]["threads"] >= 1
    rows = {r["stage"]: r for r in rep["stages"]}
    assert set(rows) == {"pose", "action"}
    for r in rows.values():
        assert r["runs"] >= 3 and 0 < r["min_ms"] <= r["median_ms"] <= r["p95_ms"]
        assert r["items_per_s"] == pytest.approx(1000.0 / r["median_ms"])
        assert r["gflops_per_item"] > 0 and r["achieved_gflops"] > 0 and 0 < r["fraction_of_gemm_peak"]
        assert r["peak_rss_mb"] is None or r["peak_rss_mb"] > 10
    action = rows["action"]  # the tiny fixture's action stage is the real transformer: 8.87 MFLOPs a clip
    assert action["gflops_per_item"] == pytest.approx(0.00887, abs=1e-4)
    assert action["torch"]["median_ms"] > 0 and action["ort_speedup_vs_torch"] > 0


def test_end_to_end_overhead_is_measured(report):
    rep, _ = report
    e2e = rep["end_to_end"]
    assert e2e["frames"] == 32
    assert e2e["sum_of_stages_ms_per_frame"] < e2e["wall_ms_per_frame"]
    assert 0 < e2e["overhead_fraction"] < 1
    assert set(e2e["stages_ms_per_frame"]) >= {"pose", "depth"}


def test_chart_is_a_png(report):
    _, d = report
    img = cv2.imread(str(d / "report.png"))
    assert img is not None and img.shape[1] == 900


def test_unknown_stage_and_missing_models_are_clear_errors(tmp_path, capsys):
    assert main(["--models", str(tiny_models().models_dir), "--stages", "nope"]) == 1
    assert "no nope stage" in capsys.readouterr().err
    assert main(["--models", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "sharp-bench: error:" in err and "Traceback" not in err
    assert main(["--models", str(tiny_models().models_dir), "--nms-candidates", "-1"]) == 1
    assert "--nms-candidates must be between 0 and" in capsys.readouterr().err


def test_report_names_the_cpu_and_its_isa(report):
    from runtime.core.cpu import cpu_info

    rep, _ = report
    machine = rep["machine"]
    info = cpu_info()
    assert machine["cpu"] == info["model"] and machine["cpu_features"] == info["features"]
    assert machine["integer_dot"] == info["integer_dot"]
    f = info["features"]
    assert machine["isa"] == {"avx2": f["avx2"], "avx512": f["avx512f"], "vnni": f["avx512_vnni"] or f["avx_vnni"],
                              "amx": f["amx_int8"] or f["amx_bf16"]}


def test_detector_postprocessing_is_timed_at_25000_candidates(report):
    rep, _ = report
    pp = rep["detector_postprocess"]
    assert pp["candidates"] == 25000 and set(pp["layouts"]) == {"yolo_grid", "clustered"}
    for layout, row in pp["layouts"].items():
        assert row["above_threshold"] == 25000 and row["runs"] >= 20
        assert 0 < row["min_ms"] <= row["median_ms"] <= row["p95_ms"] and row["cpu_median_ms"] > 0
    assert pp["layouts"]["yolo_grid"]["kept"] == 300  # the cap ends the pass
    assert 0 < pp["layouts"]["clustered"]["kept"] < 300  # every candidate goes through the kernel
    assert "fraction_of_frame_networks" not in pp  # pose and action only: no per-frame detector figure


def test_synthetic_predictions_have_exactly_n_candidates():
    from runtime.bench_postprocess import synthetic_predictions
    from runtime.core import detection

    for n, layout in ((25000, "yolo_grid"), (30000, "yolo_grid"), (1000, "clustered")):
        p = synthetic_predictions(n, layout)
        assert p.shape[0] == 1 and p.shape[2] == 13 and len(detection.candidates(p[0])) == n
    with pytest.raises(ValueError, match="unknown layout"):
        synthetic_predictions(10, "spiral")


def test_compare_torch_without_torch_is_one_clear_error(tmp_path):
    """On an edge install (no torch) the runtime's process still times onnxruntime, and the torch process
    it starts for --compare-torch fails to import torch: one line naming the extra, exit 1, nothing written."""
    import os
    import subprocess
    import sys

    from tests.model_fixtures import ROOT

    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import importlib.abc, sys\n"
        "class NoTorch(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'torch':\n"
        "            raise ModuleNotFoundError(\"No module named 'torch'\", name='torch')\n"
        "sys.meta_path.insert(0, NoTorch())\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    out = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, "-m", "runtime.bench", "--models", str(tiny_models().models_dir),
                           "--stages", "action", "--runs", "1", "--warmup", "0", "--quick-peak", "--nms-candidates",
                           "0", "--compare-torch", "--out", str(out)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "sharp-bench: error: torch is not installed (--compare-torch needs the export extra)"]
    assert not out.exists()
