"""sharp-run end to end on the bundled sample: output formats, windows, atomicity, bad input, providers."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.cli import main
from runtime.core.cpu import available_cpus, cgroup_cpu_limit
from runtime.core.facts import H2O_ACTIONS, H2O_OBJECTS, stage_facts
from runtime.core.frame_vector import sample_indices
from runtime.outputs import FINAL_NAMES
from runtime.progress import format_seconds, render_line
from runtime.windows import FixedSegments, Segment, SegmentsError, SlidingWindows, parse_segments
from tests.model_fixtures import ROOT, SAMPLE_CAM, SAMPLE_VIDEO, copy_models, tiny_models

SAMPLE_FRAMES = 32
H2O_K = json.loads(SAMPLE_CAM.read_text())


@pytest.fixture(scope="module")
def models() -> Path:
    return tiny_models().models_dir


def run_cli(capsys, *args: str) -> tuple[int, str]:
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err


def finals(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name in FINAL_NAMES) if out.exists() else []


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def write_frames(folder: Path, count: int, size: tuple[int, int] = (320, 180)) -> Path:
    """`count` PNG frames cycled from the sample video, resized (same 16:9 aspect as cam.json)."""
    folder.mkdir(parents=True)
    cap = cv2.VideoCapture(str(SAMPLE_VIDEO))
    frames = []
    while len(frames) < SAMPLE_FRAMES:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.resize(f, size, interpolation=cv2.INTER_AREA))
    cap.release()
    for i in range(count):
        cv2.imwrite(str(folder / f"{i:06d}.png"), frames[i % len(frames)])
    return folder


# --- end to end -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sample_run(models, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    rc = main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(models), "--out", str(out),
               "--render", "--window", "8", "--stride", "4"])
    assert rc == 0
    return out


def test_frames_jsonl_format_and_lifting(sample_run):
    frames = read_jsonl(sample_run / "frames.jsonl")
    assert [f["index"] for f in frames] == list(range(SAMPLE_FRAMES))
    np.testing.assert_allclose([f["timestamp"] for f in frames], [i / 30.0 for i in range(SAMPLE_FRAMES)], atol=1e-6)
    fx, fy, cx, cy = H2O_K["fx"], H2O_K["fy"], H2O_K["cx"], H2O_K["cy"]
    for f in frames:
        assert set(f["hands"]) == {"left", "right"}
        obj = f["object"]
        if obj is not None:
            x0, y0, x1, y1 = obj["box_xyxy"]
            assert 0 <= x0 <= x1 <= 1280 and 0 <= y0 <= y1 <= 720  # frame pixels, clipped
            assert 1 <= obj["label_id"] <= 8 and obj["name"] == H2O_OBJECTS[obj["label_id"]]
            assert 0.25 < obj["score"] <= 1.0  # above the metadata's conf threshold
        for hand in f["hands"].values():
            uv, xyz = np.array(hand["uv"]), np.array(hand["xyz_mm"])
            assert uv.shape == (21, 2) and xyz.shape == (21, 3)
            assert 0.0 <= hand["presence"] <= 1.0
            assert hand["present"] == (hand["presence"] > 0.5)  # 2-way softmax: argmax == present iff p > 1/2
            # pinhole lifting with the user's K, worked out here: X = (u - cx) / fx * Z, Y = (v - cy) / fy * Z
            z = xyz[:, 2]
            np.testing.assert_allclose(xyz[:, 0], (uv[:, 0] - cx) / fx * z, atol=2e-3)
            np.testing.assert_allclose(xyz[:, 1], (uv[:, 1] - cy) / fy * z, atol=2e-3)
            assert np.all((uv[:, 0] >= 0) & (uv[:, 0] < 1280) & (uv[:, 1] >= 0) & (uv[:, 1] < 720))


def test_actions_jsonl_windows_and_sampling(sample_run):
    actions = read_jsonl(sample_run / "actions.jsonl")
    # window 8 stride 4 over 32 frames: 0-7, 4-11, ..., 24-31; frame 31 is covered, so no closing window
    assert [(a["start"], a["end"]) for a in actions] == [(s, s + 7) for s in range(0, 25, 4)]
    for a in actions:
        # 8 < 20 frames: floor(i * 8 / 20)
        assert a["frames"] == [a["start"] + (i * 8) // 20 for i in range(20)]
        assert 0 <= a["label_id"] < 36 and a["h2o_action_label"] == a["label_id"] + 1
        assert len(a["top5"]) == 5 and a["top5"][0]["label_id"] == a["label_id"]
        probs = [t["probability"] for t in a["top5"]]
        assert probs == sorted(probs, reverse=True) and probs[0] == a["probability"]


def test_summary_records_models_providers_and_latency(sample_run, models):
    s = json.loads((sample_run / "summary.json").read_text())
    manifest = {e["file"]: e for e in json.loads((models / "manifest.json").read_text())["files"]}
    assert s["frames"] == SAMPLE_FRAMES and s["actions"] == 7
    assert s["untrained"] is True
    assert set(s["models"]) == {"depth", "pose", "action", "detector"}  # all four stages when present
    for stage, m in s["models"].items():
        assert m["sha256"] == manifest[m["file"]]["sha256"]
        assert s["provider"]["per_stage"][stage] == ["CPUExecutionProvider"]
    assert s["stages"]["detector"] == "detector.onnx (object rule: best)"
    for stage in ("depth", "pose", "detector", "action", "frame_total"):
        assert s["latency"][stage]["count"] == (7 if stage == "action" else SAMPLE_FRAMES)
        assert s["latency"][stage]["p50_ms"] > 0
    assert s["frames_per_second"] > 0
    assert s["provider"]["threads"] == available_cpus()
    # only the vectors pending windows need are held: one window's worth, never the clip
    assert s["peak_frame_vectors_held"] == 8


def test_annotated_video(sample_run):
    cap = cv2.VideoCapture(str(sample_run / "annotated.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == SAMPLE_FRAMES
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (1280, 720)
    assert sorted(p.name for p in sample_run.iterdir()) == sorted(FINAL_NAMES)  # no temporaries left


def test_short_clip_gets_one_window_and_folder_input(models, tmp_path, capsys):
    frames = write_frames(tmp_path / "rgb", 5)
    rc, err = run_cli(capsys, frames, "--intrinsics", SAMPLE_CAM, "--models", models, "--out", tmp_path / "o")
    assert rc == 0, err
    actions = read_jsonl(tmp_path / "o" / "actions.jsonl")
    assert [(a["start"], a["end"]) for a in actions] == [(0, 4)]  # 5 frames < the 64-frame default window
    assert actions[0]["frames"] == [(i * 5) // 20 for i in range(20)]
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["input"]["kind"] == "folder" and summary["frame_sizes"] == [[320, 180]]
    assert summary["intrinsics"]["320x180"]["fx"] == pytest.approx(H2O_K["fx"] * 0.25)


def test_segments_file_h2o_format(models, tmp_path, capsys):
    seg = tmp_path / "action_val.txt"
    seg.write_text("id path action_label start_act end_act start_frame end_frame\n"
                   "7 subject9/h1/0 3 0 9 0 31\n8 subject9/h1/0 12 12 40 0 31\n9 subject9/h1/0 5 50 60 0 31\n")
    rc, err = run_cli(capsys, SAMPLE_VIDEO, "--intrinsics", SAMPLE_CAM, "--models", models, "--out", tmp_path / "o",
                      "--segments", seg)
    assert rc == 0, err
    actions = read_jsonl(tmp_path / "o" / "actions.jsonl")
    assert [(a["start"], a["end"], a["segment_id"], a["gt_h2o_action_label"]) for a in actions] == [
        (0, 9, "7", 3), (12, 31, "8", 12)]  # 12-40 cut at the last frame, 50-60 is past the video
    assert actions[1]["truncated"] is True and "truncated" not in actions[0]
    assert actions[1]["frames"] == (12 + sample_indices(20)).tolist()
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["windows"]["skipped_beyond_input"] == [[50, 60]]


# --- windows and segments parsing: known answers ---------------------------------------------------------
def windows_over(n: int, window: int, stride: int) -> list[tuple[int, int]]:
    w = SlidingWindows(window, stride)
    out = [s for i in range(n) for s in w.add(i)] + w.finish()
    return [(s.start, s.end) for s in out]


def test_sliding_windows_known_answers():
    assert windows_over(100, 64, 32) == [(0, 63), (32, 95), (64, 99)]
    assert windows_over(96, 64, 32) == [(0, 63), (32, 95)]
    assert windows_over(64, 64, 32) == [(0, 63)]
    assert windows_over(32, 64, 32) == [(0, 31)]
    assert windows_over(1, 64, 32) == [(0, 0)]
    assert windows_over(25, 10, 10) == [(0, 9), (10, 19), (20, 24)]
    assert windows_over(0, 64, 32) == []


def test_sliding_windows_hold_at_most_one_window():
    w = SlidingWindows(64, 32)
    held: set[int] = set()
    peak = 0
    for i in range(1000):
        held.add(i)
        for s in w.add(i):
            assert set(range(s.start, s.end + 1)) <= held
        held = {j for j in held if j >= w.earliest_needed()}
        peak = max(peak, len(held))
    tail = w.finish()
    assert all(set(range(s.start, s.end + 1)) <= held for s in tail)
    assert peak <= 64


def test_fixed_segments_due_at_end_frame():
    f = FixedSegments([Segment(5, 9), Segment(0, 3), Segment(2, 20)])
    due = {i: [(s.start, s.end) for s in f.add(i)] for i in range(12)}
    assert due[3] == [(0, 3)] and due[9] == [(5, 9)] and sum(map(len, due.values())) == 2
    assert f.earliest_needed() == 2
    assert [(s.start, s.end) for s in f.finish()] == [(2, 11)]


def test_parse_segments_formats(tmp_path):
    test_split = tmp_path / "action_test.txt"
    test_split.write_text("id path start_act end_act start_frame end_frame\n1 subject4/h1/0 0 80 0 500\n"
                          "2 subject4/h1/0 109 167 0 500\n")
    assert parse_segments(test_split) == [Segment(0, 80, None, "1", "subject4/h1/0"),
                                          Segment(109, 167, None, "2", "subject4/h1/0")]
    csv = tmp_path / "s.csv"
    csv.write_text("start,end\n0, 10\n# comment\n11,20,7\n")
    assert parse_segments(csv) == [Segment(0, 10), Segment(11, 20, 7)]
    multi = tmp_path / "train.txt"
    multi.write_text("id path action_label start_act end_act start_frame end_frame\n"
                     "1 subject1/h1/0 16 0 61 0 449\n2 subject1/h1/1 8 64 127 0 449\n")
    seq = tmp_path / "subject1" / "h1" / "1" / "cam4" / "rgb"
    seq.mkdir(parents=True)
    assert [s.id for s in parse_segments(multi, str(seq))] == ["2"]
    with pytest.raises(SegmentsError, match="none is in the input path"):
        parse_segments(multi, str(tmp_path))
    bad = tmp_path / "bad.csv"
    bad.write_text("0,10\n12,5\n")
    with pytest.raises(SegmentsError, match="line 2: end 5 is before start 12"):
        parse_segments(bad)


def test_shared_h2o_lists_parse():
    shared = ROOT.parent / "shared" / "h2o"
    if not shared.is_dir():
        pytest.skip("shared H2O lists not present")
    val = parse_segments(shared / "action_val.txt", "/data/subject3/k2/0/cam4/rgb")
    assert val[0] == Segment(20, 113, 16, "1", "subject3/k2/0")
    assert all(s.sequence == "subject3/k2/0" and 1 <= s.label <= 36 for s in val)
    test = parse_segments(shared / "action_test.txt", "/data/subject4/h1/0/cam4/rgb")
    assert test[0] == Segment(0, 80, None, "1", "subject4/h1/0")


def test_lens_distortion_is_removed_from_xyz():
    """A 3D point distorted into pixels by OpenCV comes back from (uv, z) through undistorted_xyz."""
    from runtime.camera import undistorted_xyz
    from runtime.core.intrinsics import Intrinsics
    from runtime.models import Hands

    cam = Intrinsics(fx=600.0, fy=610.0, cx=640.0, cy=360.0, width=1280, height=720,
                     dist=(-0.25, 0.08, 0.001, -0.0005, 0.0))
    xyz = np.array([[120.0, -80.0, 450.0], [-200.0, 150.0, 600.0]] * 21)
    uv, _ = cv2.projectPoints(xyz, np.zeros(3), np.zeros(3), cam.matrix(), cam.dist_coeffs())
    hands = Hands(presence=np.ones(2), present=np.ones(2, bool), uv=uv.reshape(-1, 2).astype(np.float32),
                  z_mm=xyz[:, 2].astype(np.float32), xyz_mm=np.zeros((42, 3), np.float32))
    np.testing.assert_allclose(undistorted_xyz(hands, cam), xyz, atol=0.05)
    pinhole = Intrinsics(fx=600.0, fy=610.0, cx=640.0, cy=360.0, width=1280, height=720)
    assert undistorted_xyz(hands, pinhole) is hands.xyz_mm  # no distortion: the graph's lifting as it is


def test_camera_index_that_cannot_open_is_a_clear_error():
    from runtime.sources import SourceError, open_source

    with pytest.raises(SourceError, match="camera 57: cannot be opened"):
        open_source("57")


# --- threads and progress ---------------------------------------------------------------------------------
def test_threads_follow_cgroup_quota_and_affinity(tmp_path):
    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "cpu.max").write_text("150000 100000\n")
    assert cgroup_cpu_limit(v2) == 1.5
    assert available_cpus(v2) == min(len(os.sched_getaffinity(0)), 2)
    (v2 / "cpu.max").write_text("max 100000\n")
    assert cgroup_cpu_limit(v2) is None
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("100000\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert available_cpus(v1) == 1
    code = ("import os; os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]}); "
            "from runtime.core.cpu import available_cpus; print(available_cpus())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"


def test_progress_line():
    assert format_seconds(75) == "1:15" and format_seconds(3725) == "1:02:05"
    assert render_line(10, 40, 5.0) == f"[{'#' * 6}{'.' * 18}] 10/40 frames 2.0 fps, 0:15 left"
    assert render_line(10, None, 5.0) == "10 frames 2.0 fps, 0:05 elapsed"


# --- atomicity -----------------------------------------------------------------------------------------
def start_run(frames: Path, models: Path, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "runtime.cli", str(frames), "--intrinsics", str(SAMPLE_CAM), "--models",
           str(models), "--out", str(out), "--no-progress"]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_partial(proc: subprocess.Popen, out: Path, timeout: float = 60.0) -> None:
    """Until the frames temporary holds a few lines: the run is mid-stream."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        temps = [p for p in out.glob(".sharp-staging.*/frames.jsonl")] if out.exists() else []
        if temps and temps[0].stat().st_size > 0 and temps[0].read_text().count("\n") >= 3:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError("the run never got going")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["SIGINT", "SIGTERM", "SIGKILL"])
