"""The reference networks match the authors' layouts key for key and behave as sharp_models.md says."""

import copy
import math

import pytest
import torch
from torch import nn

from sharp_ref.action_transformer import (Hand3DActionTransformer, PackedMultiheadAttention,
                                          build_action_transformer, positional_embedding)
from sharp_ref.effhandegonet3d import EffHandEgoNet3D, build_effhandegonet3d
from sharp_ref.efficientnet_v2 import EfficientNetV2S
from tests.fakes import manifest


@pytest.mark.parametrize("model_cls, name, params", [
    (EffHandEgoNet3D, "effhandegonet3d", 28_682_920),
    (Hand3DActionTransformer, "action_transformer", 230_249),
    (EfficientNetV2S, "efficientnet_v2_s", 21_458_488),
])
def test_state_dict_matches_manifest_key_for_key(model_cls, name, params):
    sd = model_cls().state_dict()
    ref = manifest(name)
    assert list(sd) == list(ref)
    for k, info in ref.items():
        assert list(sd[k].shape) == info["shape"], k
        assert str(sd[k].dtype) == f"torch.{info['dtype']}", k
    assert sum(p.numel() for p in model_cls().parameters()) == params


@pytest.fixture(scope="module")
def pose_net():
    return build_effhandegonet3d()[0]


def test_pose_net_shapes_and_ranges(pose_net):
    x = torch.randn(2, 3, 512, 512, generator=torch.Generator().manual_seed(0)) * 0.5
    with torch.no_grad():
        hm, left, right, z = pose_net(x)
        f = pose_net.backbone(x)
    assert f.shape == (2, 1280, 16, 16)
    assert hm.shape == (2, 42, 128, 128) and 0 < hm.min() and hm.max() < 1
    assert left.shape == right.shape == (2, 2) and z.shape == (2, 42)


def test_unused_authors_keys_do_not_change_outputs(pose_net):
    pose_net = copy.deepcopy(pose_net)
    x = torch.randn(1, 3, 512, 512, generator=torch.Generator().manual_seed(1)) * 0.5
    with torch.no_grad():
        before = pose_net(x)
        for up in (pose_net.left_pose, pose_net.right_pose):
            for p in (*up.deconv3.parameters(), *up.deconv4.parameters(), *up.deconv5.norm.parameters()):
                p.add_(1.0)
        after = pose_net(x)
    for a, b in zip(before, after):
        assert torch.equal(a, b)


def test_deconv5_has_no_norm_and_pool_is_max(pose_net):
    f = torch.randn(1, 1280, 16, 16)
    up = pose_net.left_pose
    with torch.no_grad():
        x = up.deconv2(up.deconv1(f))
        want = torch.sigmoid(up.final(up.deconv5.deconv(x)))
        assert torch.allclose(up(f), want)
    assert isinstance(pose_net.pool, nn.MaxPool2d)


def test_trunk_bn_eps_is_1e3_and_upsampler_bn_eps_1e5(pose_net):
    trunk = [m.eps for m in pose_net.backbone.modules() if isinstance(m, nn.BatchNorm2d)]
    heads = [m.eps for m in pose_net.left_pose.modules() if isinstance(m, nn.BatchNorm2d)]
    assert set(trunk) == {1e-3} and set(heads) == {1e-5}


def test_untrained_init_is_deterministic_and_has_real_scale(pose_net):
    again = build_effhandegonet3d()[0]
    for (k, a), b in zip(pose_net.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k
    from export.samples import pose_inputs
    from sharp_ref.stages import PoseStage

    with torch.no_grad():
        _, _, z, _, _ = PoseStage(pose_net)(*pose_inputs(2))
    assert 50 < z.mean().item() < 1000 and z.std().item() > 5  # mm, with spread: parity checks mean something


def test_positional_embedding_quirk():
    pe = positional_embedding()
    assert pe.shape == (21, 135)
    assert torch.allclose(pe[0, 1::2], torch.full((67,), math.sin(1.0)))
    assert torch.all(pe[0, 0::2] == 0)
    i, j = 7, 11
    assert pe[i, j].item() == pytest.approx(math.sin(math.cos(i / 10000 ** ((j - 1) / 135))), abs=1e-7)
    assert pe[i, j - 1].item() == pytest.approx(math.sin(i / 10000 ** ((j - 1) / 135)), abs=1e-7)


def test_packed_attention_equals_torch_multihead_attention():
    ours = PackedMultiheadAttention(135, 3, 0.0).eval()
    ref = nn.MultiheadAttention(135, 3, batch_first=True).eval()
    ref.load_state_dict(ours.state_dict())
    x = torch.randn(2, 21, 135)
    with torch.no_grad():
        assert torch.allclose(ours(x), ref(x, x, x, need_weights=False)[0], atol=1e-5)


@pytest.fixture(scope="module")
def action_net():
    net, _ = build_action_transformer()
    with torch.no_grad():  # non-trivial norms so every part of the model matters
        for p in net.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
    return net.eval()


def test_layer_norm_over_whole_sequence(action_net):
    assert action_net.encoder_layers[0].layer_norm_1.normalized_shape == (21, 135)
    layer = action_net.encoder_layers[0]
    x = torch.randn(1, 21, 135)
    h = x + layer.MultHeaAtten(x)
    mu, var = h.mean(), h.var(unbiased=False)
    want = (h - mu) / torch.sqrt(var + 1e-5) * layer.layer_norm_1.weight + layer.layer_norm_1.bias
    assert torch.allclose(layer.layer_norm_1(h), want, atol=1e-5)


def test_object_label_taken_from_first_frame_only(action_net):
    x = torch.rand(1, 20, 135)
    x[:, :, 134] = 3.0
    with torch.no_grad():
        base = action_net(x)
        later = x.clone(); later[:, 5, 134] = 7.0
        first = x.clone(); first[:, 0, 134] = 7.0
        # the label of frame 5 also enters through linear_mapper, but the explicit label path is frame 0's
        direct = action_net.mlp(torch.cat([torch.zeros(1, 135), x[:, 0, 134:135]], 1))
    assert direct.shape == (1, 36)
    assert (action_net(first) - base).abs().max() > (action_net(later) - base).abs().max()


def test_input_norm_is_unused(action_net):
    x = torch.rand(2, 20, 135)
    with torch.no_grad():
        before = action_net(x)
        action_net.input_norm.weight.add_(5.0)
        after = action_net(x)
        action_net.input_norm.weight.sub_(5.0)
    assert torch.equal(before, after)


def test_action_eval_is_deterministic_and_batch_independent(action_net):
    x = torch.rand(3, 20, 135)
    with torch.no_grad():
        batch = action_net(x)
        rows = torch.cat([action_net(x[i : i + 1]) for i in range(3)])
    assert batch.shape == (3, 36) and torch.allclose(batch, rows, atol=1e-5)
