"""sharp-batch: many inputs, failures isolated, resumable after a kill, skip / --redo, names, jobs, H2O, Ray.

Every output folder must hold exactly what sharp-run writes for that input (checked against sharp-run
itself), so these tests compare files rather than re-deriving the networks' numbers; the tiny test
models and 320x180 clips of a few frames keep them fast.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

from runtime.batch import completion
from runtime.batch.cli import main, plan
from runtime.batch.inputs import BatchInput, InputError, assign_names, discover, resolve_cameras
from runtime.batch.report import BatchProgress, build, csv_text
from runtime.cli import main as sharp_run
from runtime.cli_errors import UsageError
from runtime.outputs import FINAL_NAMES
from tests.model_fixtures import ROOT, SAMPLE_CAM, SAMPLE_VIDEO, tiny_models

SIZE = (320, 180)  # same 16:9 aspect as samples/cam.json (1280x720)
WINDOW = ["--window", "4", "--stride", "2"]
TIMING_KEYS = ("wall_s", "frames_per_second", "latency")
SHARP_RUN_FILES = {"frames.jsonl", "actions.jsonl", "summary.json"}


@pytest.fixture(scope="module")
def models() -> Path:
    return tiny_models().models_dir


def sample_frames(count: int, offset: int = 0) -> list:
    cap = cv2.VideoCapture(str(SAMPLE_VIDEO))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.resize(f, SIZE, interpolation=cv2.INTER_AREA))
    cap.release()
    return [frames[(offset + i) % len(frames)] for i in range(count)]


def write_video(path: Path, count: int, offset: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, SIZE)
    for f in sample_frames(count, offset):
        w.write(f)
    w.release()
    return path


def write_folder(folder: Path, count: int, offset: int = 0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(sample_frames(count, offset)):
        cv2.imwrite(str(folder / f"{i:06d}.png"), f)
    return folder


def with_camera(folder: Path) -> None:
    shutil.copy(SAMPLE_CAM, folder / "cam.json")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """Two videos with the same file name in different folders, a frame folder, a corrupt video, an empty folder."""
    root = tmp_path_factory.mktemp("data")
    write_video(root / "a" / "clip.mp4", 10)
    write_video(root / "b" / "clip.mp4", 9, offset=7)
    write_folder(root / "frames", 8, offset=3)
    (root / "bad").mkdir()
    (root / "bad" / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + os.urandom(2000))
    (root / "noframes").mkdir()
    for d in ("a", "b", "frames", "bad", "noframes"):
        with_camera(root / d)
    return root


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def report(out: Path) -> dict:
    return json.loads((out / "batch.json").read_text())


def by_name(doc: dict) -> dict[str, dict]:
    return {r["name"]: r for r in doc["inputs"]}


def untimed(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


def batch(*args) -> int:
    return main([str(a) for a in args])


def sharp_run_error(capsys, *args) -> str:
    """The message sharp-run prints for a bad input (without its `sharp-run: error: ` prefix)."""
    assert sharp_run([str(a) for a in args]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("sharp-run: error: ")
    return line.removeprefix("sharp-run: error: ")


def assert_same_as_sharp_run(folder: Path, reference: Path) -> None:
    """The batch folder holds what sharp-run wrote for the same input, apart from timings."""
    assert {p.name for p in folder.iterdir()} == SHARP_RUN_FILES | {completion.DONE_NAME}
    for name in ("frames.jsonl", "actions.jsonl"):
        assert (folder / name).read_bytes() == (reference / name).read_bytes(), name
    ours, theirs = (json.loads((d / "summary.json").read_text()) for d in (folder, reference))
    assert untimed(ours) == untimed(theirs)


# --- a batch with bad inputs --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mixed_run(models, data, tmp_path_factory) -> tuple[Path, int]:
    out = tmp_path_factory.mktemp("mixed")
    rc = batch(data, data / "noframes", "--models", models, "--out", out, "--jobs", "2", "--threads", "1", *WINDOW)
    return out, rc


def test_good_inputs_complete_and_bad_ones_fail_alone(mixed_run, data, models, tmp_path, capsys):
    out, rc = mixed_run
    assert rc == 1  # some failed
    doc = report(out)
    rows = by_name(doc)
    assert set(rows) == {"a__clip.mp4", "b__clip.mp4", "frames", "bad__broken.mp4", "noframes"}
    assert {n: r["status"] for n, r in rows.items()} == {
        "a__clip.mp4": "done", "b__clip.mp4": "done", "frames": "done", "bad__broken.mp4": "failed",
        "noframes": "failed"}
    # The failures carry exactly the line sharp-run prints for the same input.
    for name, source in (("bad__broken.mp4", data / "bad" / "broken.mp4"), ("noframes", data / "noframes")):
        expected = sharp_run_error(capsys, source, "--intrinsics", SAMPLE_CAM, "--models", models,
                                   "--out", tmp_path / name)
        assert rows[name]["error"] == expected
        assert rows[name]["frames"] is None
    assert "holds no images" in rows["noframes"]["error"]
    assert {f["name"] for f in doc["failed"]} == {"bad__broken.mp4", "noframes"}
    # Each good input's folder is exactly what sharp-run writes for it.
    for name, source, frames in (("a__clip.mp4", data / "a" / "clip.mp4", 10),
                                 ("b__clip.mp4", data / "b" / "clip.mp4", 9), ("frames", data / "frames", 8)):
        reference = tmp_path / f"ref-{name}"
        assert sharp_run([str(source), "--intrinsics", str(data / "a" / "cam.json"), "--models", str(models),
                          "--out", str(reference), "--threads", "1", "--no-progress", *WINDOW]) == 0
        assert_same_as_sharp_run(out / name, reference)
        summary = json.loads((out / name / "summary.json").read_text())
        assert summary["input"]["path"] == str(source)  # the same file name in two folders: two results
        assert rows[name]["frames"] == frames == len(read_jsonl(out / name / "frames.jsonl"))
        assert rows[name]["actions"] == len(read_jsonl(out / name / "actions.jsonl"))
        assert rows[name]["intrinsics"] == str(source.parent / "cam.json" if source.is_file() else source / "cam.json")
    t = doc["totals"]
    assert (t["inputs"], t["done"], t["failed"], t["skipped"], t["frames"]) == (5, 3, 2, 0, 27)
    assert t["actions"] == sum(rows[n]["actions"] for n in ("a__clip.mp4", "b__clip.mp4", "frames"))
    assert t["frames_per_second"] == pytest.approx(27 / t["wall_s"])
    assert (doc["engine"], doc["workers"], doc["threads_per_worker"]) == ("local", 2, 1)
    assert not (out / "bad__broken.mp4").exists()  # nothing was written for an input that never opened


def test_csv_report_matches_json(mixed_run):
    out, _ = mixed_run
    doc = report(out)
    table = list(csv.DictReader((out / "batch.csv").read_text().splitlines()))
    assert [r["name"] for r in table] == [r["name"] for r in doc["inputs"]] + ["TOTAL"]
    for row, entry in zip(table, doc["inputs"]):
        assert row["status"] == entry["status"]
        assert row["frames"] == ("" if entry["frames"] is None else str(entry["frames"]))
        assert row["error"] == (entry["error"] or "")
    assert table[-1]["status"] == "3 done, 2 failed" and table[-1]["frames"] == "27"


# --- resumable ------------------------------------------------------------------------------------------
def mtimes(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}


def test_second_run_skips_redo_reruns_and_changes_rerun(models, data, tmp_path):
    out = tmp_path / "out"
    args = [data / "a" / "clip.mp4", data / "b" / "clip.mp4", "--models", models, "--out", out, *WINDOW]
    assert batch(*args) == 0
    first = {n: mtimes(out / n) for n in ("a__clip.mp4", "b__clip.mp4")}
    frames = {r["name"]: r["frames"] for r in report(out)["inputs"]}

    assert batch(*args) == 0
    doc = report(out)
    assert [r["status"] for r in doc["inputs"]] == ["skipped", "skipped"]
    assert {r["name"]: r["frames"] for r in doc["inputs"]} == frames  # from the completion records
    assert doc["totals"]["frames"] == 0 and doc["totals"]["frames_including_skipped"] == 19
    assert {n: mtimes(out / n) for n in first} == first  # nothing was touched

    assert batch(*args, "--redo") == 0
    assert [r["status"] for r in report(out)["inputs"]] == ["done", "done"]
    assert all(mtimes(out / n)["summary.json"] > first[n]["summary.json"] for n in first)

    # Another window is another result; another --threads split of the machine is not.
    assert batch(*args, "--threads", "2", "--jobs", "1") == 0
    assert [r["status"] for r in report(out)["inputs"]] == ["skipped", "skipped"]
    assert batch(*args[:-4], "--window", "5", "--stride", "2") == 0
    assert [r["status"] for r in report(out)["inputs"]] == ["done", "done"]

    # A result that lost a file is not complete any more: only that input runs again.
    (out / "a__clip.mp4" / "frames.jsonl").unlink()
    assert batch(*args[:-4], "--window", "5", "--stride", "2") == 0
    assert {r["name"]: r["status"] for r in report(out)["inputs"]} == {"a__clip.mp4": "done",
                                                                         "b__clip.mp4": "skipped"}
    assert len(read_jsonl(out / "a__clip.mp4" / "frames.jsonl")) == 10


def test_completion_record_fingerprint():
    base = dict(input_path="/x/a.mp4", options={"window": 4, "threads": 1}, models={"pose": "aa"},
                intrinsics=str(SAMPLE_CAM), segments=None)
    fp = completion.fingerprint(**base)
    assert fp == completion.fingerprint(**{**base, "options": {"window": 4, "threads": 8}})  # threads: same result
    for change in ({"options": {"window": 5, "threads": 1}}, {"models": {"pose": "ab"}},
                   {"input_path": "/x/b.mp4"}, {"intrinsics": str(ROOT / "pyproject.toml")}):
        assert completion.fingerprint(**{**base, **change}) != fp, change


def start_batch(args: list) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "runtime.batch.cli", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def wait_for_first_done(proc: subprocess.Popen, out: Path, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while not list(out.glob(f"*/{completion.DONE_NAME}")):
        assert proc.poll() is None, f"the batch ended before it could be interrupted: {proc.communicate()}"
        assert time.monotonic() < deadline, "no input finished in time"
        time.sleep(0.02)


def wait_group_gone(pgid: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    raise AssertionError("worker processes outlived the batch")


def assert_complete_or_empty(folder: Path) -> None:
    """No half-written result under a final name: either sharp-run's complete set, or none of it."""
    finals = {p.name for p in folder.iterdir() if p.name in FINAL_NAMES} if folder.exists() else set()
    if finals:
        assert finals == SHARP_RUN_FILES
        summary = json.loads((folder / "summary.json").read_text())
        assert len(read_jsonl(folder / "frames.jsonl")) == summary["frames"]