def test_interrupted_run_leaves_no_final_files_and_rerun_completes(models, tmp_path, sig):
    frames = write_frames(tmp_path / "rgb", 40)
    out = tmp_path / "out"
    proc = start_run(frames, models, out)
    wait_for_partial(proc, out)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert finals(out) == []
    if sig != signal.SIGKILL:  # Ctrl-C and kill: the run cleans up after itself
        assert "interrupted" in err and "Traceback" not in err
        assert not out.exists()  # temporaries removed too, and the folder this run created
    else:
        assert any(out.iterdir())  # a killed process cannot clean up: only temporaries remain
    proc = start_run(frames, models, out)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert finals(out) == ["actions.jsonl", "frames.jsonl", "summary.json"]
    assert sorted(p.name for p in out.iterdir()) == finals(out)  # the stale temporaries were cleared
    assert len(read_jsonl(out / "frames.jsonl")) == 40


def test_rerun_replaces_its_outputs_and_touches_nothing_else(models, tmp_path, capsys):
    out = tmp_path / "out"
    frames = write_frames(tmp_path / "rgb", 3)
    common = [frames, "--intrinsics", SAMPLE_CAM, "--models", models, "--out", out]
    assert run_cli(capsys, *common, "--render")[0] == 0
    assert finals(out) == sorted(FINAL_NAMES)
    video = (out / "annotated.mp4").read_bytes()
    first = json.loads((out / "summary.json").read_text())
    assert first["outputs"] == ["frames.jsonl", "actions.jsonl", "annotated.mp4", "summary.json"]
    rc, err = run_cli(capsys, *common)
    assert rc == 0
    # a file this run does not write is never deleted (it might be the user's); the summary says what is new
    assert (out / "annotated.mp4").read_bytes() == video
    assert "annotated.mp4 in" in err and "earlier run" in err
    second = json.loads((out / "summary.json").read_text())
    assert second["outputs"] == ["frames.jsonl", "actions.jsonl", "summary.json"] and second["rendered"] is None
    assert second["wall_s"] != first["wall_s"]


