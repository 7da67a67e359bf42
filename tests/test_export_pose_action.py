"""pose.onnx and action.onnx from authors'-format checkpoints: contract, metadata, manifest, parity.

The oracle here is not the traced wrapper alone: heatmaps and z are checked against the bare
EffHandEgoNet3D on an independently masked input, and uv / xyz against float64 numpy soft-argmax and
K^-1 applied to the graph's own heatmaps and z.
"""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from export.samples import action_inputs, pose_inputs
from runtime.core import contract as C
from runtime.core.facts import IMAGENET_MEAN, IMAGENET_STD, stage_facts
from sharp_ref.action_transformer import build_action_transformer
from sharp_ref.effhandegonet3d import build_effhandegonet3d


def session(path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def pose_sess(exported):
    return session(exported / "pose.onnx")


@pytest.fixture(scope="module")
def pose_net(authors_checkpoints):
    return build_effhandegonet3d(authors_checkpoints["pose"])[0]


def feeds(inputs) -> dict[str, np.ndarray]:
    return {t.name: x.numpy() for t, x in zip(C.POSE.inputs, inputs)}


@pytest.mark.parametrize("stage", ["pose", "action"])
def test_graph_io_follows_the_contract(exported, stage):
    model = onnx.load(str(exported / f"{stage}.onnx"))
    onnx.checker.check_model(model)
    c = C.STAGES[stage]
    assert [i.name for i in model.graph.input] == [t.name for t in c.inputs]
    assert [o.name for o in model.graph.output] == [t.name for t in c.outputs]
    for vi, spec in zip(list(model.graph.input) + list(model.graph.output), c.inputs + c.outputs):
        dims = [d.dim_param or d.dim_value for d in vi.type.tensor_type.shape.dim]
        assert len(dims) == len(spec.shape)
        for got, want in zip(dims, spec.shape):
            assert isinstance(got, str) if isinstance(want, str) else got == want, (spec.name, dims)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17


@pytest.mark.parametrize("stage", ["pose", "action"])
def test_metadata_names_weights_contract_and_facts(exported, authors_checkpoints, stage):
    meta = {p.key: p.value for p in onnx.load(str(exported / f"{stage}.onnx"), load_external_data=False).metadata_props}
    assert set(C.REQUIRED_META) <= set(meta)
    assert meta[C.META_STAGE] == stage and meta[C.META_CONTRACT] == C.CONTRACT_VERSION
    assert meta[C.META_WEIGHTS] == hashlib.sha256(authors_checkpoints[stage].read_bytes()).hexdigest()
    assert meta[C.META_UNTRAINED] == "false"
    assert json.loads(meta[C.META_FACTS]) == stage_facts(stage)
    assert json.loads(meta[C.META_IO]) == C.STAGES[stage].as_dict()
    assert json.loads(meta[C.META_VERSIONS])["torch"] == torch.__version__


def test_manifest_lists_files_with_their_sha256(exported):
    doc = json.loads((exported / C.MANIFEST_NAME).read_text())
    assert doc["contract_version"] == C.CONTRACT_VERSION and doc["untrained"] is False
    files = {e["file"]: e for e in doc["files"]}
    assert set(files) == {"pose.onnx", "action.onnx"}
    for name, e in files.items():
        assert e["sha256"] == hashlib.sha256((exported / name).read_bytes()).hexdigest()
        assert e["io"] == C.STAGES[e["stage"]].as_dict()
        assert all(v < 1e-2 for v in e["parity_max_abs_diff"].values())
    # FLOPs counted from the graph (2 per MAC) agree with sharp_models.md: 36.8 G per frame, ~9 M per clip
    assert files["pose.onnx"]["flops_per_item"] / 1e9 == pytest.approx(36.8, abs=0.05)
    assert files["action.onnx"]["flops_per_item"] / 1e6 == pytest.approx(8.87, abs=0.05)


def test_pose_heatmaps_and_z_equal_the_bare_network(pose_sess, pose_net):
    image, depth, K, size, t = pose_inputs(batch=2, depth_hw=(180, 320), seed=5)
    got = dict(zip([o.name for o in pose_sess.get_outputs()], pose_sess.run(None, feeds((image, depth, K, size, t)))))
    # independent masking: OpenCV bilinear resize of the depth map, per-image max, keep d/max >= t
    x = image.numpy().copy()
    for b in range(2):
        d = cv2.resize(depth[b, 0].numpy(), (512, 512), interpolation=cv2.INTER_LINEAR)
        x[b] *= (d / d.max() >= t.item())[None]
    x = (x - np.array(IMAGENET_MEAN, np.float32)[:, None, None]) / np.array(IMAGENET_STD, np.float32)[:, None, None]
    with torch.no_grad():
        hm, left, right, z = pose_net(torch.from_numpy(x))
    assert np.abs(got["heatmaps"] - hm.numpy()).max() < 1e-4  # mask boundary ties may flip a pixel or two
    z = z.numpy()
    assert np.abs(got["z"] - z).max() < 1e-2 * max(1.0, float(np.abs(z).max()) / 1000)
    assert np.abs(got["handedness"] - torch.stack([left, right], 1).numpy()).max() < 1e-3


def test_uv_and_xyz_follow_from_heatmaps_z_and_K(pose_sess):
    image, depth, K, size, t = pose_inputs(batch=3, seed=2)
    K[1] = torch.tensor([[900.0, 4.0, 330.0], [0.0, 880.0, 250.0], [0.0, 0.0, 1.0]])  # skew, other size
    size[1] = torch.tensor([640.0, 480.0])
    out = dict(zip([o.name for o in pose_sess.get_outputs()], pose_sess.run(None, feeds((image, depth, K, size, t)))))
    h = out["heatmaps"].astype(np.float64)
    p = h / h.sum(axis=(-2, -1), keepdims=True)
    xy = np.stack([(p.sum(-2) * np.arange(128)).sum(-1) / 128, (p.sum(-1) * np.arange(128)).sum(-1) / 128], -1)
    uv = xy * size.numpy()[:, None, :]
    assert np.abs(out["uv"] - uv).max() < 2e-3
    rays = np.einsum("bij,bkj->bki", np.linalg.inv(K.double().numpy()),
                     np.concatenate([out["uv"].astype(np.float64), np.ones((3, 42, 1))], -1))
    xyz = rays * out["z"].astype(np.float64)[..., None]
    assert np.abs(out["xyz"] - xyz).max() < 1e-3 * max(1.0, np.abs(xyz).max() / 100)


def test_batch_rows_equal_single_frames(pose_sess):
    inputs = pose_inputs(batch=3, seed=3)
    batch = pose_sess.run(None, feeds(inputs))
    for b in range(3):
        single = pose_sess.run(None, feeds(tuple(x[b : b + 1] if x.ndim > 1 else x for x in inputs)))
        for got, whole in zip(single, batch):
            assert np.abs(got[0] - whole[b]).max() <= 1e-4 * max(1.0, np.abs(whole[b]).max())


def test_threshold_zero_and_empty_depth_mask_nothing(pose_sess):
    image, depth, K, size, _ = pose_inputs(batch=1, seed=4)
    ref = pose_sess.run(["heatmaps"], feeds((image, depth, K, size, torch.tensor([0.0]))))[0]
    flat = pose_sess.run(["heatmaps"], feeds((image, torch.zeros_like(depth), K, size, torch.tensor([0.5]))))[0]
    masked = pose_sess.run(["heatmaps"], feeds((image, depth, K, size, torch.tensor([0.9]))))[0]
    assert np.abs(ref - flat).max() < 1e-5
    assert np.abs(ref - masked).max() > 1e-3  # the threshold input really is used


def test_action_parity_and_batch(exported, authors_checkpoints):
    net, _ = build_action_transformer(authors_checkpoints["action"])
    sess = session(exported / "action.onnx")
    (frames,) = action_inputs(batch=4, seed=7)
    got = sess.run(None, {"frames": frames.numpy()})[0]
    with torch.no_grad():
        want = net(frames).numpy()
    assert got.shape == (4, 36) and np.abs(got - want).max() < 1e-4
    single = sess.run(None, {"frames": frames[2:3].numpy()})[0]
    assert np.abs(single[0] - got[2]).max() < 1e-5
    assert np.argmax(got, 1).tolist() == np.argmax(want, 1).tolist()


def test_untrained_export_says_so_loudly(tmp_path, capsys):
    from export.cli import main

    assert main(["--stages", "action", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr()
    assert "UNTRAINED" in err.out + err.err
    model = onnx.load(str(tmp_path / "action.onnx"))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta[C.META_UNTRAINED] == "true" and meta[C.META_WEIGHTS] == C.UNTRAINED
    assert model.doc_string.startswith("UNTRAINED")
    assert json.loads((tmp_path / C.MANIFEST_NAME).read_text())["untrained"] is True


def test_unused_input_is_restored_by_the_exporter():
    from onnx import TensorProto, helper

    from export.writer import restore_inputs

    g = helper.make_graph([helper.make_node("Identity", ["image"], ["logits"])], "g",
                          [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1])])
    m = helper.make_model(g)
    c = C.StageContract("x", inputs=(C.TensorSpec("image", (1,)), C.TensorSpec("threshold", (1,))),
                        outputs=(C.TensorSpec("logits", (1,)),))
    restore_inputs(m, c)
    assert [i.name for i in m.graph.input] == ["image", "threshold"]
    onnx.checker.check_model(m)


@pytest.mark.parametrize("argv, message", [
    (["--stages", "pose,nope"], "unknown stage(s) nope"),
    (["--stages", "action", "--action-weights", "missing.pth"], "no such checkpoint file"),
    ([], "name --stages"),
])
def test_cli_errors_are_one_clear_message(tmp_path, argv, message):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "export.cli", *argv, "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode != 0 and message in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o" / "action.onnx").exists()


def test_corrupt_checkpoint_writes_nothing(tmp_path, authors_checkpoints):
    import subprocess
    import sys

    bad = tmp_path / "checkpoint_best.pth"
    bad.write_bytes(authors_checkpoints["action"].read_bytes()[:1000])
    r = subprocess.run([sys.executable, "-m", "export.cli", "--stages", "action", "--action-weights", str(bad),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 1 and "cannot be read" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