@pytest.mark.parametrize("how", ["SIGKILL", "SIGKILL-driver", "SIGINT"],
                         ids=["kill-9-everything", "kill-9-driver-only", "ctrl-c-driver"])
def test_resume_after_a_kill_finishes_only_what_is_missing(models, tmp_path, how):
    src = tmp_path / "src"
    for k in range(4):
        write_folder(src / f"seq{k}", 24, offset=5 * k)
    with_camera(src)
    out = tmp_path / "out"
    args = [*(src / f"seq{k}" for k in range(4)), "--intrinsics", src / "cam.json", "--models", models,
            "--out", out, "--jobs", "1", "--threads", "1", *WINDOW]
    proc = start_batch(args)
    wait_for_first_done(proc, out)
    if how == "SIGKILL":
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
    elif how == "SIGKILL-driver":  # orphaned workers notice at their next frame and discard their outputs
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
    else:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, err
        doc = report(out)
        assert doc["interrupted"] is True
        statuses = [r["status"] for r in doc["inputs"]]
        assert "done" in statuses and "interrupted" in statuses and "failed" not in statuses
    wait_group_gone(proc.pid)

    names = [f"seq{k}" for k in range(4)]
    done_before = {n for n in names if (out / n / completion.DONE_NAME).exists()}
    assert 1 <= len(done_before) < 4
    for n in names:
        assert_complete_or_empty(out / n)
    kept = {n: mtimes(out / n) for n in done_before}

    assert batch(*args) == 0
    doc = report(out)
    assert {r["name"]: r["status"] for r in doc["inputs"]} == {
        n: "skipped" if n in done_before else "done" for n in names}
    for n in names:
        assert (out / n / completion.DONE_NAME).exists()
        assert len(read_jsonl(out / n / "frames.jsonl")) == 24
        assert not [p.name for p in (out / n).iterdir() if p.name.startswith(".")]  # no temporaries left
    assert {n: mtimes(out / n) for n in done_before} == kept


