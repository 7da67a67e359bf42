"""Depth stage: DPT-Hybrid layout, loading (HF folder/file, original MiDaS), errors, and depth.onnx parity.

The full-size export runs once per module (about a minute on 2 cores) from a Hugging Face-format folder
holding made-up values for every manifest entry; the other tests reuse it or stay on small/meta tensors.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from export.cli import main as export_main
from export.depth import build as build_depth
from export.writer import export_stage, run_onnx, write_manifest
from runtime.core import contract as C
from runtime.core.resize import preprocess_depth
from sharp_ref.checkpoints import CheckpointError
from sharp_ref.dpt_hybrid import DepthStage, DPTHybrid, build_dpt_hybrid, fold_weight_standardisation, init_dpt_hybrid
from sharp_ref.dpt_loading import midas_to_hf, read_dpt_hybrid_checkpoint, validate_dpt_hybrid_config
from sharp_ref.dpt_vit_hybrid import SelfAttention, StdConv2dSame, VitLayer, same_padding, standardise_weight
from tests.conftest import SHARED, manifest
from tests.fakes import state_dicts_equal, write_hf_folder

safetensors_torch = pytest.importorskip("safetensors.torch")

MANIFEST = manifest("dpt_hybrid")
HF_CONFIG = json.loads((SHARED / "reference" / "dpt_hybrid_config.json").read_text())
PARAMETERS = 122_377_985  # from the reference notes
PARITY_ATOL = 1e-3  # fp32 noise on the depth map (ORT vs torch measured ~3e-4)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def made_up_state_dict(seed: int = 3) -> dict[str, torch.Tensor]:
    """A value for every manifest entry, scaled so the net's output is a spread-out map, not all zero."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for key, info in MANIFEST.items():
        shape = info["shape"]
        noise = torch.randn(shape, generator=g)
        if key.endswith("bias"):
            value = 0.01 * noise
        elif len(shape) == 1:  # norm scales
            value = 1.0 + 0.05 * noise
        elif len(shape) == 4 and not key.startswith("dpt."):  # neck / head convs: unit-gain
            value = noise / math.sqrt(math.prod(shape[1:]))
        else:
            value = 0.02 * noise
        sd[key] = value.contiguous()
    sd["head.head.4.bias"] = torch.ones(1)
    return sd


# --- independent HF -> original MiDaS renaming, written from the reference notes' table --------------
def hf_to_midas_key(key: str) -> str:
    bit = "dpt.embeddings.backbone.bit."
    if key.startswith(bit + "embedder."):
        rest = key[len(bit + "embedder."):].replace("convolution.", "conv.")
        return "pretrained.model.patch_embed.backbone.stem." + rest
    if key.startswith(bit + "encoder.stages."):
        s, _, b, rest = key[len(bit + "encoder.stages."):].split(".", 3)
        return f"pretrained.model.patch_embed.backbone.stages.{s}.blocks.{b}.{rest}"
    fixed = {
        "dpt.embeddings.cls_token": "pretrained.model.cls_token",
        "dpt.embeddings.position_embeddings": "pretrained.model.pos_embed",
    }
    if key in fixed:
        return fixed[key]
    if key.startswith("dpt.embeddings.projection."):
        return "pretrained.model.patch_embed.proj." + key.split(".")[-1]
    if key.startswith("dpt.layernorm."):
        return "pretrained.model.norm." + key.split(".")[-1]
    if key.startswith("dpt.encoder.layer."):
        i, rest = key[len("dpt.encoder.layer."):].split(".", 1)
        names = {
            "attention.output.dense": "attn.proj", "intermediate.dense": "mlp.fc1", "output.dense": "mlp.fc2",
            "layernorm_before": "norm1", "layernorm_after": "norm2",
        }
        module, param = rest.rsplit(".", 1)
        return f"pretrained.model.blocks.{i}.{names[module]}.{param}"
    parts = key.split(".")
    if key.startswith("neck.reassemble_stage.readout_projects."):
        return f"pretrained.act_postprocess{int(parts[3]) + 1}.0.project.0.{parts[-1]}"
    if key.startswith("neck.reassemble_stage.layers."):
        index = {"projection": 3, "resize": 4}[parts[4]]
        return f"pretrained.act_postprocess{int(parts[3]) + 1}.{index}.{parts[-1]}"
    if key.startswith("neck.convs."):
        return f"scratch.layer{int(parts[2]) + 1}_rn.{parts[-1]}"
    if key.startswith("neck.fusion_stage.layers."):
        block = f"scratch.refinenet{4 - int(parts[3])}"
        if parts[4] == "projection":
            return f"{block}.out_conv.{parts[-1]}"
        unit, conv = parts[4][-1], parts[5][-1]
        return f"{block}.resConfUnit{unit}.conv{conv}.{parts[-1]}"
    if key.startswith("head.head."):
        return f"scratch.output_conv.{parts[2]}.{parts[3]}"
    raise AssertionError(f"no MiDaS name for {key}")


