"""The stage registry (runtime.stages): every stage listed once, and every entry has every part.

Each part is exercised, not just looked up: the input builder makes the contract's inputs from a frame,
the bench feed the same at a batch of 3, the drift metrics name every bound, the parity fields name
contract outputs, and every torch-side import path resolves to what it says.
"""

from __future__ import annotations

import argparse
import inspect
import json

import numpy as np
import pytest

from runtime.core import contract as C
from runtime.core import drift as D
from runtime.core import facts as F
from runtime.core import parity as P
from runtime.stages import (
    ALL_STAGES,
    DEPTH_BACKENDS,
    STAGES,
    WEIGHTS_FLAGS,
    DepthBackend,
    Stage,
    resolve,
    stage,
    weights_needed,
)

SYMBOLS = {"batch": 1, "anchors": 7, "5+nc": 13, "depth_h": 96, "depth_w": 128}


def frame(h: int = 180, w: int = 320) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)


def camera() -> np.ndarray:
    return np.array([[300.0, 0, 160], [0, 300, 90], [0, 0, 1]])


def built_inputs(entry: Stage) -> dict[str, np.ndarray]:
    """The stage's inputs from one frame through its registry builder."""
    depth = np.random.default_rng(1).random((1, 1, 96, 128), dtype=np.float32)
    calls = {"depth": lambda: entry.inputs(frame(), entry.facts()),
             "pose": lambda: entry.inputs(frame(), depth, camera(), F.DEFAULT_THRESHOLD, entry.facts()),
             "frame": lambda: entry.inputs(frame(), camera(), F.DEFAULT_THRESHOLD, entry.facts()),
             "detector": lambda: entry.inputs(frame(), entry.facts())[0],
             "action": lambda: entry.inputs(np.zeros((F.CLIP_LENGTH, F.FRAME_VECTOR_LENGTH), np.float32))}
    return calls[entry.name]()


def fits(spec: C.TensorSpec, array: np.ndarray, batch: int) -> bool:
    want = [batch if d == "batch" else d for d in spec.shape]
    return array.dtype == np.dtype(spec.dtype) and len(want) == array.ndim and all(
        isinstance(d, str) or d == n for d, n in zip(want, array.shape))


def test_the_registry_lists_the_five_stages_in_export_order():
    assert list(STAGES) == ["depth", "pose", "action", "detector", "frame"]
    assert ALL_STAGES == ("depth", "pose", "action", "detector")  # the fused graph is opt-in (--frame)
    assert stage("pose") is STAGES["pose"]
    with pytest.raises(KeyError, match="unknown stage 'hands'; the stages are depth, pose"):
        stage("hands")


def test_the_core_tables_hold_exactly_the_registry_stages():
    """A stage added to the registry but forgotten in a core table (or the reverse) fails here."""
    for table in (C.STAGES, P.FIELDS, D.BOUNDS, D.METRICS):
        assert set(table) == set(STAGES)
    for name, entry in STAGES.items():
        assert entry.contract is C.STAGES[name] and entry.contract.stage == name
        assert entry.parity_fields == P.FIELDS[name] and entry.drift_bounds == D.BOUNDS[name]
        assert entry.drift_metrics is D.METRICS[name]


@pytest.mark.parametrize("name", list(STAGES))
def test_every_entry_has_every_part(name):
    entry = STAGES[name]
    assert entry.summary and entry.file_name == f"{name}.onnx"
    facts = entry.facts()
    assert json.loads(json.dumps(facts)) == facts and facts == F.stage_facts(name)  # what the exporter writes
    assert inspect.isclass(entry.model) and callable(entry.model)
    # the input builder gives exactly the contract's inputs, shapes and dtypes
    feeds = built_inputs(entry)
    assert list(feeds) == list(entry.contract.input_names)
    assert all(fits(spec, feeds[spec.name], 1) for spec in entry.contract.inputs)
    # so does the bench feed, at a batch of 3
    bench = entry.bench_feed(facts, entry.contract.input_names, 3, 0)
    assert list(bench) == list(entry.contract.input_names)
    assert all(fits(spec, bench[spec.name], 3) for spec in entry.contract.inputs)
    # parity fields read contract outputs; drift metrics give every bounded metric
    outputs = {o.name for o in entry.contract.outputs} | {o.name for o in C.DETECTOR_NMS.outputs}
    assert entry.parity_fields and all(f.output in outputs for f in entry.parity_fields)
    rng = np.random.default_rng(2)
    fake = {o.name: rng.random([SYMBOLS.get(d, d) if isinstance(d, str) else d for d in o.shape]).astype(np.float32)
            for o in entry.contract.outputs}
    metrics = entry.drift_metrics([fake], [fake])
    assert entry.drift_bounds and {b.metric for b in entry.drift_bounds} <= set(metrics)
    assert all(b.holds(metrics[b.metric]) for b in entry.drift_bounds)  # a graph does not drift from itself
    assert entry.canary_samples >= 1