def worker_pids(driver: int) -> list[int]:
    """The driver's sharp-batch worker processes (its spawned children, not multiprocessing's resource tracker)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if int(fields[1]) == driver and b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds the worker processes through /proc")
def test_a_worker_that_dies_fails_only_the_input_it_held(models, tmp_path):
    src = tmp_path / "src"
    for k in range(3):
        write_folder(src / f"seq{k}", 24, offset=5 * k)
    with_camera(src)
    out = tmp_path / "out"
    proc = start_batch([*(src / f"seq{k}" for k in range(3)), "--intrinsics", src / "cam.json", "--models", models,
                        "--out", out, "--jobs", "1", "--threads", "1", *WINDOW])
    wait_for_first_done(proc, out)
    deadline = time.monotonic() + 60
    while not [d for d in out.iterdir() if d.is_dir() and not (d / completion.DONE_NAME).exists()
               and any(p.name.startswith(".") for p in d.iterdir())]:  # outputs being written: mid-input
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.01)
    (worker,) = worker_pids(proc.pid)
    os.kill(worker, signal.SIGKILL)  # as the OOM killer would
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 1, err
    rows = report(out)["inputs"]
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 1 and failed[0]["error"] == "the worker process died (exit code -9) while running this input"
    assert sorted(r["status"] for r in rows) == ["done", "done", "failed"]  # a replacement finished the rest
    assert_complete_or_empty(Path(failed[0]["output"]))
    assert batch(*(src / f"seq{k}" for k in range(3)), "--intrinsics", src / "cam.json", "--models", models,
                 "--out", out, "--jobs", "1", "--threads", "1", *WINDOW) == 0
    assert sorted(r["status"] for r in report(out)["inputs"]) == ["done", "skipped", "skipped"]


# --- inputs and names -------------------------------------------------------------------------------------
def test_names_are_distinct_stable_and_safe(tmp_path):
    def names(*paths: str) -> list[str]:
        items = [BatchInput(Path(p)) for p in paths]
        assign_names(items, reserved=("batch.json",))
        return [i.name for i in items]

    assert names("/d/a/clip.mp4", "/d/b/clip.mp4") == ["a__clip.mp4", "b__clip.mp4"]
    assert names("/d/s1/h1/0/cam4/rgb", "/d/s1/h1/1/cam4/rgb") == ["0__cam4__rgb", "1__cam4__rgb"]
    assert names("/d/only.mp4") == ["only.mp4"]
    # Case-only and separator collisions, unsafe characters, a report's name: hashed, distinct, order-free.
    collide = names("/d/A.mp4", "/d/a.mp4")
    assert collide[0] != collide[1] and all(n.lower().startswith(("a.mp4-",)) for n in collide)
    assert names("/d/a.mp4", "/d/A.mp4") == collide[::-1]
    tricky = names("/d/x/a__b.mp4", "/d/x__a/b.mp4")
    assert tricky[0] != tricky[1] and all(n.startswith("x__a__b.mp4-") for n in tricky)
    odd = names("/d/my clip?.mp4", "/d/batch.json", "/d/.hidden.mp4")
    assert odd[0].startswith("my_clip_.mp4-") and odd[1].startswith("batch.json-") and odd[2].startswith("_hidden.mp4-")
    assert len(odd[0]) == len("my_clip_.mp4-") + 8


def test_discovery_search_globs_and_list_files(tmp_path):
    tree = tmp_path / "tree"
    for rel in ("a/clip.mp4", "b/clip.mp4", "b/deeper/x.avi", ".hidden/skip.mp4", "out/x/annotated.mp4"):
        write_video(tree / rel, 2)
    write_folder(tree / "frames", 2)
    write_folder(tree / "frames" / "sub", 1)  # inside a frame folder: not searched
    (tree / "empty").mkdir()
    with_camera(tree / "frames")
    (tree / "notes.md").write_text("not an input")
    out = tree / "out"  # an output folder inside the searched tree is never an input
    assert [i.path for i in discover([str(tree)], exclude=out)] == [
        tree / "a" / "clip.mp4", tree / "b" / "clip.mp4", tree / "b" / "deeper" / "x.avi", tree / "frames"]
    assert [i.path for i in discover([str(tree / "empty")])] == [tree / "empty"]  # stays an input: it fails
    assert [i.path for i in discover([str(tree / "*" / "clip.mp4"), str(tree / "a" / "clip.mp4")])] == [
        tree / "a" / "clip.mp4", tree / "b" / "clip.mp4"]  # duplicates dropped
    listing = tmp_path / "inputs.txt"
    listing.write_text(f"# clips\n{tree}/a/clip.mp4,{tree}/frames/cam.json\n\ntree/frames\n")
    items = discover([str(listing)])
    resolve_cameras(items, None)
    assert [(i.path, i.intrinsics, i.intrinsics_from) for i in items] == [
        (tree / "a" / "clip.mp4", tree / "frames" / "cam.json", "list"),
        (tree / "frames", tree / "frames" / "cam.json", "found")]  # relative to the list file's folder
    resolve_cameras(shared := [BatchInput(tree / "b" / "clip.mp4")], SAMPLE_CAM)
    assert (shared[0].intrinsics, shared[0].intrinsics_from) == (SAMPLE_CAM, "--intrinsics")
    with pytest.raises(InputError, match="matches nothing"):
        discover([str(tree / "*.nothing")])


def test_jobs_times_threads_never_exceed_the_cpus(models, data, tmp_path, capsys, monkeypatch):
    assert plan(None, None, 8, False, False) == (8, 1)
    assert plan(2, None, 8, False, False) == (2, 4)
    assert plan(None, 2, 8, False, False) == (4, 2)
    assert plan(None, 3, 8, False, False) == (2, 3)
    assert plan(None, None, 8, True, False) == (None, 1)  # a cluster sizes the pool from its own CPUs
    with pytest.raises(UsageError, match="3 x --threads 3 = 9 threads, more than the 8 CPUs"):
        plan(3, 3, 8, False, False)
    import runtime.core.cpu

    monkeypatch.setattr(runtime.core.cpu, "available_cpus", lambda *a: 2)
    assert batch(data / "a", "--models", models, "--out", tmp_path / "o", "--jobs", "3") == 1
    assert "--jobs 3 x --threads 1 = 3 threads, more than the 2 CPUs" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_batch_level_errors_are_one_line(models, data, tmp_path, capsys):
    cases = [
        ([data / "nothing*.mp4"], "matches nothing"),
        ([data / "a", "--models", tmp_path / "missing"], "models folder"),
        ([data / "a", "--every", "0"], "--every must be at least 1"),
        ([data / "a", "--engine", "local", "--address", "auto"], "--address is for --engine ray"),
        (["--h2o", data], "--h2o ROOT and --split FILE go together"),
        ([], "no inputs"),
    ]
    for args, needle in cases:
        full = [*args, "--out", tmp_path / "o"] + ([] if "--models" in args else ["--models", models])
        assert batch(*full) == 1, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("sharp-batch: error: ") and needle in err[0], (args, err)
        assert not (tmp_path / "o" / "batch.json").exists()


def test_report_totals_and_progress_line():
    rows = [dict(index=1, name="b", status="failed", frames=None, actions=None, fps=None, wall_s=0.5, error="x"),
            dict(index=0, name="a", status="done", frames=30, actions=2, fps=10.0, wall_s=3.0, error=None),
            dict(index=2, name="c", status="skipped", frames=12, actions=1, fps=9.0, wall_s=1.0, error=None)]
    doc = build(rows, {"engine": "local"}, wall_s=4.0)
    assert [r["name"] for r in doc["inputs"]] == ["a", "b", "c"]
    t = doc["totals"]
    assert (t["done"], t["failed"], t["skipped"], t["frames"], t["actions"], t["frames_including_skipped"]) == \
        (1, 1, 1, 30, 2, 42)
    assert t["frames_per_second"] == 30 / 4.0 and t["busy_s"] == 3.5 and t["frames_per_second_per_job"] == 30 / 3.5
    assert csv_text(doc).splitlines()[-1].startswith("TOTAL,\"1 done, 1 skipped, 1 failed\",30,2,7.5,4,")
    bar = BatchProgress(4, 100, enabled=False)
    bar.start -= 10.0
    bar.finished_input({"index": 0, "status": "failed", "frames": None})
    bar.frames(1, 20)
    assert bar.line() == "[####....................] 1/4 inputs (1 failed), 20/100 frames, 2.0 fps, 0:40 left"


def test_the_batch_driver_imports_no_torch(models, data, tmp_path):
    from tests.test_runtime_torch_free import BLOCKER

    script = BLOCKER + """
