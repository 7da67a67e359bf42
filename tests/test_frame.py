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
