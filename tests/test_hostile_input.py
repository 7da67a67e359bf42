"""Hostile and careless input (issue 15): each case gives one clear `prog: error:` line (or the documented
behaviour), never a traceback, and creates, changes or deletes nothing but what the command is meant to write.

Every CLI runs in a real subprocess (real exit status, real file descriptor 2, so a stray libpng line is
seen), in a scratch folder that is snapshotted before and after: names, kinds, sizes, mtimes, sha256s.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.core.cpu import available_cpus
from tests.model_fixtures import ROOT, SAMPLE_CAM, SAMPLE_VIDEO, copy_models, tiny_models

TIMEOUT_S = 300
MODULES = {"sharp-run": "runtime.cli", "sharp-export": "export.cli", "sharp-calib": "calib.cli",
           "sharp-bench": "runtime.bench"}
CAM = json.loads(SAMPLE_CAM.read_text())
DEAD_PID = 4_000_000  # above Linux's default pid_max range in use; checked dead below


@pytest.fixture(scope="module")
def models() -> Path:
    return tiny_models().models_dir


# --- the scratch folder --------------------------------------------------------------------------------
class Work:
    """Builds inputs inside one scratch folder `ws`; `models` is the shared tiny models folder (read only)."""

    def __init__(self, ws: Path, models: Path) -> None:
        self.ws, self.models = ws, models
        ws.mkdir(parents=True)
        self.out = ws / "out"

    def write(self, name: str, content: str | bytes) -> Path:
        p = self.ws / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(content.encode() if isinstance(content, str) else content)
        return p

    def cam(self, name: str = "cam.json", **changes) -> Path:
        return self.write(name, json.dumps({**CAM, **changes}))

    def frames(self, name: str = "rgb", sizes: list[tuple[int, int]] | None = None, broken: dict | None = None) -> Path:
        folder = self.ws / name
        folder.mkdir(parents=True)
        for i, (w, h) in enumerate(sizes or [(320, 180)] * 3):
            img = np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8)
            cv2.imwrite(str(folder / f"{i:06d}.png"), img)
        for name_, data in (broken or {}).items():
            (folder / name_).write_bytes(data)
        return folder

    def mjpeg(self, name: str, sizes: list[tuple[int, int]]) -> Path:
        """A motion-JPEG stream whose frames carry their own sizes (one packet a frame)."""
        jpegs = [cv2.imencode(".jpg", np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8))[1]
                 for i, (w, h) in enumerate(sizes)]
        return self.write(name, b"".join(j.tobytes() for j in jpegs))

    def model_copy(self, name: str = "m", **manifest_changes) -> Path:
        """A copy of the models folder; `pose=...` edits the pose.onnx manifest entry."""
        dst = copy_models(self.models, self.ws / name)
        for stage, changes in manifest_changes.items():
            doc = json.loads((dst / "manifest.json").read_text())
            for e in doc["files"]:
                if e["file"] == f"{stage}.onnx":
                    e.update(changes)
            (dst / "manifest.json").write_text(json.dumps(doc))
        return dst

    def run(self, inp: Path | str, *extra, cam: Path = SAMPLE_CAM, models: Path | None = None,
            out: Path | None = None) -> list[str]:
        return [str(inp), "--intrinsics", str(cam), "--models", str(models or self.models),
                "--out", str(out or self.out), "--no-progress", *map(str, extra)]


def snapshot(*roots: Path) -> dict[str, tuple]:
    """Every entry under the roots, never following links: kind, size, mtime and sha256 (files), target (links)."""
    out: dict[str, tuple] = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames + filenames:
                p = os.path.join(dirpath, name)
                st = os.lstat(p)
                if stat.S_ISLNK(st.st_mode):
                    out[p] = ("link", os.readlink(p))
                elif stat.S_ISDIR(st.st_mode):
                    out[p] = ("folder",)
                elif stat.S_ISREG(st.st_mode):
                    out[p] = ("file", st.st_size, st.st_mtime_ns, hashlib.sha256(Path(p).read_bytes()).hexdigest())
                else:
                    out[p] = ("other", stat.S_IFMT(st.st_mode))
    return out


def changes(before: dict, after: dict) -> set[str]:
    return {p for p in before.keys() | after.keys() if before.get(p) != after.get(p)}


def run_tool(tool: str, argv: list[str], cwd: Path, timeout: float = TIMEOUT_S) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("SHARP_DEBUG", None)
    return subprocess.run([sys.executable, "-m", MODULES[tool], *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


# --- inputs that need a little building ----------------------------------------------------------------
def truncated_png(w: Work) -> bytes:
    _, png = cv2.imencode(".png", np.random.default_rng(9).integers(0, 256, (180, 320, 3), dtype=np.uint8))
    return png.tobytes()[:300]  # a real signature and header, then nothing


def integer_action_checkpoint(w: Work, suffix: str) -> Path:
    import torch

    from sharp_ref.action_transformer import build_action_transformer

    sd = {k: (v * 100).to(torch.int32) for k, v in build_action_transformer(None)[0].state_dict().items()}
    path = w.ws / f"action_int32{suffix}"
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    else:
        torch.save(sd, path)
    return path


def fifo(w: Work, name: str) -> Path:
    path = w.ws / name
    os.mkfifo(path)
    return path


def planted_links(w: Work) -> list[str]:
    """--out holding summary.json as a link to a victim file, and a dead run's staging name linking a victim folder."""
    victim = w.write("victim.txt", "precious")
    (w.ws / "victim_dir").mkdir()
    (w.ws / "victim_dir" / "keep.txt").write_text("keep")
    w.out.mkdir()
    os.symlink(victim, w.out / "summary.json")
    os.symlink(w.ws / "victim_dir", w.out / f".sharp-staging.{DEAD_PID}.planted")
    return w.run(w.frames())