import json
from runtime.batch.cli import main
rc = main(sys.argv[1:])
print(json.dumps({"rc": rc, "leaked": sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)}))
"""
    proc = subprocess.run([sys.executable, "-c", script, str(data / "a"), "--models", str(models), "--out",
                           str(tmp_path / "o"), *WINDOW], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"rc": 0, "leaked": []}


# --- H2O dataset mode --------------------------------------------------------------------------------------
def shrink_pngs(folder: Path) -> None:
    for png in folder.glob("*.png"):
        cv2.imwrite(str(png), cv2.resize(cv2.imread(str(png)), SIZE, interpolation=cv2.INTER_AREA))


@pytest.fixture(scope="module")
def h2o_tree(tmp_path_factory) -> Path:
    """The synthetic set in H2O's layout; val has two sequences plus one listed but missing."""
    from sharp_ref.training.synthetic_h2o import make_synthetic_h2o

    root = tmp_path_factory.mktemp("h2o")
    make_synthetic_h2o(root, {"test": 4}, {"val": 1}, seed=5, render_actions=True)
    shrink_pngs(root / "subject2" / "k1" / "0" / "cam4" / "rgb")
    shrink_pngs(root / "subject3" / "h1" / "0" / "cam4" / "rgb")
    shutil.copytree(root / "subject2" / "k1" / "0", root / "subject2" / "k1" / "1")
    lines = (root / "action_val.txt").read_text().splitlines()
    rows = [ln.split() for ln in lines[1:]]
    extra = [[str(len(rows) + k + 1), "subject2/k1/1", *r[2:]] for k, r in enumerate(rows)]
    missing = [[str(2 * len(rows) + 1), "subject2/k1/9", *rows[0][2:]]]
    (root / "action_val.txt").write_text("\n".join([lines[0], *(" ".join(r) for r in rows + extra + missing)]) + "\n")
    return root


