"""Camera intrinsics (cam.json), H2O import, chessboard calibration and the sharp-calib CLI. Torch-free."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.chessboard import DETECT_MAX_SIDE, CalibrationError, board_points, calibrate, find_corners, parse_pattern
from calib.cli import main as calib_main
from runtime.core.facts import H2O_INTRINSICS
from runtime.core.intrinsics import Intrinsics, IntrinsicsError

REPO = Path(__file__).resolve().parents[1]

# --- rendered chessboard views from a known camera -------------------------------------------------
TRUE_K = dict(fx=600.0, fy=610.0, cx=318.5, cy=243.0)  # deliberately fx != fy and cx, cy off centre
IMAGE_SIZE = (640, 480)
PATTERN = (9, 6)  # inner corners
SQUARE_MM = 25.0
SUPERSAMPLE = 4  # render at 4x, then INTER_AREA down: anti-aliased edges
# (rx, ry, rz in degrees, tx, ty, distance in mm) of the board centre; varied tilts so fx, fy, cx, cy are
# all observable. Worked out by hand to keep the whole board in view.
POSES = [
    (0, 0, 0, 0, 0, 450), (25, 0, 5, -10, 10, 480), (-25, 0, -5, 10, -10, 480), (0, 30, 0, 20, 0, 470),
    (0, -30, 10, -20, 0, 470), (20, 20, 15, 0, 15, 500), (-20, 25, -10, 15, -15, 520), (20, -25, 0, -15, 5, 520),
    (-15, -20, 20, 5, 20, 500), (30, 10, -15, 0, -20, 550), (10, -35, 5, 30, 10, 560), (-30, -10, 0, -30, 0, 540),
    (5, 5, 90, 0, 0, 600),
]


def _pose(rx: float, ry: float, rz: float, tx: float, ty: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Board-to-camera rotation and translation, rotating about the board centre."""
    R = cv2.Rodrigues(np.deg2rad([rx, 0, 0]))[0] @ cv2.Rodrigues(np.deg2rad([0, ry, 0]))[0] \
        @ cv2.Rodrigues(np.deg2rad([0, 0, rz]))[0]
    centre = board_points(PATTERN, SQUARE_MM).mean(axis=0).astype(np.float64)
    return R, np.array([tx, ty, z], np.float64) - R @ centre


def _true_corners(pose: tuple, k: dict = TRUE_K) -> np.ndarray:
    R, t = _pose(*pose)
    proj, _ = cv2.projectPoints(board_points(PATTERN, SQUARE_MM).astype(np.float64), cv2.Rodrigues(R)[0], t,
                                _camera(k), None)
    return proj.reshape(-1, 2)


def _camera(k: dict, scale: int = 1) -> np.ndarray:
    """K for an image `scale` times larger (pixel-centre convention, matching cv2.resize INTER_AREA)."""
    return np.array([[k["fx"] * scale, 0, (k["cx"] + 0.5) * scale - 0.5],
                     [0, k["fy"] * scale, (k["cy"] + 0.5) * scale - 0.5], [0, 0, 1]], np.float64)


