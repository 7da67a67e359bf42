"""On-device verification: canaries written by export, `sharp-check`, and `sharp-run --verify`.

The altered-weights case is the one the canary exists for: a file whose weights were changed and whose
manifest sha256 was updated to match passes every hash and contract check, and only re-running known
inputs against known outputs catches it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from runtime.check_cli import check_folder
from runtime.check_cli import main as check_main
from runtime.cli import main as run_main
from runtime.core import contract as C
from runtime.core import parity as P
from runtime.verify import Canary, VerificationError, canary_metrics, encode_canary, needs_verification, read_canary
from tests.model_fixtures import SAMPLE_CAM, SAMPLE_VIDEO, copy_models, tiny_models


@pytest.fixture(scope="module")
def models() -> Path:
    return tiny_models().models_dir


def manifest(folder: Path) -> dict:
    return json.loads((folder / C.MANIFEST_NAME).read_text())


def rewrite_manifest(folder: Path, doc: dict) -> None:
    (folder / C.MANIFEST_NAME).write_text(json.dumps(doc, indent=2))


def alter_weights(folder: Path, name: str, scale: float) -> None:
    """Scale the largest initializer of `name` and update its manifest sha256: every static check passes."""
    path = folder / name
    model = onnx.load(str(path))
    init = max(model.graph.initializer, key=lambda t: int(np.prod(t.dims)))
    w = numpy_helper.to_array(init)
    lo, hi = (np.iinfo(w.dtype).min, np.iinfo(w.dtype).max) if w.dtype.kind in "iu" else (-np.inf, np.inf)
    w = np.clip(np.round(w.astype(np.float64) * scale), lo, hi) if w.dtype.kind in "iu" else w * scale
    init.CopyFrom(numpy_helper.from_array(w.astype(numpy_helper.to_array(init).dtype), init.name))
    onnx.save(model, str(path))
    doc = manifest(folder)
    for e in doc["files"]:
        if e["file"] == name:
            e["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    rewrite_manifest(folder, doc)


def test_every_exported_file_has_a_canary_listed_with_its_hash(models):
    for e in manifest(models)["files"]:
        v = e["verify"]
        assert v["canary"] == e["file"].replace(".onnx", ".canary.npz") and v["kind"] == "parity"
        assert hashlib.sha256((models / v["canary"]).read_bytes()).hexdigest() == v["canary_sha256"]
        want = {f.name for f in P.present_fields(e["stage"], {t["name"]: 0 for t in e["io"]["outputs"]})}
        assert set(v["bounds"]) == want, e["file"]
        # fp32 bound on the target = the export's noise-derived bound + torch fp32's own noise
        for name, b in v["bounds"].items():
            p = e["parity"][name]
            assert b["kind"] == "max" and b["limit"] == pytest.approx(p["bound"] + p["torch_fp32_noise"], rel=1e-3)
            assert p["error"] <= p["bound"]


def test_sharp_check_passes_an_intact_folder(models, capsys):
    assert check_main([str(models), "--threads", "1"]) == 0  # another thread count than export: still within noise
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.endswith(("pass", "FAIL"))]
    n_bounds = sum(len(e["verify"]["bounds"]) for e in manifest(models)["files"])
    assert len(lines) == n_bounds and all(ln.endswith("pass") for ln in lines)
    assert "5 of 5 file(s) pass" in out


def test_altered_weights_are_caught_by_check_and_by_sharp_run(models, tmp_path, capsys):
    folder = copy_models(models, tmp_path / "m")
    alter_weights(folder, "action.onnx", 1.02)
    checks = {c.file: c for c in check_folder(folder)}
    assert not checks["action.onnx"].ok and checks["pose.onnx"].ok
    (row,) = [r for r in checks["action.onnx"].rows if r["metric"] == "logits"]
    assert row["value"] > 10 * row["bound"]  # far beyond fp32 noise, not by a hair
    assert check_main([str(folder)]) == 1
    capsys.readouterr()
    out = tmp_path / "out"
    rc = run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(folder), "--out", str(out),
                   "--verify", "always"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "verification failed for action.onnx" in err and "logits" in err and "bound <=" in err
    assert "--verify never" in err and not out.exists()
    # fp32 on the CPU is not checked by default (auto), and never is never
    assert needs_verification("auto", "fp32", "cpu") is False
    assert needs_verification("auto", "int8", "cpu") and needs_verification("auto", "fp32", "cuda")
    assert needs_verification("never", "int8", "cuda") is False


def test_sharp_run_records_the_verification_in_its_summary(models, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(models), "--out", str(out),
                     "--verify", "always", "--no-progress"]) == 0
    v = json.loads((out / "summary.json").read_text())["verification"]
    assert v["mode"] == "always" and {f["file"] for f in v["files"]} == {"depth.onnx", "pose.onnx", "action.onnx",
                                                                           "detector.onnx"}
    assert all(f["passed"] and f["metrics"] for f in v["files"])


def test_changed_or_missing_canary_is_a_clear_failure(models, tmp_path):
    folder = copy_models(models, tmp_path / "m")
    canary = folder / "pose.canary.npz"
    data = bytearray(canary.read_bytes())
    data[-100] ^= 0xFF
    canary.write_bytes(bytes(data))
    doc = manifest(folder)
    for e in doc["files"]:
        if e["file"] == "action.onnx":
            del e["verify"]  # as an older export wrote it
    rewrite_manifest(folder, doc)
    checks = {c.file: c for c in check_folder(folder)}
    assert "changed after export" in checks["pose.onnx"].error
    assert "has no canary" in checks["action.onnx"].error and not checks["action.onnx"].ok
    assert checks["depth.onnx"].ok


@pytest.mark.parametrize("name", ["../pose.canary.npz", "/etc/passwd", 7, "pose.onnx"])
def test_canary_names_are_confined_to_the_models_folder(models, name):
    record = {**manifest(models)["files"][0]["verify"], "canary": name}
    with pytest.raises(VerificationError, match="not a plain"):
        read_canary(models, record)


def test_canary_round_trip_and_drift_metrics_known_answer(tmp_path):
    refs = [{"logits": np.array([[0.0, 1.0, 3.0]], np.float32)}]
    gots = [{"logits": np.array([[0.05, 1.0, 2.9]], np.float32)}]
    c = Canary(kind="drift", samples=[({"frames": np.ones((1, 20, 135), np.float32)}, refs[0])],
               bounds={"logits_max_abs": {"limit": 0.1, "kind": "max"}})
    (tmp_path / "a.canary.npz").write_bytes(encode_canary(c))
    record = {"canary": "a.canary.npz", "kind": "drift", "samples": 1, "bounds": c.bounds,
              "canary_sha256": hashlib.sha256((tmp_path / "a.canary.npz").read_bytes()).hexdigest()}
    back = read_canary(tmp_path, record)
    np.testing.assert_array_equal(back.samples[0][1]["logits"], refs[0]["logits"])
    m = canary_metrics("action", "drift", refs, gots)
    assert m["logits_max_abs"] == pytest.approx(0.1, abs=1e-6) and m["argmax_agreement"] == 1.0


def test_parity_fields_known_answers():
    ref = {"z": np.array([[0.5, 400.0]]), "xyz": np.array([[[0.0, 0.0, 0.5], [10.0, 0.0, 400.0]]]),
           "uv": np.zeros((1, 2, 2)), "heatmaps": np.zeros((1, 1)), "handedness": np.zeros((1, 2))}
    got = {**ref, "z": np.array([[0.6, 400.4]]), "xyz": np.array([[[0.0, 0.1, 0.5], [10.0, 0.0, 404.0]]])}
    e = P.errors("pose", got, ref)
    assert e["z"] == pytest.approx(0.1)  # |0.1| / max(0.5, 1 mm floor), larger than 0.4 / 400
    assert e["xyz"] == pytest.approx(0.1)  # 0.1 / max(0.5, 1) beats 4 / 400 = 0.01
    pred = np.array([[[100.0, 50.0, 1000.0, 2.0, 0.9]]])
    e = P.errors("detector", {"predictions": pred + [[[0.5, 0.0, 0.5, 0.2, 0.01]]]}, {"predictions": pred})
    assert e["predictions.centre"] == pytest.approx(0.5) and e["predictions.scores"] == pytest.approx(0.01)
    assert e["predictions.size"] == pytest.approx(0.1)  # 0.2 / 2 px beats 0.5 / 1000
    d = np.array([[[0.0, 2.0], [4.0, 8.0]]])
    assert P.errors("depth", {"depth": d + 0.08}, {"depth": d})["depth"] == pytest.approx(0.01)  # / range 8


def test_noise_bound_is_a_multiple_of_torch_noise_never_below_the_floor():
    r64 = {"logits": np.array([[1.0, -2.0, 30.0]])}
    t32 = {"logits": r64["logits"] + [[1e-5, 0.0, 0.0]]}
    noise, bound = P.noise_bounds("action", t32, r64)
    assert noise["logits"] == pytest.approx(1e-5) and bound["logits"] == pytest.approx(P.NOISE_FACTOR * 1e-5)
    noise, bound = P.noise_bounds("action", r64, r64)  # a bit-exact torch: the floor, 16 ulps of max |ref|
    assert noise["logits"] == 0 and bound["logits"] == pytest.approx(16 * P.EPS32 * 30.0)


def test_int8_action_export_passes_check_and_is_verified_by_default(tmp_path, capsys):
    from export.cli import main as export_main

    out = tmp_path / "int8"
    assert export_main(["--stages", "action", "--quantize", "int8", "--calib-data", str(SAMPLE_VIDEO),
                        "--calib-frames", "8", "--out", str(out)]) == 0
    (entry,) = manifest(out)["files"]
    assert entry["verify"]["kind"] == "drift" and set(entry["verify"]["bounds"]) == {"logits_max_abs",
                                                                                   "argmax_agreement"}
    capsys.readouterr()
    assert check_main([str(out)]) == 0
    assert "1 of 1 file(s) pass" in capsys.readouterr().out
    folder = copy_models(tiny_models().models_dir, tmp_path / "mixed", ("depth", "pose", "detector"))
    for name in ("action.onnx", "action.canary.npz"):
        (folder / name).write_bytes((out / name).read_bytes())
    doc = manifest(folder)
    doc["files"].append(entry)
    rewrite_manifest(folder, doc)
    res = tmp_path / "res"
    assert run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(folder), "--out", str(res),
                     "--no-progress"]) == 0
    v = json.loads((res / "summary.json").read_text())["verification"]
    assert v["mode"] == "auto" and [f["file"] for f in v["files"]] == ["action.onnx"]  # fp32 files not re-run
    alter_weights(folder, "action.onnx", 3.0)
    capsys.readouterr()
    assert run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(folder), "--out",
                     str(tmp_path / "res2"), "--no-progress"]) == 1
    assert "verification failed for action.onnx (int8" in capsys.readouterr().err
    assert run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(folder), "--out",
                     str(tmp_path / "res3"), "--no-progress", "--verify", "never"]) == 0


@pytest.mark.slow
def test_int8_pose_export_at_full_size_passes_sharp_check(tmp_path, capsys):
    from export.cli import main as export_main

    out = tmp_path / "int8"
    assert export_main(["--stages", "pose", "--quantize", "int8", "--calib-data", str(SAMPLE_VIDEO),
                        "--calib-frames", "8", "--out", str(out)]) == 0
    (entry,) = manifest(out)["files"]
    assert entry["verify"]["kind"] == "drift" and set(entry["verify"]["bounds"]) == {"uv_max_px", "xyz_max_mm"}
    capsys.readouterr()
    assert check_main([str(out)]) == 0
    text = capsys.readouterr().out
    print(text)
    assert "uv_max_px" in text and "xyz_max_mm" in text and "1 of 1 file(s) pass" in text
