"""The runtime never imports torch (nor onnx / onnxsim): an edge install has onnxruntime, numpy and OpenCV only.

Proved in a fresh interpreter where importing torch, torchvision, onnx or onnxsim raises ImportError:
every module of the `runtime` package imports, and sharp-run processes the sample clip end to end.
"""

from __future__ import annotations

import json
import subprocess
import sys

from tests.model_fixtures import ROOT, SAMPLE_CAM, SAMPLE_VIDEO, tiny_models

BLOCKED = ("torch", "torchvision", "onnx", "onnxsim", "PIL", "safetensors")  # edge installs have none of these

BLOCKER = f"BLOCKED = {BLOCKED!r}\n" + """
import importlib.abc, sys

class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is blocked: the runtime must not need it")
        return None

sys.meta_path.insert(0, Blocker())
"""

SCRIPT = BLOCKER + """
import importlib, json, pkgutil
try:
    import torch
except ImportError:
    pass
else:
    raise SystemExit("the blocker did not block torch")
import runtime
names = sorted(m.name for m in pkgutil.walk_packages(runtime.__path__, "runtime."))
for name in names:
    importlib.import_module(name)
from runtime.cli import main
rc = main(sys.argv[1:])
leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print(json.dumps({"modules": names, "rc": rc, "leaked": leaked}))
"""


def test_runtime_imports_and_runs_without_torch(tmp_path):
    models = tiny_models().models_dir
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(models),
         "--out", str(out), "--render", "--window", "16", "--stride", "8", "--no-progress"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["rc"] == 0 and report["leaked"] == []
    for needed in ("runtime.cli", "runtime.cli_errors", "runtime.pipeline", "runtime.stage_models", "runtime.camera",
                   "runtime.records", "runtime.run_summary", "runtime.latency", "runtime.models", "runtime.session",
                   "runtime.sources", "runtime.windows", "runtime.outputs", "runtime.progress", "runtime.render"):
        assert needed in report["modules"]
    assert len((out / "frames.jsonl").read_text().splitlines()) == 32
    assert [json.loads(x)["end"] for x in (out / "actions.jsonl").read_text().splitlines()] == [15, 23, 31]
    assert (out / "annotated.mp4").stat().st_size > 0


def test_blocker_really_blocks_torch():
    """The check above would pass vacuously if the blocker let torch through."""
    proc = subprocess.run([sys.executable, "-c", BLOCKER + "import torch"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode != 0 and "torch is blocked" in proc.stderr