def _board_texture(px_per_square: int = 40, margin_squares: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Black/white board with a white margin, and the affine map from texture pixels to board millimetres."""
    cols, rows = PATTERN[0] + 1, PATTERN[1] + 1
    q, m = px_per_square, px_per_square * margin_squares
    tex = np.full((rows * q + 2 * m, cols * q + 2 * m), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                tex[m + r * q:m + (r + 1) * q, m + c * q:m + (c + 1) * q] = 0
    # Pixel edges are at half-integers; the first inner corner is at texture (m + q - 0.5, m + q - 0.5).
    s = SQUARE_MM / q
    tex_to_mm = np.array([[s, 0, -(m + q - 0.5) * s], [0, s, -(m + q - 0.5) * s], [0, 0, 1]])
    return tex, tex_to_mm


def _render_views(k: dict = TRUE_K) -> list[np.ndarray]:
    tex, tex_to_mm = _board_texture()
    big_k = _camera(k, SUPERSAMPLE)
    out = []
    for pose in POSES:
        R, t = _pose(*pose)
        H = big_k @ np.column_stack([R[:, 0], R[:, 1], t]) @ tex_to_mm  # texture pixel -> image pixel
        big = cv2.warpPerspective(tex, H, (IMAGE_SIZE[0] * SUPERSAMPLE, IMAGE_SIZE[1] * SUPERSAMPLE),
                                  flags=cv2.INTER_LINEAR, borderValue=90)
        out.append(cv2.resize(big, IMAGE_SIZE, interpolation=cv2.INTER_AREA))
    return out


@pytest.fixture(scope="module")
def board_folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("board")
    for i, img in enumerate(_render_views()):
        cv2.imwrite(str(folder / f"view{i:02d}.png"), img)
    (folder / "notes.txt").write_text("not an image; must be ignored")
    return folder


# Tolerances: focal within 0.5 %, principal point within 2 px (worked out from the rendering: sub-pixel
# corners on anti-aliased 640x480 views recover the camera far better than this).
FOCAL_TOL = 0.005
PP_TOL_PX = 2.0


def _assert_recovers(k: Intrinsics, truth: dict = TRUE_K) -> None:
    assert (k.width, k.height) == IMAGE_SIZE
    assert abs(k.fx - truth["fx"]) / truth["fx"] < FOCAL_TOL, k
    assert abs(k.fy - truth["fy"]) / truth["fy"] < FOCAL_TOL, k
    assert abs(k.cx - truth["cx"]) < PP_TOL_PX, k
    assert abs(k.cy - truth["cy"]) < PP_TOL_PX, k


def test_rendered_views_show_the_whole_board_where_the_camera_says():
    """Checks the test's own renderer: detected corners sit on the true projections (sub-pixel)."""
    for pose, img in zip(POSES, _render_views()):
        truth = _true_corners(pose)
        assert (truth > 10).all() and (truth < np.array(IMAGE_SIZE) - 10).all(), pose  # board fully in view
        corners = find_corners(img, PATTERN)
        assert corners is not None, pose
        err = np.linalg.norm(corners.reshape(-1, 2) - truth, axis=1)
        assert err.max() < 0.25, (pose, err.max())


def test_chessboard_folder_recovers_known_camera(board_folder):
    result = calibrate(board_folder, PATTERN, SQUARE_MM, dist_model="5")
    _assert_recovers(result.intrinsics)
    assert len(result.views) == len(POSES) and result.rejected == ()
    assert result.rms_px < 0.2
    k1, k2, p1, p2, k3 = result.intrinsics.dist  # no distortion was rendered: first-order terms stay small
    assert abs(k1) < 0.05 and abs(p1) < 0.002 and abs(p2) < 0.002


def test_chessboard_without_distortion_model(board_folder):
    result = calibrate(board_folder, PATTERN, SQUARE_MM, dist_model="none")
    _assert_recovers(result.intrinsics)
    assert result.intrinsics.dist is None


def test_board_points_order_matches_detection():
    pts = board_points((4, 3), 10.0)
    assert pts.shape == (12, 3)
    np.testing.assert_array_equal(pts[:5, :2], [[0, 0], [10, 0], [20, 0], [30, 0], [0, 10]])


def test_parse_pattern():
    assert parse_pattern("9x6") == (9, 6)
    assert parse_pattern(" 7 X 5 ") == (7, 5)
    for bad in ("9", "9x", "axb", "1x6", "9x6x2"):
        with pytest.raises(CalibrationError, match="pattern"):
            parse_pattern(bad)


def test_chessboard_from_video(tmp_path):
    """The same views as an mp4v video (lossy), read frame by frame."""
    video = tmp_path / "board.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, IMAGE_SIZE)
    assert writer.isOpened()
    for img in _render_views():
        for _ in range(2):  # every frame twice; --every 2 must keep one of each
            writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    result = calibrate(video, PATTERN, SQUARE_MM, every=2, dist_model="4")
    assert len(result.views) == len(POSES) and result.views[1] == "board.mp4#2"
    _assert_recovers(result.intrinsics)


def test_chessboard_large_frames_detected_downscaled(tmp_path):
    """Frames above DETECT_MAX_SIDE are searched at reduced size and refined at full size: the camera of
    views upscaled 3x with cv2.resize is the 3x-scaled camera."""
    big_size = (IMAGE_SIZE[0] * 3, IMAGE_SIZE[1] * 3)
    assert max(big_size) > DETECT_MAX_SIDE
    for i, img in enumerate(_render_views()[:8]):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), cv2.resize(img, big_size, interpolation=cv2.INTER_CUBIC))
    got = calibrate(tmp_path, PATTERN, SQUARE_MM, dist_model="none").intrinsics
    truth = Intrinsics(**TRUE_K, width=IMAGE_SIZE[0], height=IMAGE_SIZE[1]).scaled_to(*big_size)
    assert got.size == big_size
    assert abs(got.fx / truth.fx - 1) < FOCAL_TOL and abs(got.fy / truth.fy - 1) < FOCAL_TOL
    assert abs(got.cx - truth.cx) < 3 * PP_TOL_PX and abs(got.cy - truth.cy) < 3 * PP_TOL_PX


