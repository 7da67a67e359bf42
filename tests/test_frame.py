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
from export.pose import TOLERANCES
from export.writer import export_stage, within
from runtime import contract as C
from runtime.facts import DEFAULT_THRESHOLD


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
    assert result.max_abs_diff["depth"] < 1e-3
    assert result.max_abs_diff["heatmaps"] < 1e-5 and result.max_abs_diff["uv"] < 2e-3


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
    with torch.no_grad():
        want = stage.reference.pose(image, depth[:, None], K, size, t)
        want_depth = stage.reference.depth(depth_image)
    assert within(got["depth"], want_depth.numpy(), 1e-3)[1]
    for spec, w in zip(C.POSE.outputs, want):
        d, ok = within(got[spec.name], w.numpy(), TOLERANCES[spec.name])
        assert ok, f"{spec.name}: max |diff| {d}"