def input_at_final_name(w: Work, name: str, *extra: str) -> list[str]:
    w.out.mkdir()
    target = w.out / name
    target.write_bytes(SAMPLE_VIDEO.read_bytes())
    return w.run(target, *extra)


def unwritable_out(w: Work) -> list[str]:
    if os.geteuid() == 0:  # root writes anywhere permissions allow nothing: use a place no one can create in
        return w.run(w.frames(), out=Path("/proc/sharp-hostile-out/run"))
    locked = w.ws / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    return w.run(w.frames(), out=locked / "out")


def corrupt_pose(w: Work) -> list[str]:
    m = w.model_copy("corrupt")
    data = (m / "pose.onnx").read_bytes()
    (m / "pose.onnx").write_bytes(data[: len(data) // 2])
    doc = json.loads((m / "manifest.json").read_text())
    for e in doc["files"]:
        if e["file"] == "pose.onnx":
            e["sha256"] = hashlib.sha256((m / "pose.onnx").read_bytes()).hexdigest()
    (m / "manifest.json").write_text(json.dumps(doc))
    return w.run(w.frames(), models=m)


def model_links_to_dev_zero(w: Work) -> list[str]:
    m = w.model_copy("m")
    (m / "pose.onnx").unlink()
    os.symlink("/dev/zero", m / "pose.onnx")
    return w.run(w.frames(), models=m)


def outside_entry(w: Work, how: str) -> list[str]:
    """A manifest entry naming a real, matching pose.onnx outside the models folder."""
    elsewhere = w.ws / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "pose.onnx").write_bytes((w.models / "pose.onnx").read_bytes())
    name = "../elsewhere/pose.onnx" if how == "relative" else str(elsewhere / "pose.onnx")
    return w.run(w.frames(), models=w.model_copy("m", pose={"file": name}))


def summary_says(key: str, value) -> Callable[[Work], None]:
    def check(w: Work) -> None:
        assert json.loads((w.out / "summary.json").read_text())[key] == value

    return check


def links_replaced_not_followed(w: Work) -> None:
    assert not (w.out / "summary.json").is_symlink()
    assert json.loads((w.out / "summary.json").read_text())["frames"] == 3
    assert (w.out / f".sharp-staging.{DEAD_PID}.planted").is_symlink()  # not ours: neither followed nor removed


def empty_video(w: Work) -> list[str]:
    path = w.ws / "empty.mp4"
    cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 36)).release()
    return w.run(path)