def test_calibration_needs_enough_views(tmp_path):
    for i, img in enumerate(_render_views()[:3]):
        cv2.imwrite(str(tmp_path / f"v{i}.png"), img)
    with pytest.raises(CalibrationError, match="found in 3 of 3 images; need at least 4"):
        calibrate(tmp_path, PATTERN, SQUARE_MM)
    with pytest.raises(CalibrationError, match="found in 0 of 3"):
        calibrate(tmp_path, (8, 6), SQUARE_MM)  # wrong inner-corner count: board never found


# --- Intrinsics ---------------------------------------------------------------------------------------
H2O = Intrinsics(**H2O_INTRINSICS)


def test_matrix_and_fields():
    k = Intrinsics(fx=500, fy=510.5, cx=320, cy=240, width=640, height=480, skew=0.5)
    np.testing.assert_array_equal(k.matrix(), [[500, 0.5, 320], [0, 510.5, 240], [0, 0, 1]])
    assert k.matrix().dtype == np.float64 and isinstance(k.width, int) and isinstance(k.fx, float)
    assert k.size == (640, 480)
    np.testing.assert_array_equal(k.dist_coeffs(), np.zeros(5))


def test_json_round_trip_with_distortion(tmp_path):
    k = Intrinsics(fx=500.25, fy=501, cx=319.5, cy=239.5, width=640, height=480, skew=0.1,
                   dist=[0.1, -0.05, 0.001, 0.002, 0.01])
    path = k.to_json(tmp_path / "sub" / "cam.json")
    assert Intrinsics.from_json(path) == k
    data = json.loads(path.read_text())
    assert list(data) == ["fx", "fy", "cx", "cy", "width", "height", "skew", "dist"]
    assert data["dist"] == [0.1, -0.05, 0.001, 0.002, 0.01] and data["width"] == 640
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no temporary left behind


def test_to_json_failure_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "cam.json"
    path.write_text("old")

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("runtime.core.intrinsics.os.replace", broken_replace)
    with pytest.raises(OSError):
        H2O.to_json(path)
    assert path.read_text() == "old" and list(tmp_path.iterdir()) == [path]


def test_scaling_follows_cv2_resize():
    """Known answer from OpenCV itself: a blob drawn with K at 1920x1080, resized to 1280x720 by cv2.resize,
    lands where the scaled K projects it; the naive c * s is a quarter pixel off and would fail this."""
    k = Intrinsics(fx=950.0, fy=948.0, cx=955.3, cy=551.7, width=1920, height=1080)
    small = k.scaled_to(1280, 720)
    point = np.array([0.12, -0.07, 0.5])
    u, v = (k.matrix() @ point)[:2] / point[2]
    ys, xs = np.mgrid[0:1080, 0:1920]
    blob = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 6.0 ** 2)).astype(np.float32)
    resized = cv2.resize(blob, (1280, 720), interpolation=cv2.INTER_AREA)
    ys, xs = np.mgrid[0:720, 0:1280]
    got = np.array([(resized * xs).sum(), (resized * ys).sum()]) / resized.sum()
    expected = (small.matrix() @ point)[:2] / point[2]
    np.testing.assert_allclose(got, expected, atol=0.02)
    assert small.fx == pytest.approx(950.0 * 2 / 3) and small.fy == pytest.approx(948.0 * 2 / 3)
    assert (small.width, small.height) == (1280, 720)