def test_h2o_action_split(h2o_tree, models, tmp_path, capsys):
    out = tmp_path / "out"
    split = h2o_tree / "action_val.txt"
    assert batch("--h2o", h2o_tree, "--split", split, "--models", models, "--out", out, "--jobs", "2") == 1
    doc = report(out)
    rows = by_name(doc)
    assert {n: r["status"] for n, r in rows.items()} == {
        "subject2__k1__0": "done", "subject2__k1__1": "done", "subject2__k1__9": "failed"}
    assert "cam_intrinsics.txt: file not found" in rows["subject2__k1__9"]["error"]
    table = [ln.split() for ln in split.read_text().splitlines()[1:]]
    clips = {int(r[0]): (r[1], int(r[2]), int(r[3]), int(r[4])) for r in table}  # id -> path, label, start, end
    predicted = {}
    for name, sequence in (("subject2__k1__0", "subject2/k1/0"), ("subject2__k1__1", "subject2/k1/1")):
        folder = out / name
        actions = read_jsonl(folder / "actions.jsonl")
        mine = sorted((i, c) for i, c in clips.items() if c[0] == sequence)
        assert [(int(a["segment_id"]), a["start"], a["end"]) for a in actions] == [(i, c[2], c[3]) for i, c in mine]
        predicted.update({int(a["segment_id"]): a["label_id"] for a in actions})
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["intrinsics"]["320x180"]["fx"] == pytest.approx(636.6593017578125 / 4)
        assert rows[name]["intrinsics"] == str(h2o_tree / sequence / "cam4" / "cam_intrinsics.txt")
        # Exactly what sharp-run writes for the sequence with the split as its segments.
        reference = tmp_path / f"ref-{name}"
        assert sharp_run([str(h2o_tree / sequence / "cam4" / "rgb"), "--intrinsics",
                          str(h2o_tree / sequence / "cam4" / "cam_intrinsics.txt"), "--segments", str(split),
                          "--models", str(models), "--out", str(reference), "--threads", "1", "--no-progress"]) == 0
        assert_same_as_sharp_run(folder, reference)
    challenge = json.loads((out / "action_labels.json").read_text())
    assert challenge == {"modality": "hand+obj", **{str(i): p + 1 for i, p in sorted(predicted.items())}}
    h2o = doc["h2o"]
    missing_id = max(clips)
    assert (h2o["kind"], h2o["sequences"], h2o["clips"], h2o["clips_predicted"], h2o["clips_missing"]) == \
        ("action", 3, len(clips), len(clips) - 1, [missing_id])
    right = sum(predicted[i] + 1 == clips[i][1] for i in predicted)
    assert h2o["top1_accuracy"] == pytest.approx(right / len(predicted)) and h2o["top1_over_clips"] == len(predicted)