# --- bad input: one message, non-zero exit, no traceback, nothing under the final names -----------------------
def assert_clean_failure(rc: int, err: str, out: Path, *needles: str) -> None:
    assert rc != 0
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("sharp-run: error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], err
    assert finals(out) == []


def edit_manifest(models: Path, file: str, **changes) -> None:
    path = models / "manifest.json"
    doc = json.loads(path.read_text())
    for e in doc["files"]:
        if e["file"] == file:
            e.update(changes)
    path.write_text(json.dumps(doc))


def test_bad_inputs_each_fail_cleanly(models, tmp_path, capsys):
    out = tmp_path / "out"

    def case(input_path, *extra, models_dir=models, cam=SAMPLE_CAM):
        return run_cli(capsys, input_path, "--intrinsics", cam, "--models", models_dir, "--out", out, *extra)

    assert_clean_failure(*case(tmp_path / "missing.mp4"), out, "missing.mp4", "no such file")
    text = tmp_path / "notes.mp4"
    text.write_text("not a video")
    assert_clean_failure(*case(text), out, "notes.mp4")
    empty_video = tmp_path / "empty.mp4"
    writer = cv2.VideoWriter(str(empty_video), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 36))
    writer.release()
    assert_clean_failure(*case(empty_video), out, "empty.mp4")
    empty_dir = tmp_path / "no_images"
    empty_dir.mkdir()
    (empty_dir / "readme.txt").write_text("x")
    assert_clean_failure(*case(empty_dir), out, "holds no images")

    bad_cam = tmp_path / "cam.json"
    bad_cam.write_text('{"fx": 600, "fy": 600, "cx": 320, "cy": 180}')
    assert_clean_failure(*case(SAMPLE_VIDEO, cam=bad_cam), out, "missing key(s) width, height")
    bad_cam.write_text("{not json")
    assert_clean_failure(*case(SAMPLE_VIDEO, cam=bad_cam), out, "not valid JSON")
    square = tmp_path / "square.json"
    square.write_text(json.dumps({"fx": 500, "fy": 500, "cx": 500, "cy": 500, "width": 1000, "height": 1000}))
    assert_clean_failure(*case(SAMPLE_VIDEO, cam=square), out, "aspect ratio")

    file_in_way = tmp_path / "a_file"
    file_in_way.write_text("x")
    rc, err = run_cli(capsys, SAMPLE_VIDEO, "--intrinsics", SAMPLE_CAM, "--models", models,
                      "--out", file_in_way / "sub")
    assert_clean_failure(rc, err, tmp_path, "output folder")

    broken = write_frames(tmp_path / "broken", 6)
    (broken / "000003.png").write_bytes(b"not a png")  # found only mid-stream, after outputs were opened
    assert_clean_failure(*case(broken), out, "000003.png", "not an image")
    assert not out.exists() or [p.name for p in out.iterdir()] == []  # temporaries removed too

    bad_seg = tmp_path / "seg.txt"
    bad_seg.write_text("hello world\n")
    assert_clean_failure(*case(SAMPLE_VIDEO, "--segments", bad_seg), out, "neither an H2O action list")


