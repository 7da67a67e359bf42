"""frame.onnx (depth + mask + pose fused) at full size against the reference and the two-graph path.

The exporter itself proves parity with the torch FrameStage at threshold 0. Here the mask inside the
fused graph is checked at the default threshold by feeding the fused graph's own depth output to the
torch pose stage: same depth, so the same mask, so the same pose outputs within fp32 noise.
"""

from __future__ import annotations

import argparse
import json

import onnx
import onnxruntime as ort
import pytest
import torch

from export.frame import build, frame_inputs
from export.stage import float64_twin
from export.writer import export_stage
from runtime.core import contract as C
from runtime.core.facts import DEFAULT_THRESHOLD
from tests.noise import judge_against_float64

pytestmark = pytest.mark.slow  # full-size depth + pose graphs


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    (stage,) = build(argparse.Namespace(depth_weights=None, pose_weights=None, backbone_weights=None))
    result = export_stage(stage, tmp_path_factory.mktemp("frame"))
    return stage, result


def test_fused_graph_io_and_metadata(fused):
    _, result = fused
    model = onnx.load(str(result.path), load_external_data=False)
    assert [i.name for i in model.graph.input] == [t.name for t in C.FRAME.inputs]
    assert [o.name for o in model.graph.output] == [t.name for t in C.FRAME.outputs]
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta[C.META_STAGE] == "frame" and meta[C.META_UNTRAINED] == "true"
    facts = json.loads(meta[C.META_FACTS])
    assert facts["depth"]["input_size"] == [384, 384] and facts["pose"]["input_size"] == [512, 512]
    assert not [n for n in model.graph.node if n.op_type == "BatchNormalization" and len(n.output) > 1]


def test_exporter_parity_at_full_size(fused):
    _, result = fused
    fields = result.parity_fields
    assert set(fields) == {"heatmaps", "handedness", "z", "uv", "xyz", "depth"}
    for name, f in fields.items():
        print(f"[parity] frame.{name}: {f}")
        assert 0 < f["torch_fp32_noise"] and f["error"] <= f["bound"]
    assert result.max_abs_diff["uv"] < 2e-3  # the user-visible figure, well inside a pixel


def test_in_graph_mask_at_default_threshold_equals_pose_stage_on_same_depth(fused):
    stage, result = fused
    depth_image, image, K, size, _ = frame_inputs(batch=2, seed=3)
    t = torch.tensor([DEFAULT_THRESHOLD])
    sess = ort.InferenceSession(str(result.path), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    got = dict(zip(names, sess.run(None, {"image_depth": depth_image.numpy(), "image": image.numpy(),
                                          "K": K.numpy(), "image_size": size.numpy(), "threshold": t.numpy()})))
    depth = torch.from_numpy(got["depth"])
    kept = (depth / depth.amax(dim=(1, 2), keepdim=True) >= t).float().mean().item()
    assert 0.01 < kept < 0.99, "the sample must mask part of the frame for this test to mean anything"
    inputs = (image, depth[:, None], K, size, t)
    names = [spec.name for spec in C.POSE.outputs]
    with torch.no_grad():
        want = dict(zip(names, (w.numpy() for w in stage.reference.pose(*inputs))))
        want_depth = stage.reference.depth(depth_image).numpy()
    want64 = dict(zip(names, (w.numpy() for w in float64_twin(stage.reference.pose)(*inputs))))
    (depth64,) = float64_twin(stage.reference.depth)(depth_image)
    assert not judge_against_float64("depth", {"depth": got["depth"]}, {"depth": want_depth},
                                     {"depth": depth64.numpy()})
    assert not judge_against_float64("pose", got, want, want64)


def test_fused_graph_holds_depth_anything_and_the_runtime_feeds_it_from_its_facts(tmp_path):
    """--frame with --depth-backend depth-anything-v2-small: the fused graph's depth image and map are at the
    backend's size, its facts say so, and sharp-run's FusedFrameModel feeds it (Pillow-bicubic squash from
    the facts) to the same hands as the torch reference on the same inputs, within fp32 noise."""
    import numpy as np

    from export.writer import write_manifest
    from runtime.core import stage_inputs
    from runtime.core.facts import DEPTH_ANYTHING_V2_SMALL
    from runtime.models import FusedFrameModel
    from runtime.session import open_stage, read_manifest

    size = 56
    args = argparse.Namespace(depth_weights=None, pose_weights=None, backbone_weights=None,
                              depth_backend=DEPTH_ANYTHING_V2_SMALL, depth_size=size)
    (stage,) = build(args)
    result = export_stage(stage, tmp_path)
    assert all(f["error"] <= f["bound"] for f in result.parity_fields.values())
    write_manifest(tmp_path, [result])
    model = onnx.load(str(result.path), load_external_data=False)
    dims = {v.name: [d.dim_value or d.dim_param for d in v.type.tensor_type.shape.dim]
            for v in [*model.graph.input, *model.graph.output]}
    assert dims["image_depth"][1:] == [3, size, size] and dims["depth"][1:] == [size, size]
    assert [i.name for i in model.graph.input] == [t.name for t in C.frame_contract(size).inputs]

    session = open_stage(tmp_path, "frame", read_manifest(tmp_path), "cpu", 2)
    assert session.facts["depth"]["backend"] == DEPTH_ANYTHING_V2_SMALL
    fused = FusedFrameModel(session, threshold=0.0)  # t = 0: nothing masked, so no boundary pixel can flip
    assert fused.depth_size == (size, size) and fused.depth_resample == "pil_bicubic"
    frame = np.random.default_rng(5).integers(0, 256, (180, 320, 3), dtype=np.uint8)
    K = np.array([[300.0, 0, 160], [0, 300, 90], [0, 0, 1]])
    hands = fused(frame, K)
    feeds = stage_inputs.frame_inputs(frame, K, 0.0, session.facts)
    assert feeds["image_depth"].shape == (1, 3, size, size)
    inputs = tuple(torch.from_numpy(feeds[n]) for n in C.frame_contract(size).input_names)
    names = [o.name for o in C.frame_contract(size).outputs]
    with torch.no_grad():
        want = dict(zip(names, (w.numpy() for w in stage.reference(*inputs))))
    want64 = dict(zip(names, (w.numpy() for w in float64_twin(stage.reference)(*inputs))))
    got = {"uv": hands.uv[None], "z": hands.z_mm[None], "xyz": hands.xyz_mm[None]}
    fields = {k: v for k, v in want.items() if k in got}
    assert not judge_against_float64("pose", got, fields, {k: want64[k] for k in got})