@pytest.mark.parametrize("name", list(STAGES))
def test_every_torch_side_path_resolves(name):
    """Import paths are strings (the runtime never imports torch); each must name a callable that exists."""
    entry = STAGES[name]
    import torch

    for part in ("build", "read_checkpoint", "wrapper", "graph", "export"):
        assert callable(resolve(getattr(entry.torch, part))), part
    wrapper = resolve(entry.torch.wrapper)
    assert issubclass(wrapper, torch.nn.Module)
    assert isinstance(resolve(entry.torch.graph)(entry.facts()), wrapper)  # the graph bench times is that wrapper
    feeds = resolve(entry.calibration)
    assert list(inspect.signature(feeds).parameters) == ["plan", "facts", "input_names"]


def test_the_torch_graph_of_each_stage_takes_the_registry_inputs():
    """The bench's torch reference (registry `torch.graph`) runs on the bench feed of the same stage."""
    import torch

    for name in ("pose", "action", "detector"):
        entry = STAGES[name]
        graph = resolve(entry.torch.graph)(entry.facts())
        feeds = entry.bench_feed(entry.facts(), entry.contract.input_names, 1, 0)
        with torch.inference_mode():
            out = graph(*(torch.from_numpy(v) for v in feeds.values()))
        out = out if isinstance(out, (tuple, list)) else (out,)
        assert [tuple(o.shape) for o in out][:1] and np.isfinite(out[0].numpy()).all()


def test_depth_backends_are_a_table_of_their_own():
    assert list(DEPTH_BACKENDS) == list(F.DEPTH_BACKENDS) == [F.DPT_HYBRID, F.DEPTH_ANYTHING_V2_SMALL]
    for name, backend in DEPTH_BACKENDS.items():
        assert isinstance(backend, DepthBackend) and backend.summary
        facts = backend.facts()
        assert facts["backend"] == name and facts == F.depth_facts(name)
        h, w = facts["input_size"]
        feeds = STAGES["depth"].inputs(frame(), facts)
        assert feeds["image"].shape == (1, 3, h, w)
        for part in ("build", "read_checkpoint", "wrapper", "graph", "export"):
            assert callable(resolve(getattr(backend.torch, part))), (name, part)
        assert list(inspect.signature(resolve(backend.networks)).parameters) == ["args", "size"]
    assert DEPTH_BACKENDS[F.DEPTH_ANYTHING_V2_SMALL].facts(252)["input_size"] == [252, 252]


def test_sharp_export_takes_its_stages_and_backends_from_the_registry():
    from export.cli import parser, selected_stages

    p = parser()
    assert selected_stages(p.parse_args(["--all"])) == list(ALL_STAGES)
    assert selected_stages(p.parse_args(["--all", "--frame"])) == [*ALL_STAGES, "frame"]
    dests = {a.dest for a in p._actions}
    assert set(WEIGHTS_FLAGS) <= dests and set(WEIGHTS_FLAGS.values()) == {"depth", "pose", "action", "detector"}
    assert weights_needed("frame") == ("depth", "pose") and weights_needed("pose") == ("pose",)
    backend = next(a for a in p._actions if a.dest == "depth_backend")
    assert list(backend.choices) == list(DEPTH_BACKENDS)
    with pytest.raises(SystemExit, match="unknown stage.*choose from depth, pose, action, detector, frame"):
        selected_stages(argparse.Namespace(all=False, stages="pose,hands", frame=False))


def test_the_readme_developer_guide_is_true():
    """The registry entry the README shows is the real one, and every file its lists name exists."""
    import re

    from tests.model_fixtures import ROOT

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    guide = readme[readme.index("## Developer guide"):readme.index("## Layout")]
    (snippet,) = re.findall(r"```python\n(.*?)```", guide, flags=re.S)
    squash = " ".join
    assert squash(snippet.split()) in squash((ROOT / "runtime" / "stages.py").read_text(encoding="utf-8").split())
    named = set(re.findall(r"`((?:runtime|export|sharp_ref|calib)/[\w/]+\.py)`", guide))
    assert len(named) >= 10 and not [f for f in sorted(named) if not (ROOT / f).is_file()]