def test_h2o_pose_split_by_bare_name(h2o_tree, models, tmp_path):
    out = tmp_path / "out"
    assert batch("--h2o", h2o_tree, "--split", "pose_test.txt", "--models", models, "--out", out, *WINDOW) == 0
    doc = report(out)
    assert [(r["name"], r["status"], r["frames"]) for r in doc["inputs"]] == [("subject3__h1__0", "done", 4)]
    assert doc["h2o"]["kind"] == "pose" and doc["h2o"]["frames_listed"] == 4 and doc["h2o"]["challenge_file"] is None
    assert not (out / "action_labels.json").exists()


def test_h2o_split_format_errors(h2o_tree, models, tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("subject1/h1/0/cam9/rgb/000000.png\n")
    assert batch("--h2o", h2o_tree, "--split", bad, "--models", models, "--out", tmp_path / "o") == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("sharp-batch: error: ") and "line 1" in err and "pose list" in err


# --- Ray ----------------------------------------------------------------------------------------------------
def comparable_record(folder: Path) -> dict:
    record = json.loads((folder / completion.DONE_NAME).read_text())
    record["outputs"] = sorted(record["outputs"])  # summary.json's size moves with its timing digits
    return {k: v for k, v in record.items() if k not in TIMING_KEYS}


def test_ray_engine_gives_the_local_engines_files(mixed_run, models, data, tmp_path):
    pytest.importorskip("ray.data", reason="the Ray engine needs the optional extra sharp-edge[cluster] (ray[data])")
    local, _ = mixed_run
    out = tmp_path / "ray"
    rc = batch(data, data / "noframes", "--models", models, "--out", out, "--jobs", "2", "--threads", "1",
               "--engine", "ray", *WINDOW)
    assert rc == 1
    ray_doc, local_doc = report(out), report(local)
    assert (ray_doc["engine"], ray_doc["workers"], ray_doc["threads_per_worker"]) == ("ray", 2, 1)

    def essentials(doc: dict) -> list:
        return [(r["name"], r["status"], r["frames"], r["actions"], r["error"]) for r in doc["inputs"]]

    assert essentials(ray_doc) == essentials(local_doc)
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == sorted(p.name for p in local.iterdir() if p.is_dir()) == ["a__clip.mp4", "b__clip.mp4", "frames"]
    for name in folders:
        assert sorted(p.name for p in (out / name).iterdir()) == sorted(p.name for p in (local / name).iterdir())
        for f in ("frames.jsonl", "actions.jsonl"):
            assert (out / name / f).read_bytes() == (local / name / f).read_bytes(), (name, f)
        ours, theirs = (json.loads((d / name / "summary.json").read_text()) for d in (out, local))
        assert untimed(ours) == untimed(theirs)
        assert comparable_record(out / name) == comparable_record(local / name)