# --- the table ---------------------------------------------------------------------------------------------
@dataclass
class Case:
    tool: str
    build: Callable[[Work], list[str]]
    needles: tuple[str, ...]
    rc: int = 1
    writes: tuple[str, ...] = ()  # paths under the scratch folder the command may create or change
    absent: tuple[str, ...] = ()  # must not appear in the output
    check: Callable[[Work], None] | None = None


RUN_OUTPUTS = ("out", "out/frames.jsonl", "out/actions.jsonl", "out/summary.json")

CASES: dict[str, Case] = {
    # 1. unbounded threads
    "run threads 1000": Case("sharp-run", lambda w: w.run(w.frames(), "--threads", 1000),
                             ("--threads 1000 is more than the", "--oversubscribe")),
    "run threads oversubscribed beyond 8 per CPU": Case(
        "sharp-run", lambda w: w.run(w.frames(), "--threads", 8 * available_cpus() + 1, "--oversubscribe"),
        ("threads per CPU",)),
    "run threads 0": Case("sharp-run", lambda w: w.run(w.frames(), "--threads", 0), ("--threads must be at least 1",)),
    # 2. links planted in --out
    "run planted links": Case("sharp-run", planted_links, ("wrote frames.jsonl",), rc=0, writes=RUN_OUTPUTS,
                              check=links_replaced_not_followed),
    # 3. an input under one of --out's final names
    "run input is OUT/annotated.mp4": Case("sharp-run", lambda w: input_at_final_name(w, "annotated.mp4"),
                                           ("would replace the input", "annotated.mp4")),
    "run input is OUT/annotated.mp4 with --render": Case(
        "sharp-run", lambda w: input_at_final_name(w, "annotated.mp4", "--render"), ("would replace the input",)),
    "run intrinsics is OUT/summary.json": Case(
        "sharp-run", lambda w: (w.out.mkdir(), w.run(w.frames(), cam=w.cam("out/summary.json")))[1],
        ("writing summary.json there would replace the input",)),
    # 5. manifest entries outside the models folder
    "run manifest ../ path": Case("sharp-run", lambda w: outside_entry(w, "relative"),
                                  ("plain file name", "../elsewhere/pose.onnx")),
    "run manifest absolute path": Case("sharp-run", lambda w: outside_entry(w, "absolute"), ("plain file name",)),
    "run manifest /etc/shadow": Case("sharp-run", lambda w: w.run(w.frames(), models=w.model_copy(
        pose={"file": "/etc/shadow"})), ("plain file name", "/etc/shadow"), absent=("sha256", "does not match")),
    "run manifest file 123": Case("sharp-run", lambda w: w.run(w.frames(), models=w.model_copy(pose={"file": 123})),
                                  ("must be a file name string, got 123",), absent=("internal error",)),
    "run model file links to /dev/zero": Case("sharp-run", model_links_to_dev_zero, ("pose.onnx is not a regular file",)),
    # 7. silently dropped input
    "run segments -5,2 first": Case("sharp-run", lambda w: w.run(w.frames(), "--segments", w.write("s.csv", "-5,2\n0,2\n")),
                                    ("s.csv line 1: start must not be negative, got -5",)),
    "run segments -1,2 alone": Case("sharp-run", lambda w: w.run(w.frames(), "--segments", w.write("s.csv", "-1,2\n")),
                                    ("s.csv line 1: start must not be negative",)),
    "run segments inverted": Case("sharp-run", lambda w: w.run(w.frames(), "--segments", w.write("s.csv", "0,2\n5,3\n")),
                                  ("s.csv line 2: end 3 is before start 5",)),
    "run segments header kept": Case("sharp-run", lambda w: w.run(w.frames(), "--segments",
                                                                  w.write("s.csv", "start,end\n0,2\n")),
                                     ("wrote frames.jsonl",), rc=0, writes=RUN_OUTPUTS,
                                     check=summary_says("actions", 1)),
    "run video aspect changes mid-stream": Case(
        "sharp-run", lambda w: w.run(w.mjpeg("v.mjpeg", [(320, 180)] * 3 + [(320, 240)] * 2)),
        ("frame 3 (coded at 320x240, decoded as 320x180)", "different aspect ratio")),
    "run folder aspect changes mid-stream": Case(
        "sharp-run", lambda w: w.run(w.frames(sizes=[(320, 180)] * 2 + [(320, 240)])),
        ("frame 2", "frame size 320x240 has a different aspect ratio")),
    "run video size changes, aspect holds": Case(
        "sharp-run", lambda w: w.run(w.mjpeg("v.mjpeg", [(320, 180)] * 2 + [(640, 360)] * 2)), ("wrote",), rc=0,
        writes=RUN_OUTPUTS,
        check=summary_says("coded_frame_sizes", [[320, 180], [640, 360]])),
    "run folder size changes, aspect holds": Case(
        "sharp-run", lambda w: w.run(w.frames(sizes=[(320, 180), (640, 360)])), ("wrote",), rc=0, writes=RUN_OUTPUTS,
        check=summary_says("frame_sizes", [[320, 180], [640, 360]])),
    # 8. unbounded reads
    "run intrinsics /dev/zero": Case("sharp-run", lambda w: w.run(w.frames(), cam=Path("/dev/zero")),
                                     ("/dev/zero: is not a regular file",)),
    "run intrinsics FIFO": Case("sharp-run", lambda w: w.run(w.frames(), cam=fifo(w, "cam.json")),
                                ("cam.json: is not a regular file",)),
    "run intrinsics 100 KB": Case("sharp-run", lambda w: w.run(w.frames(), cam=w.write("cam.json", " " * 100_000)),
                                  ("is larger than 64 KiB",)),
    "run segments /dev/zero": Case("sharp-run", lambda w: w.run(w.frames(), "--segments", "/dev/zero"),
                                   ("/dev/zero: is not a regular file",)),
    # 9. smaller ones
    "run fx 1e300": Case("sharp-run", lambda w: w.run(w.frames(), cam=w.cam(fx=1e300)), ("fx=1e+300 px is outside",)),
    "run fx 1e-300": Case("sharp-run", lambda w: w.run(w.frames(), cam=w.cam(fx=1e-300)), ("fx=1e-300 px is outside",)),
    "run fps -5": Case("sharp-run", lambda w: w.run(w.frames(), "--fps", "-5"), ("--fps must be a finite number above 0",)),
    "run fps nan": Case("sharp-run", lambda w: w.run(w.frames(), "--fps", "nan"), ("--fps must be a finite number",)),
    "run fps inf": Case("sharp-run", lambda w: w.run(w.frames(), "--fps", "inf"), ("--fps must be a finite number",)),
    "run out is a file": Case("sharp-run", lambda w: w.run(w.frames(), out=w.write("f.txt", "x")),
                              ("output folder", "exists and is not a folder")),
    "run out under a file": Case("sharp-run", lambda w: w.run(w.frames(), out=w.write("f.txt", "x") / "sub"),
                                 ("output folder", "is a file, not a folder")),
    "run corrupt png mid-folder": Case("sharp-run", lambda w: w.run(w.frames(broken={"000001.png": b"not a png"})),
                                       ("000001.png: not an image OpenCV can read",), absent=("libpng",)),
    "run truncated png mid-folder": Case("sharp-run", lambda w: w.run(w.frames(broken={"000001.png": truncated_png(w)})),
                                         ("000001.png: not an image OpenCV can read",), absent=("libpng",)),
    # already handled (README's bad-input list): they must stay handled
    "run missing video": Case("sharp-run", lambda w: w.run(w.ws / "missing.mp4"), ("missing.mp4: no such file",)),
    "run text as video": Case("sharp-run", lambda w: w.run(w.write("notes.mp4", "not a video")),
                              ("notes.mp4: not a video OpenCV can decode",)),
    "run zero frames": Case("sharp-run", empty_video, ("empty.mp4",)),
    "run folder without images": Case("sharp-run", lambda w: w.run((w.write("d/readme.txt", "x")).parent),
                                      ("holds no images",)),
    "run corrupt onnx": Case("sharp-run", corrupt_pose, ("pose.onnx", "onnxruntime cannot load it")),
    "run manifest mismatch": Case("sharp-run", lambda w: w.run(w.frames(), models=w.model_copy(pose={"sha256": "0" * 64})),
                                  ("pose.onnx", "does not match manifest.json")),
    "run cam.json missing keys": Case("sharp-run", lambda w: w.run(w.frames(), cam=w.write("c.json", '{"fx": 600}')),
                                      ("missing key(s)",)),
    "run cam.json not JSON": Case("sharp-run", lambda w: w.run(w.frames(), cam=w.write("c.json", "{nope")),
                                  ("not valid JSON",)),
    "run unknown provider": Case("sharp-run", lambda w: w.run(w.frames(), "--provider", "npu"), ("unknown provider 'npu'",)),
    "run unwritable out": Case("sharp-run", unwritable_out, ("output folder",)),
    "run stride above window": Case("sharp-run", lambda w: w.run(w.frames(), "--window", 4, "--stride", 8),
                                    ("--stride 8 is larger than --window 4",)),
    # sharp-export
    "export stages ,": Case("sharp-export", lambda w: ["--stages", ",", "--out", str(w.out)], ("names no stage",)),
    "export partial after a failure": Case(
        "sharp-export", lambda w: (w.write("out/keep.txt", "mine"), ["--stages", "action,pose", "--pose-weights",
                                   str(w.write("trunc.pth", os.urandom(1000))), "--out", str(w.out)])[1],
        ("trunc.pth: cannot be read", "nothing was written")),
    "export int32 action .pth": Case(
        "sharp-export", lambda w: ["--stages", "action", "--action-weights", str(integer_action_checkpoint(w, ".pth")),
                                   "--out", str(w.out)], ("integer (expected floating point)", "linear_mapper.weight")),
    "export int32 action .safetensors": Case(
        "sharp-export", lambda w: ["--stages", "action", "--action-weights",
                                   str(integer_action_checkpoint(w, ".safetensors")), "--out", str(w.out)],
        ("integer (expected floating point)", "(int32)")),
    "export action weights a folder": Case(
        "sharp-export", lambda w: ["--stages", "action", "--action-weights", str(w.ws), "--out", str(w.out)],
        ("not a file (a folder)",), absent=("no such checkpoint file",)),
    "export detector weights a folder": Case(
        "sharp-export", lambda w: ["--stages", "detector", "--detector-weights", str(w.ws), "--out", str(w.out)],
        ("not a file (a folder)",), absent=("no such checkpoint file",)),
    "export out is a file": Case("sharp-export", lambda w: ["--stages", "action", "--out", str(w.write("f", "x"))],
                                 ("exists and is not a folder",)),
    "export input among the outputs": Case(
        "sharp-export", lambda w: ["--stages", "action", "--action-weights", str(w.write("out/action.onnx", "x")),
                                   "--out", str(w.out)], ("would replace the input",)),
    "export later stage's checkpoint missing": Case(
        "sharp-export", lambda w: ["--stages", "action,pose", "--pose-weights", "missing.pth", "--out", str(w.out)],
        ("missing.pth: no such checkpoint file (--pose-weights)",), absent=("wrote action.onnx",)),
    "export unknown stage": Case("sharp-export", lambda w: ["--stages", "pose,nope", "--out", str(w.out)],
                                 ("unknown stage(s) nope",)),
    "export missing checkpoint": Case(
        "sharp-export", lambda w: ["--stages", "action", "--action-weights", "missing.pth", "--out", str(w.out)],
        ("no such checkpoint file",)),
    # sharp-calib
    "calib check /dev/zero": Case("sharp-calib", lambda w: ["check", "/dev/zero"], ("/dev/zero: is not a regular file",)),
    "calib check 1 MB file": Case("sharp-calib", lambda w: ["check", str(w.write("c.json", "1" * 1_000_000))],
                                  ("is larger than 64 KiB",)),
    "calib h2o X -o X": Case("sharp-calib", lambda w: ["h2o", str(w.write("c.txt", "636 636 635 366 1280 720")),
                                                       "-o", str(w.ws / "c.txt")], ("would overwrite the input",)),
    "calib h2o fx 1e300": Case("sharp-calib", lambda w: ["h2o", str(w.write("c.txt", "1e300 636 635 366 1280 720")),
                                                         "-o", str(w.ws / "cam.json")], ("fx=1e+300 px is outside",)),
    "calib -o a folder": Case("sharp-calib", lambda w: ["h2o", str(w.write("c.txt", "636 636 635 366 1280 720")),
                                                        "-o", str(w.ws)], ("is a folder",)),
    "calib -o under a file": Case("sharp-calib", lambda w: ["h2o", str(w.write("c.txt", "636 636 635 366 1280 720")),
                                                            "-o", str(w.ws / "c.txt" / "cam.json")],
                                  ("is a file, not a folder",)),
    "calib chessboard /dev/zero": Case("sharp-calib", lambda w: ["chessboard", "/dev/zero", "--pattern", "9x6",
                                                                 "-o", str(w.ws / "cam.json")], ("not a regular file",)),
    "calib h2o missing": Case("sharp-calib", lambda w: ["h2o", str(w.ws / "nope.txt"), "-o", str(w.ws / "cam.json")],
                              ("nope.txt: file not found",)),
    # sharp-bench
    "bench threads 0": Case("sharp-bench", lambda w: ["--models", str(w.models), "--threads", "0"],
                            ("--threads must be at least 1",)),
    "bench threads 1000": Case("sharp-bench", lambda w: ["--models", str(w.models), "--threads", "1000"],
                               ("--threads 1000 is more than",)),
    "bench out a folder": Case("sharp-bench", lambda w: ["--models", str(w.models), "--out", str(w.ws)],
                               ("is a folder; give a file name",)),
    "bench out under a file": Case("sharp-bench", lambda w: ["--models", str(w.models), "--out",
                                                             str(w.write("f", "x") / "r.json")],
                                   ("is a file, not a folder",)),
    "bench out is the intrinsics": Case(
        "sharp-bench", lambda w: ["--models", str(w.models), "--video", str(SAMPLE_VIDEO), "--intrinsics",
                                  str(w.cam()), "--out", str(w.ws / "cam.json")], ("would overwrite the input",)),
    "bench stages ,": Case("sharp-bench", lambda w: ["--models", str(w.models), "--stages", ","], ("names no stage",)),
    "bench batch 100000": Case("sharp-bench", lambda w: ["--models", str(w.models), "--batch", "100000"],
                               ("--batch must be between 1 and 256",)),
    "bench min-seconds nan": Case("sharp-bench", lambda w: ["--models", str(w.models), "--min-seconds", "nan"],
                                  ("--min-seconds must be a finite number",)),
    "bench manifest /etc/shadow": Case("sharp-bench", lambda w: ["--models", str(w.model_copy(
        pose={"file": "/etc/shadow"}))], ("plain file name",), absent=("sha256",)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_hostile_input(name, models, tmp_path):
    case = CASES[name]
    w = Work(tmp_path / "ws", models)
    argv = case.build(w)
    before = snapshot(w.ws, models)
    proc = run_tool(case.tool, argv, cwd=w.ws)
    after = snapshot(w.ws, models)
    err = proc.stderr
    assert "Traceback" not in err + proc.stdout, err
    assert proc.returncode == case.rc, err
    if case.rc:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"{case.tool}: error: "), err
    for needle in case.needles:
        assert needle in err + proc.stdout, err
    for needle in case.absent:
        assert needle not in err + proc.stdout, err
    allowed = {str(w.ws / p) for p in case.writes}
    assert changes(before, after) <= allowed, f"touched {sorted(changes(before, after) - allowed)}"
    if case.check is not None:
        case.check(w)


def test_dead_pid_is_dead():
    with pytest.raises(ProcessLookupError):
        os.kill(DEAD_PID, 0)


# --- the atomic-output mechanism, directly -----------------------------------------------------------
def test_exclusive_create_never_follows_a_planted_link(tmp_path):
    from runtime.core.atomic import open_exclusive

    victim = tmp_path / "victim"
    victim.write_text("precious")
    os.symlink(victim, tmp_path / "name")
    with pytest.raises(FileExistsError):
        open_exclusive(tmp_path / "name")
    assert victim.read_text() == "precious"


def test_stale_staging_cleared_only_when_ours_and_dead(tmp_path):
    from runtime.core.atomic import Staging, clear_stale_staging

    dead = tmp_path / f".sharp-staging.{DEAD_PID}.abc"
    dead.mkdir()
    (dead / "frames.jsonl").write_text("half")
    alive = tmp_path / f".sharp-staging.{os.getppid()}.abc"  # a live process (pytest's parent)
    alive.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "keep").write_text("keep")
    os.symlink(tmp_path / "elsewhere", tmp_path / f".sharp-staging.{DEAD_PID}.link")
    (tmp_path / "user.txt").write_text("mine")
    assert clear_stale_staging(tmp_path) == [dead.name]
    assert alive.is_dir() and (tmp_path / "elsewhere" / "keep").read_text() == "keep"
    staging = Staging(tmp_path / "new" / "deeper").open()
    staging.write_text("a.txt", "x")
    staging.discard()  # removes its own folder and the two levels it created, nothing else
    assert not (tmp_path / "new").exists() and (tmp_path / "user.txt").read_text() == "mine"