def to_midas(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """HF state dict -> original MiDaS layout: q/k/v fused into qkv, plus timm's unused ImageNet head."""
    out: dict[str, torch.Tensor] = {}
    qkv: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in sd.items():
        if ".attention.attention." in key:
            i = key.split(".")[3]
            kind = key.split(".")[-1]
            qkv.setdefault(f"pretrained.model.blocks.{i}.attn.qkv.{kind}", {})[key.split(".")[-2]] = value
        else:
            out[hf_to_midas_key(key)] = value
    for key, parts in qkv.items():
        out[key] = torch.cat([parts["query"], parts["key"], parts["value"]], dim=0)
    device = next(iter(sd.values())).device
    out["pretrained.model.head.weight"] = torch.zeros(1000, 768, device=device)
    out["pretrained.model.head.bias"] = torch.zeros(1000, device=device)
    return out


# --- fixtures ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def made_up() -> dict[str, torch.Tensor]:
    return made_up_state_dict()


@pytest.fixture(scope="module")
def hf_folder(tmp_path_factory, made_up) -> Path:
    return write_hf_folder(tmp_path_factory.mktemp("dpt-hybrid-midas"), HF_CONFIG, made_up)


@pytest.fixture(scope="module")
def depth_export(tmp_path_factory, hf_folder):
    """depth.onnx from the HF folder, exported once per module: (result, stage, out_dir)."""
    out = tmp_path_factory.mktemp("models")
    (stage,) = build_depth(argparse.Namespace(depth_weights=hf_folder))
    result = export_stage(stage, out, log=lambda *_: None)
    return result, stage, out


# --- architecture -------------------------------------------------------------------------------------
def test_state_dict_is_the_hf_layout_key_for_key():
    with torch.device("meta"):
        model = DPTHybrid()
    sd = model.state_dict()
    assert list(sd) == list(MANIFEST)  # same keys in the same order
    assert {k: list(v.shape) for k, v in sd.items()} == {k: v["shape"] for k, v in MANIFEST.items()}
    assert all(v.dtype == torch.float32 for v in sd.values())
    assert sum(p.numel() for p in model.parameters()) == PARAMETERS
    assert not list(model.buffers())


def test_feature_shapes_at_384():
    with torch.device("meta"):
        model = DPTHybrid()
        x = torch.empty(2, 3, 384, 384)
        features = model.dpt(x)
        maps = model.neck.reassemble_stage(features)
        depth = model(x)
    assert [tuple(f.shape) for f in features] == [(2, 256, 96, 96), (2, 512, 48, 48), (2, 577, 768), (2, 577, 768)]
    assert [tuple(m.shape) for m in maps] == [(2, 256, 96, 96), (2, 512, 48, 48), (2, 768, 24, 24), (2, 768, 12, 12)]
    assert tuple(depth.shape) == (2, 384, 384)


def test_only_384_is_accepted():
    with torch.device("meta"):
        model = DPTHybrid()
        with pytest.raises(ValueError, match="384"):
            model(torch.empty(1, 3, 320, 320))


@pytest.mark.parametrize("size,kernel,stride,expected", [
    (384, 7, 2, (2, 3)),  # stem conv
    (192, 3, 2, (0, 1)),  # stem max-pool
    (96, 3, 2, (0, 1)),   # stride-2 3x3 in stages 2 and 3
    (96, 1, 2, (0, 0)),   # stride-2 1x1 shortcut
    (48, 3, 1, (1, 1)),   # stride-1 3x3
    (97, 3, 2, (1, 1)),
])
def test_same_padding_known_values(size, kernel, stride, expected):
    assert same_padding(size, kernel, stride) == expected


def test_weight_standardisation_matches_the_batch_norm_form_and_folds():
    torch.manual_seed(0)
    conv = StdConv2dSame(8, 16, 3, stride=2)
    w = conv.weight.detach()
    hf_form = F.batch_norm(w.reshape(1, 16, -1), None, None, training=True, momentum=0.0, eps=1e-8).reshape_as(w)
    std = standardise_weight(w)
    torch.testing.assert_close(std, hf_form, atol=1e-5, rtol=0)
    assert torch.allclose(std.mean(dim=(1, 2, 3)), torch.zeros(16), atol=1e-6)
    assert torch.allclose(std.var(dim=(1, 2, 3), unbiased=False), torch.ones(16), atol=1e-5)
    x = torch.randn(2, 8, 13, 13)
    live = conv(x)
    # SAME at 13 with k3 s2: total pad 2 -> (1, 1); compare with an explicit padded conv
    torch.testing.assert_close(live, F.conv2d(F.pad(x, (1, 1, 1, 1)), hf_form, stride=2), atol=1e-4, rtol=0)
    holder = nn.Sequential(conv)
    assert fold_weight_standardisation(holder) == 1
    assert not conv.standardise
    torch.testing.assert_close(conv(x), live, atol=1e-5, rtol=0)
    assert fold_weight_standardisation(holder) == 0  # already folded


def test_vit_layer_matches_torch_transformer_encoder_layer():
    """Independent check of the pre-LN block: nn.TransformerEncoderLayer with the same weights."""
    torch.manual_seed(0)
    ours = VitLayer().eval()
    ref = nn.TransformerEncoderLayer(768, 12, 3072, dropout=0.0, activation="gelu", layer_norm_eps=1e-12,
                                     batch_first=True, norm_first=True).eval()
    a = ours.attention
    with torch.no_grad():
        for lin in (a.attention.query, a.attention.key, a.attention.value):
            lin.bias.normal_(0, 0.1)
        for ln in (ours.layernorm_before, ours.layernorm_after):
            ln.weight.normal_(1, 0.1)
            ln.bias.normal_(0, 0.1)
        q, k, v = a.attention.query, a.attention.key, a.attention.value
        ref.self_attn.in_proj_weight.copy_(torch.cat([q.weight, k.weight, v.weight]))
        ref.self_attn.in_proj_bias.copy_(torch.cat([q.bias, k.bias, v.bias]))
        ref.self_attn.out_proj.weight.copy_(a.output.dense.weight)
        ref.self_attn.out_proj.bias.copy_(a.output.dense.bias)
        ref.linear1.load_state_dict(ours.intermediate.dense.state_dict())
        ref.linear2.load_state_dict(ours.output.dense.state_dict())
        ref.norm1.load_state_dict(ours.layernorm_before.state_dict())
        ref.norm2.load_state_dict(ours.layernorm_after.state_dict())
        x = torch.randn(2, 17, 768)
        torch.testing.assert_close(ours(x), ref(x), atol=1e-4, rtol=1e-4)


def test_self_attention_matches_sdpa():
    torch.manual_seed(1)
    attn = SelfAttention().eval()
    x = torch.randn(2, 9, 768)
    with torch.no_grad():
        split = lambda t: t.reshape(2, 9, 12, 64).transpose(1, 2)  # noqa: E731
        q, k, v = split(attn.query(x)), split(attn.key(x)), split(attn.value(x))
        expected = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(2, 9, 768)
        torch.testing.assert_close(attn(x), expected, atol=1e-5, rtol=1e-5)


def test_untrained_init_is_deterministic_and_gives_a_spread_map():
    a, tag = build_dpt_hybrid()
    assert tag == "untrained"
    b = DPTHybrid()
    init_dpt_hybrid(b)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka
    x = torch.rand(1, 3, 384, 384, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        depth = DepthStage(a)(x)
    assert depth.min() >= 0
    assert float(depth.std()) > 0.3 and float(depth.max()) > 2.0
    assert float((depth == 0).float().mean()) < 0.5


# --- preprocessing --------------------------------------------------------------------------------------
def test_preprocess_squashes_and_scales():
    frame = np.zeros((720, 1280, 3), np.uint8)
    frame[:, :640, 0] = 255  # left half red
    frame[:360, :, 2] = 51  # top half blue 0.2
    x = preprocess_depth(frame)
    assert x.shape == (3, 384, 384) and x.dtype == np.float32
    assert x[0, 100, 10] == 1.0 and x[0, 100, 370] == 0.0  # halves stay halves: squashed, not letterboxed
    assert x[2, 10, 200] == pytest.approx(0.2) and x[2, 370, 200] == 0.0
    assert x[1].max() == 0.0
    with pytest.raises(ValueError):
        preprocess_depth(frame.astype(np.float32))
    with pytest.raises(ValueError):
        preprocess_depth(frame[..., 0])


# --- key mapping ------------------------------------------------------------------------------------------
def test_midas_mapping_covers_every_key_with_the_right_shape():
    meta = {k: torch.empty(v["shape"], device="meta") for k, v in MANIFEST.items()}
    midas = to_midas(meta)
    assert len(midas) == len(MANIFEST) - 72 + 24 + 2  # 12 x q/k/v (w, b) fused to qkv (w, b), plus ImageNet head
    back = midas_to_hf(midas)
    assert set(back) == set(MANIFEST)
    assert {k: list(v.shape) for k, v in back.items()} == {k: v["shape"] for k, v in MANIFEST.items()}


def test_midas_mapping_spot_checks():
    qkv = torch.arange(2304 * 2, dtype=torch.float32).reshape(2304, 2)
    sd = {
        "pretrained.model.blocks.3.attn.qkv.weight": qkv,
        "pretrained.model.patch_embed.backbone.stem.conv.weight": torch.ones(1),
        "pretrained.model.patch_embed.backbone.stages.2.blocks.0.downsample.norm.bias": torch.ones(2),
        "pretrained.act_postprocess4.4.weight": torch.ones(3),
        "pretrained.act_postprocess3.0.project.0.bias": torch.ones(4),
        "scratch.refinenet4.resConfUnit1.conv2.bias": torch.ones(5),
        "scratch.refinenet1.out_conv.weight": torch.ones(6),
        "scratch.layer2_rn.weight": torch.ones(7),
        "scratch.output_conv.4.bias": torch.ones(8),
        "pretrained.model.head.weight": torch.ones(9),
    }
    hf = midas_to_hf(sd)
    assert torch.equal(hf["dpt.encoder.layer.3.attention.attention.key.weight"], qkv[768:1536])
    assert torch.equal(hf["dpt.encoder.layer.3.attention.attention.value.weight"], qkv[1536:])
    expected = {
        "dpt.embeddings.backbone.bit.embedder.convolution.weight": 1,
        "dpt.embeddings.backbone.bit.encoder.stages.2.layers.0.downsample.norm.bias": 2,
        "neck.reassemble_stage.layers.3.resize.weight": 3,
        "neck.reassemble_stage.readout_projects.2.0.bias": 4,
        "neck.fusion_stage.layers.0.residual_layer1.convolution2.bias": 5,
        "neck.fusion_stage.layers.3.projection.weight": 6,
        "neck.convs.1.weight": 7,
        "head.head.4.bias": 8,
    }
    for key, n in expected.items():
        assert hf[key].numel() == n, key
    assert not any("head.weight" in k and k.startswith("pretrained") for k in hf)
    assert len(hf) == 3 + len(expected)


# --- loading ----------------------------------------------------------------------------------------------
def test_hf_folder_with_safetensors_loads_exactly(hf_folder, made_up):
    model, tag = build_dpt_hybrid(hf_folder)
    assert tag == sha256(hf_folder / "model.safetensors")
    state_dicts_equal(model, made_up)


def test_hub_cache_root_resolves_to_its_snapshot(tmp_path):
    root = tmp_path / "models--Intel--dpt-hybrid-midas"
    snap = root / "snapshots" / "0123abcd"
    snap.mkdir(parents=True)
    (snap / "config.json").write_text(json.dumps({**HF_CONFIG, "is_hybrid": False}))
    with pytest.raises(CheckpointError, match=r"0123abcd.*is_hybrid"):  # the snapshot's config was read
        read_dpt_hybrid_checkpoint(root)
    other = root / "snapshots" / "4567ef01"
    other.mkdir()
    (other / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="2 snapshots"):
        read_dpt_hybrid_checkpoint(root)


def test_single_safetensors_file_loads_exactly(hf_folder, made_up):
    sd, tag, _ = read_dpt_hybrid_checkpoint(hf_folder / "model.safetensors")
    assert tag == sha256(hf_folder / "model.safetensors")
    assert set(sd) == set(made_up) and all(torch.equal(sd[k], v) for k, v in made_up.items())


def test_hf_folder_with_pytorch_model_bin_loads_exactly(tmp_path, made_up):
    (tmp_path / "config.json").write_text(json.dumps(HF_CONFIG))
    torch.save(made_up, tmp_path / "pytorch_model.bin")
    model, tag = build_dpt_hybrid(tmp_path)
    assert tag == sha256(tmp_path / "pytorch_model.bin")
    state_dicts_equal(model, made_up)


def test_original_midas_file_loads_like_the_hf_one(tmp_path, made_up):
    midas = to_midas(made_up)
    path = tmp_path / "dpt_hybrid-midas-501f0c75.pt"
    torch.save(midas, path)
    model, tag = build_dpt_hybrid(path)
    assert tag == sha256(path)
    state_dicts_equal(model, made_up)


def test_midas_training_checkpoint_is_unwrapped_and_renamed(tmp_path):
    """MiDaS also saves {model, optimizer}; a partial one must fail on DPT keys, not on the wrapper."""
    path = tmp_path / "dpt_hybrid_384.pt"
    torch.save({"model": {"pretrained.model.cls_token": torch.zeros(1, 1, 768)}, "optimizer": {}}, path)
    with pytest.raises(CheckpointError, match=r"413 missing key\(s\)") as err:
        build_dpt_hybrid(path)
    assert "unexpected" not in str(err.value)  # the one key was renamed to dpt.embeddings.cls_token


# --- errors ------------------------------------------------------------------------------------------------
def test_reference_config_is_accepted_and_minimal_config_too():
    validate_dpt_hybrid_config(HF_CONFIG, "config.json")
    hub_style = {"model_type": "dpt", "is_hybrid": True, "neck_hidden_sizes": [256, 512, 768, 768],
                 "reassemble_factors": [1, 1, 1, 0.5],
                 "backbone_config": {**HF_CONFIG["backbone_config"], "global_padding": "same"}}
    validate_dpt_hybrid_config(hub_style, "config.json")


@pytest.mark.parametrize("change,message", [
    ({"model_type": "glpn"}, "'glpn' model"),
    ({"is_hybrid": False}, "is_hybrid"),
    ({"neck_hidden_sizes": [96, 192, 384, 768]}, "neck_hidden_sizes"),
    ({"hidden_size": 1024}, "hidden_size"),
    ({"readout_type": "ignore"}, "readout_type"),
    ({"backbone_config": {**HF_CONFIG["backbone_config"], "layer_type": "preactivation"}}, "layer_type"),
    ({"backbone_config": {**HF_CONFIG["backbone_config"], "depths": [3, 4, 6, 3]}}, "depths"),
])
def test_other_configs_are_refused_clearly(tmp_path, change, message):
    (tmp_path / "config.json").write_text(json.dumps({**HF_CONFIG, **change}))
    with pytest.raises(CheckpointError, match=message):
        read_dpt_hybrid_checkpoint(tmp_path)  # refused before any weights are looked for


def test_folder_problems_are_clear(tmp_path):
    with pytest.raises(CheckpointError, match="without config.json"):
        read_dpt_hybrid_checkpoint(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(HF_CONFIG))
    with pytest.raises(CheckpointError, match="model.safetensors"):
        read_dpt_hybrid_checkpoint(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        read_dpt_hybrid_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="no such"):
        read_dpt_hybrid_checkpoint(tmp_path / "missing.pt")


def test_broken_files_are_refused(tmp_path):
    truncated = tmp_path / "model.safetensors"
    safetensors_torch.save_file({"dpt.embeddings.cls_token": torch.zeros(1, 1, 768)}, str(truncated))
    truncated.write_bytes(truncated.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="truncated"):
        read_dpt_hybrid_checkpoint(truncated)
    garbage = tmp_path / "dpt_hybrid_384.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="cannot be read"):
        read_dpt_hybrid_checkpoint(garbage)


def test_mismatched_checkpoints_name_the_problem(tmp_path):
    other = tmp_path / "pose.safetensors"
    safetensors_torch.save_file({"backbone.backbone.0.0.0.weight": torch.zeros(24, 3, 3, 3)}, str(other))
    with pytest.raises(CheckpointError, match="not a DPT-Hybrid checkpoint"):
        build_dpt_hybrid(other)
    mixed = tmp_path / "mixed.safetensors"
    safetensors_torch.save_file({"dpt.embeddings.cls_token": torch.zeros(1, 1, 768),
                                 "scratch.layer1_rn.weight": torch.zeros(1)}, str(mixed))
    with pytest.raises(CheckpointError, match="mixes"):
        build_dpt_hybrid(mixed)
    partial = tmp_path / "partial.safetensors"
    safetensors_torch.save_file({"dpt.embeddings.cls_token": torch.zeros(1, 1, 4),
                                 "head.head.4.bias": torch.zeros(1), "head.head.9.bias": torch.zeros(1)}, str(partial))
    with pytest.raises(CheckpointError) as err:
        build_dpt_hybrid(partial)
    text = str(err.value)
    assert "412 missing key(s)" in text
    assert "1 unexpected key(s): head.head.9.bias" in text
    assert "dpt.embeddings.cls_token: file (1, 1, 4) vs model (1, 1, 768)" in text


def test_cli_reports_a_bad_checkpoint_in_one_line(tmp_path, capsys):
    bad = tmp_path / "dpt-large"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({**HF_CONFIG, "is_hybrid": False}))
    out = tmp_path / "models"
    assert export_main(["--stages", "depth", "--depth-weights", str(bad), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sharp-export: error:") and "is_hybrid" in err[0]
    assert not (out / "depth.onnx").exists()


# --- depth.onnx ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_exported_depth_matches_the_reference(depth_export):
    result, stage, _ = depth_export
    f = result.parity_fields["depth"]  # relative to the map's range, against a float64 run
    assert 0 < f["torch_fp32_noise"] < 1e-4 and f["error"] <= f["bound"] <= 1e-3  # issue 11: 1e-3 of the range
    assert 0 < result.max_abs_diff["depth"] <= PARITY_ATOL
    reference = stage.reference.outputs
    assert tuple(reference.shape) == (2, 384, 384)
    # the parity sample has real spread, so the comparison means something
    assert reference.min() >= 0 and float(reference.std()) > 0.1 and float((reference == 0).float().mean()) < 0.5


@pytest.mark.slow
def test_exported_file_on_disk_matches_an_independent_forward(depth_export, hf_folder):
    """A fresh image, the unfolded model, and the normalisation done here rather than by DepthStage."""
    result, stage, _ = depth_export
    model = stage.reference.module.model
    x = torch.rand(1, 3, 384, 384, generator=torch.Generator().manual_seed(11))
    got = run_onnx(result.path, {"image": x.numpy()})["depth"]
    with torch.no_grad():
        expected = model((x - 0.5) / 0.5).numpy()
    assert got.shape == (1, 384, 384)
    assert float(np.abs(got - expected).max()) <= PARITY_ATOL
    assert float(expected.std()) > 0.1


@pytest.mark.slow
def test_exported_graph_is_plain_and_stamped(depth_export, hf_folder):
    result, _, out = depth_export
    model = onnx.load(str(result.path))
    ops = {n.op_type for n in model.graph.node}
    assert "BatchNormalization" not in ops  # weight standardisation folded
    assert "Conv" in ops and "InstanceNormalization" in ops
    dims = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    assert [(i.name, dims(i)) for i in model.graph.input] == [("image", ["batch", 3, 384, 384])]
    assert [(o.name, dims(o)) for o in model.graph.output] == [("depth", ["batch", 384, 384])]
    meta = {p.key: p.value for p in model.metadata_props}
    assert set(C.REQUIRED_META) <= set(meta)
    assert meta[C.META_STAGE] == "depth" and meta[C.META_UNTRAINED] == "false"
    assert meta[C.META_WEIGHTS] == sha256(hf_folder / "model.safetensors")
    facts = json.loads(meta[C.META_FACTS])
    assert facts["input_size"] == [384, 384] and facts["mean"] == [0.5] * 3 and facts["std"] == [0.5] * 3
    assert "folded into 52 conv weights" in facts["weight_standardisation"]
    manifest = json.loads(write_manifest(out, [result]).read_text())
    (entry,) = manifest["files"]
    assert entry["file"] == "depth.onnx" and entry["sha256"] == sha256(result.path)
    assert entry["untrained"] is False and entry["parity_max_abs_diff"]["depth"] <= PARITY_ATOL