def test_bad_models_each_fail_cleanly(models, tmp_path, capsys):
    out = tmp_path / "out"

    def case(models_dir, *extra):
        return run_cli(capsys, SAMPLE_VIDEO, "--intrinsics", SAMPLE_CAM, "--models", models_dir, "--out", out, *extra)

    assert_clean_failure(*case(tmp_path / "nowhere"), out, "does not exist")

    corrupt = copy_models(models, tmp_path / "corrupt")
    data = (corrupt / "pose.onnx").read_bytes()
    (corrupt / "pose.onnx").write_bytes(data[: len(data) // 2])
    assert_clean_failure(*case(corrupt), out, "pose.onnx", "does not match manifest.json")
    import hashlib

    edit_manifest(corrupt, "pose.onnx", sha256=hashlib.sha256((corrupt / "pose.onnx").read_bytes()).hexdigest())
    assert_clean_failure(*case(corrupt), out, "pose.onnx", "onnxruntime cannot load it")

    swapped = copy_models(models, tmp_path / "swapped")
    shutil.copyfile(swapped / "action.onnx", swapped / "depth.onnx")
    edit_manifest(swapped, "depth.onnx", sha256=hashlib.sha256((swapped / "depth.onnx").read_bytes()).hexdigest())
    assert_clean_failure(*case(swapped), out, "depth.onnx", "metadata says stage 'action', expected 'depth'")

    mislabelled = copy_models(models, tmp_path / "mislabelled")
    edit_manifest(mislabelled, "depth.onnx", stage="detector")
    assert_clean_failure(*case(mislabelled), out, "no depth stage")

    old_contract = copy_models(models, tmp_path / "old")
    edit_manifest(old_contract, "pose.onnx", contract_version="0.3")
    assert_clean_failure(*case(old_contract), out, "contract version '0.3'")

    no_manifest = copy_models(models, tmp_path / "nomanifest")
    (no_manifest / "manifest.json").unlink()
    assert_clean_failure(*case(no_manifest), out, "manifest.json is missing")

    pose_only = copy_models(models, tmp_path / "poseonly", stages=("pose", "action"))
    assert_clean_failure(*case(pose_only), out, "no depth stage", "--no-depth")
    assert_clean_failure(*case(pose_only, "--fused"), out, "frame.onnx")


def test_without_a_detector_there_is_no_object(models, tmp_path, capsys):
    no_detector = copy_models(models, tmp_path / "m", stages=("depth", "pose", "action"))
    rc, err = run_cli(capsys, write_frames(tmp_path / "rgb", 3), "--intrinsics", SAMPLE_CAM, "--models", no_detector,
                      "--out", tmp_path / "o")
    assert rc == 0, err
    assert all(f["object"] is None for f in read_jsonl(tmp_path / "o" / "frames.jsonl"))
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["stages"]["detector"] is None and any("no detector" in n for n in summary["notes"])


def restamp(models: Path, file: str, stage: str, edit, version: str | None = None) -> None:
    """Change a file's sharp.facts metadata and re-list its sha256, as a re-export with other constants would;
    `version` stamps it (metadata and manifest) as that older contract version too."""
    import hashlib

    import onnx

    model = onnx.load(str(models / file))
    for prop in model.metadata_props:
        if prop.key == "sharp.facts":
            facts = json.loads(prop.value)
            edit(facts)
            prop.value = json.dumps(facts)
        elif prop.key == "sharp.contract_version" and version is not None:
            prop.value = version
    onnx.save(model, str(models / file))
    stamp = {} if version is None else {"contract_version": version}
    edit_manifest(models, file, sha256=hashlib.sha256((models / file).read_bytes()).hexdigest(), **stamp)


def test_constants_come_from_the_metadata(models, tmp_path, capsys):
    """Threshold 0 in pose.onnx's metadata masks nothing (= --no-depth); renamed actions are reported as named."""
    edited = copy_models(models, tmp_path / "edited", stages=("depth", "pose", "action"))
    restamp(edited, "pose.onnx", "pose", lambda f: f.update(default_threshold=0.0))
    restamp(edited, "action.onnx", "action", lambda f: f.update(action_names=[n.upper() for n in f["action_names"]]))
    frames = write_frames(tmp_path / "rgb", 3)
    common = [frames, "--intrinsics", SAMPLE_CAM, "--models", edited]
    assert run_cli(capsys, *common, "--out", tmp_path / "a")[0] == 0
    assert run_cli(capsys, *common, "--out", tmp_path / "b", "--no-depth")[0] == 0
    a, b = read_jsonl(tmp_path / "a" / "frames.jsonl"), read_jsonl(tmp_path / "b" / "frames.jsonl")
    assert [f["hands"] for f in a] == [f["hands"] for f in b]
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["threshold"] == 0.0
    action = read_jsonl(tmp_path / "a" / "actions.jsonl")[0]
    assert action["name"].isupper() and action["name"] == H2O_ACTIONS[action["label_id"]].upper()
    # and the untouched folder's default threshold does mask: the answers differ
    assert run_cli(capsys, *common[:-1], models, "--out", tmp_path / "c")[0] == 0
    assert [f["hands"] for f in read_jsonl(tmp_path / "c" / "frames.jsonl")] != [f["hands"] for f in a]


def test_pose_and_detector_files_without_a_resample_key_run_as_before(models, tmp_path, capsys):
    """1.2 adds "resample" to pose and detector facts; a 1.1 or 1.0 file without it still reads as cv2_linear."""
    assert stage_facts("pose")["resample"] == stage_facts("detector")["resample"] == "cv2_linear"
    frames = write_frames(tmp_path / "rgb", 3)
    old = copy_models(models, tmp_path / "old")
    for file, version in (("pose.onnx", "1.1"), ("detector.onnx", "1.0")):
        restamp(old, file, file.removesuffix(".onnx"), lambda f: f.pop("resample"), version)
    other = copy_models(models, tmp_path / "other", stages=("depth", "pose", "action"))
    restamp(other, "pose.onnx", "pose", lambda f: f.update(resample="pil_bilinear"))
    runs = {}
    for name, folder in (("new", models), ("old", old), ("other", other)):
        assert run_cli(capsys, frames, "--intrinsics", SAMPLE_CAM, "--models", folder, "--out", tmp_path / name)[0] == 0
        runs[name] = read_jsonl(tmp_path / name / "frames.jsonl")
    assert [f["hands"] for f in runs["old"]] == [f["hands"] for f in runs["new"]]
    assert [f["object"] for f in runs["old"]] == [f["object"] for f in runs["new"]]
    assert any(f["object"] is not None for f in runs["new"])  # the detector's letterbox path did run
    # the key is read, not assumed: the same pose file told it was fed Pillow's resize answers otherwise
    assert [f["hands"] for f in runs["other"]] != [f["hands"] for f in runs["new"]]


def test_no_depth_mode_runs_unmasked(models, tmp_path, capsys):
    pose_only = copy_models(models, tmp_path / "poseonly", stages=("pose", "action"))
    rc, err = run_cli(capsys, write_frames(tmp_path / "rgb", 3), "--intrinsics", SAMPLE_CAM, "--models", pose_only,
                      "--out", tmp_path / "o", "--no-depth")
    assert rc == 0, err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert "depth" not in summary["models"] and "without depth" in summary["stages"]["frame"]


@pytest.mark.parametrize("provider, needle", [
    ("cuda", "provider cuda (CUDAExecutionProvider) is not available"),
    ("tensorrt", "provider tensorrt (TensorrtExecutionProvider) is not available"),
    ("npu", "unknown provider 'npu'"),
])
def test_provider_errors_never_fall_back(models, tmp_path, capsys, provider, needle):
    import onnxruntime as ort

    if provider == "cuda" and "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this machine has CUDA")
    out = tmp_path / "out"
    rc, err = run_cli(capsys, SAMPLE_VIDEO, "--intrinsics", SAMPLE_CAM, "--models", models, "--out", out,
                      "--provider", provider)
    assert_clean_failure(rc, err, out, needle)
    assert not out.exists()  # refused before anything was created


def test_a_silent_fallback_to_cpu_is_refused(models, tmp_path, capsys, monkeypatch):
    """Where the build lists CUDA but the session still ends up on CPU (no driver, no cuDNN), sharp-run says so."""
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this machine has CUDA")
    real = ort.get_available_providers()
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", *real])
    out = tmp_path / "out"
    rc, err = run_cli(capsys, SAMPLE_VIDEO, "--intrinsics", SAMPLE_CAM, "--models", models, "--out", out,
                      "--provider", "cuda")
    assert_clean_failure(rc, err, out, "asked for CUDAExecutionProvider but onnxruntime is running CPUExecutionProvider")


def test_real_process_exit_code_and_stderr(models, tmp_path):
    """The installed entry point's shape: a real interpreter, a real exit status, one line on stderr."""
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", str(tmp_path / "nope.mp4"), "--intrinsics",
                           str(SAMPLE_CAM), "--models", str(models), "--out", str(out), "--provider", "cuda"],
                          cwd=ROOT, capture_output=True, text=True)
    assert_clean_failure(proc.returncode, proc.stderr, out, "provider cuda")
    text = tmp_path / "notes.mp4"
    text.write_text("not a video")  # FFmpeg would print its own "moov atom not found" line
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", str(text), "--intrinsics", str(SAMPLE_CAM),
                           "--models", str(models), "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert_clean_failure(proc.returncode, proc.stderr, out, "notes.mp4: not a video OpenCV can decode")