def test_scaling_same_size_aspect_change_and_force():
    assert H2O.scaled_to(1280, 720) is H2O
    up = H2O.scaled_to(1920, 1080)
    assert up.cx == pytest.approx((H2O.cx + 0.5) * 1.5 - 0.5) and up.fx == pytest.approx(H2O.fx * 1.5)
    with pytest.raises(IntrinsicsError, match="different aspect ratio .* 1280x720"):
        H2O.scaled_to(640, 640)
    sq = H2O.scaled_to(640, 640, force=True)
    assert sq.fx == pytest.approx(H2O.fx / 2) and sq.fy == pytest.approx(H2O.fy * 640 / 720)


@pytest.mark.parametrize("change, message", [
    (dict(fx=0), "fx must be positive"),
    (dict(fy=-3), "fy must be positive"),
    (dict(cx=1281), "cx=1281.0 is outside the frame"),
    (dict(cy=-1), "cy=-1.0 is outside the frame"),
    (dict(fx=math.nan), "fx must be finite"),
    (dict(cy=math.inf), "cy must be finite"),
    (dict(width=1280.5), "width must be a positive whole number"),
    (dict(height=0), "height must be a positive whole number"),
    (dict(fx="636"), "fx must be a number"),
    (dict(width=True), "width must be a number"),
    (dict(dist=[0.1, 0.2]), "dist must have 4, 5, 8, 12, 14 coefficients"),
    (dict(dist=[0.1, 0.2, 0, 0, math.nan]), r"dist\[4\] must be finite"),
])
def test_invalid_values_raise(change, message):
    with pytest.raises(IntrinsicsError, match=message):
        Intrinsics(**{**H2O_INTRINSICS, **change})


def test_invalid_json_names_file_and_problem(tmp_path):
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({**H2O_INTRINSICS, "fx": -1}))
    with pytest.raises(IntrinsicsError) as err:
        Intrinsics.from_json(path)
    assert str(err.value) == f"{path}: fx must be positive, got -1.0"
    assert isinstance(err.value, ValueError)


# --- sharp-calib CLI --------------------------------------------------------------------------------
def _h2o_text(values: dict = H2O_INTRINSICS, as_float: bool = False) -> str:
    nums = [values[k] for k in ("fx", "fy", "cx", "cy", "width", "height")]
    return " ".join(repr(float(v)) if as_float else repr(v) for v in nums) + "\n"


@pytest.mark.parametrize("as_float", [False, True])
def test_cli_h2o_import(tmp_path, capsys, as_float):
    txt = tmp_path / "cam_intrinsics.txt"
    txt.write_text(_h2o_text(as_float=as_float))
    out = tmp_path / "cam.json"
    assert calib_main(["h2o", str(txt), "-o", str(out)]) == 0
    assert json.loads(out.read_text()) == H2O_INTRINSICS
    assert out.read_text() == (REPO / "samples" / "cam.json").read_text()  # the canonical bytes
    assert "fx=636.6593" in capsys.readouterr().out


def test_cli_chessboard(tmp_path, board_folder, capsys):
    out = tmp_path / "cam.json"
    assert calib_main(["chessboard", str(board_folder), "--pattern", "9x6", "--square-mm", "25", "-o", str(out)]) == 0
    _assert_recovers(Intrinsics.from_json(out))
    stdout = capsys.readouterr().out
    assert "RMS reprojection error 0.0" in stdout and f"over {len(POSES)} views" in stdout


def test_cli_check_scales(tmp_path, capsys):
    assert calib_main(["check", str(REPO / "samples" / "cam.json"), "--frame-size", "1920x1080"]) == 0
    assert "scaled to 1920x1080: fx=954.9890" in capsys.readouterr().out


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _blank_images(folder: Path) -> Path:
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((120, 160), 200, np.uint8))
    return folder