# --- signals: a long inference is ended, not waited for --------------------------------------------------
def slow_depth_models(models: Path, dst: Path, matmuls: int = 2000, n: int = 1024) -> Path:
    """The tiny models with a depth.onnx that computes the same map after `matmuls` (n x n) products that
    depend on the input (so nothing folds them away): >= 20 s a frame on one fast core, minutes here."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    copy_models(models, dst)
    model = onnx.load(str(dst / "depth.onnx"))
    g = model.graph
    out = g.output[0].name
    for node in g.node:
        node.output[:] = [f"{out}_fast" if o == out else o for o in node.output]
    g.initializer.extend([numpy_helper.from_array(np.eye(n, dtype=np.float32), "slow_w"),
                          numpy_helper.from_array(np.array([n, n], np.int64), "slow_shape"),
                          numpy_helper.from_array(np.zeros((), np.float32), "slow_zero")])
    nodes = [helper.make_node("ReduceMean", [g.input[0].name], ["slow_0"], keepdims=0),
             helper.make_node("Expand", ["slow_0", "slow_shape"], ["slow_y0"])]
    for i in range(matmuls):
        nodes.append(helper.make_node("MatMul", [f"slow_y{i}", "slow_w"], [f"slow_y{i + 1}"]))
    nodes += [helper.make_node("ReduceMean", [f"slow_y{matmuls}"], ["slow_s"], keepdims=0),
              helper.make_node("Mul", ["slow_s", "slow_zero"], ["slow_z"]),
              helper.make_node("Add", [f"{out}_fast", "slow_z"], [out])]
    g.node.extend(nodes)
    assert g.output[0].type.tensor_type.elem_type == TensorProto.FLOAT
    onnx.save(model, str(dst / "depth.onnx"))
    doc = json.loads((dst / "manifest.json").read_text())
    for e in doc["files"]:
        if e["file"] == "depth.onnx":
            e["sha256"] = hashlib.sha256((dst / "depth.onnx").read_bytes()).hexdigest()
    (dst / "manifest.json").write_text(json.dumps(doc))
    return dst


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_ends_a_long_inference_and_leaves_nothing(models, tmp_path, sig):
    w = Work(tmp_path / "ws", models)
    slow = slow_depth_models(models, tmp_path / "slow")
    argv = w.run(w.frames(), "--threads", "1", models=slow)
    before = snapshot(w.ws, models)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "runtime.cli", *argv], cwd=w.ws, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list(w.out.glob(".sharp-staging.*/frames.jsonl")):  # outputs open: frame 0's depth is next
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run never started"
            time.sleep(0.05)
        time.sleep(1.0)  # well inside the first depth inference
        assert proc.poll() is None
        proc.send_signal(sig)
        # generous: the inference alone has >= 20 s left on any CPU, so this only passes if it was ended
        _, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert changes(before, snapshot(w.ws, models)) == set()  # no final names, no temporaries, no --out