def _mixed_sizes(folder: Path) -> Path:
    folder.mkdir()
    views = _render_views()
    cv2.imwrite(str(folder / "a.png"), views[0])
    cv2.imwrite(str(folder / "b.png"), cv2.resize(views[1], (320, 240)))
    return folder


GOOD = dict(H2O_INTRINSICS)
# name -> (builds the input in tmp_path and returns the argv, expected piece of the one-line message, exit code)
BAD_INPUTS = {
    "h2o missing file": (lambda d: ["h2o", str(d / "nope.txt")], "nope.txt: file not found", 1),
    "h2o five numbers": (lambda d: ["h2o", str(_write(d / "c.txt", "1 2 3 4 5"))], "expected 6 numbers", 1),
    "h2o not a number": (lambda d: ["h2o", str(_write(d / "c.txt", "636 636 abc 366 1280 720"))],
                         "cx is not a number: 'abc'", 1),
    "h2o zero focal": (lambda d: ["h2o", str(_write(d / "c.txt", _h2o_text({**GOOD, "fx": 0})))],
                       "fx must be positive", 1),
    "h2o principal point outside": (lambda d: ["h2o", str(_write(d / "c.txt", _h2o_text({**GOOD, "cy": 900.0})))],
                                    "cy=900.0 is outside the frame", 1),
    "h2o nan": (lambda d: ["h2o", str(_write(d / "c.txt", "nan 636 635 366 1280 720"))], "fx must be finite", 1),
    "json bad syntax": (lambda d: ["check", str(_write(d / "c.json", '{"fx": 1,'))], "not valid JSON", 1),
    "json empty": (lambda d: ["check", str(_write(d / "c.json", ""))], "not valid JSON", 1),
    "json not an object": (lambda d: ["check", str(_write(d / "c.json", "[1, 2]"))], "expected a JSON object", 1),
    "json missing key": (lambda d: ["check", str(_write(d / "c.json", json.dumps({k: v for k, v in GOOD.items()
                                                                                  if k != "cy"})))],
                         "missing key(s) cy", 1),
    "json extra key": (lambda d: ["check", str(_write(d / "c.json", json.dumps({**GOOD, "fz": 1})))],
                       "unknown key(s) 'fz'", 1),
    "json string number": (lambda d: ["check", str(_write(d / "c.json", json.dumps({**GOOD, "fy": "636"})))],
                           "fy must be a number, got '636'", 1),
    "json NaN": (lambda d: ["check", str(_write(d / "c.json", json.dumps(GOOD).replace("636.251953125", "NaN")))],
                 "fy must be finite", 1),
    "json Infinity": (lambda d: ["check", str(_write(d / "c.json",
                                                     json.dumps(GOOD).replace("636.251953125", "1e999")))],
                      "fy must be finite", 1),
    "json negative focal": (lambda d: ["check", str(_write(d / "c.json", json.dumps({**GOOD, "fx": -5})))],
                            "fx must be positive", 1),
    "json bad dist": (lambda d: ["check", str(_write(d / "c.json", json.dumps({**GOOD, "dist": [0.1]})))],
                      "dist must have", 1),
    "json is a folder": (lambda d: ["check", str(d)], "is a folder", 1),
    "aspect change": (lambda d: ["check", str(REPO / "samples" / "cam.json"), "--frame-size", "640x640"],
                      "different aspect ratio", 1),
    "frame size syntax": (lambda d: ["check", str(REPO / "samples" / "cam.json"), "--frame-size", "big"],
                          "expected WIDTHxHEIGHT", 2),
    "board missing input": (lambda d: ["chessboard", str(d / "none"), "--pattern", "9x6"], "not found", 1),
    "board empty folder": (lambda d: ["chessboard", str((d / "e").mkdir() or d / "e"), "--pattern", "9x6"],
                           "no images", 1),
    "board never found": (lambda d: ["chessboard", str(_blank_images(d / "b")), "--pattern", "9x6"],
                          "found in 0 of 5 images", 1),
    "board mixed sizes": (lambda d: ["chessboard", str(_mixed_sizes(d / "m")), "--pattern", "9x6"],
                          "differs from the first image", 1),
    "board not a video": (lambda d: ["chessboard", str(_write(d / "x.mp4", "text")), "--pattern", "9x6"],
                          "cannot open as an image or a video", 1),
    "board bad image": (lambda d: ["chessboard", str(_write(d / "x.png", "text")), "--pattern", "9x6"],
                        "cannot read this image", 1),
    "board bad pattern": (lambda d: ["chessboard", str(d), "--pattern", "9by6"], "pattern must look like 9x6", 2),
    "board negative square": (lambda d: ["chessboard", str(d), "--pattern", "9x6", "--square-mm", "-2"],
                              "expected a positive number", 2),
    "output is a folder": (lambda d: ["h2o", str(_write(d / "c.txt", _h2o_text())), "-o", str(d)], "is a folder", 1),
    "no subcommand": (lambda d: [], "required", 2),
    "unknown subcommand": (lambda d: ["calibrate"], "invalid choice", 2),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_cli_bad_input_one_message_no_output(case, tmp_path, capsys):
    build, expected, code = BAD_INPUTS[case]
    work = tmp_path / "in"
    work.mkdir()
    argv = build(work)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "cam.json"
    if argv and argv[0] in ("h2o", "chessboard") and "-o" not in argv:
        argv += ["-o", str(out)]
    assert calib_main(argv) == code
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sharp-calib: error: "), captured.err
    assert expected in lines[0]
    assert "Traceback" not in captured.err + captured.out
    assert list(out_dir.iterdir()) == []  # nothing written, not even a temporary


def test_cli_bad_input_keeps_existing_output(tmp_path):
    out = tmp_path / "cam.json"
    out.write_text("previous")
    bad = _write(tmp_path / "c.txt", "1 2 3")
    assert calib_main(["h2o", str(bad), "-o", str(out)]) == 1
    assert out.read_text() == "previous"


def test_console_script_subprocess(tmp_path):
    """The installed entry point: a bad file gives exit 1 and one stderr line (no traceback) in a real process."""
    import subprocess
    import sys

    bad = _write(tmp_path / "c.json", "{")
    run = subprocess.run([sys.executable, "-m", "calib.cli", "check", str(bad)], capture_output=True, text=True,
                         cwd=REPO)
    assert run.returncode == 1
    assert run.stderr.startswith("sharp-calib: error: ") and run.stderr.count("\n") == 1


# --- the bundled sample ---------------------------------------------------------------------------
def _make_sample_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_sample", REPO / "samples" / "make_sample.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sample_camera_is_h2o_cam4():
    path = REPO / "samples" / "cam.json"
    assert Intrinsics.from_json(path) == H2O
    assert json.loads(path.read_text()) == H2O_INTRINSICS


def test_sample_video_reads_back_and_matches_its_script():
    path = REPO / "samples" / "sample.mp4"
    assert path.stat().st_size < 2_000_000
    make_sample = _make_sample_module()
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened() and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(make_sample.FPS)
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    assert len(frames) == make_sample.NUM_FRAMES and frames[0].shape == (720, 1280, 3)
    # The committed file is what the script renders (up to mp4v compression).
    K, size = H2O.matrix(), H2O.size
    base = make_sample.background(K, size)
    for i in (0, make_sample.NUM_FRAMES - 1):
        fresh = make_sample.render(i, K, size, base)
        assert np.abs(fresh.astype(np.int16) - frames[i]).mean() < 3.0
    # Hands move: the first and last frames differ where the hands are.
    assert np.abs(frames[0].astype(np.int16) - frames[-1]).mean() > 2.0


def test_make_sample_writes_both_files(tmp_path):
    video, cam = _make_sample_module().write_sample(tmp_path, num_frames=3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam.json", "sample.mp4"]
    assert cam.read_text() == (REPO / "samples" / "cam.json").read_text()
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    cap.release()
