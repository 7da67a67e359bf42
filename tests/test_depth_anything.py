"""Depth Anything V2 Small backend: HF layout, known answers, loading, export parity, sharp-run and sharp-bench.

Known answers come from independent arithmetic (numpy bicubic and patch products, torch's own attention)
and from transformers 5.27.1 itself (values recorded once from a one-off comparison run; transformers is
not a dependency). The export runs once per module at a small size (126 = 9 patches, an odd grid like
518's 37) from a Hugging Face-format folder holding made-up values for every manifest entry.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from export.cli import main as export_main
from export.depth import build as build_depth
from export.depth import sample_images
from runtime.core.parity import NOISE_FACTOR
from tests.noise import judge_against_float64
from tests.pillow_oracle import pillow_horizontal_then_vertical

RANGE_FRACTION = 1e-3  # issue 11: the ONNX map within 1e-3 of the map's range of the torch reference
from export.writer import run_onnx
from runtime.core import contract as C
from runtime.core.facts import DEPTH_ANYTHING_V2_SMALL, DPT_HYBRID, IMAGENET_MEAN, IMAGENET_STD, depth_facts
from runtime.core.stage_inputs import resample_rule
from runtime.models import depth_backend
from runtime.session import RuntimeModelError
from sharp_ref.checkpoints import CheckpointError
from sharp_ref.depth_anything_loading import read_depth_anything_checkpoint, validate_depth_anything_config
from sharp_ref.depth_anything_v2 import (
    Attention,
    DepthAnythingStage,
    DepthAnythingV2,
    Layer,
    build_depth_anything_v2,
    fix_input_size,
    resize_position_grid,
)
from tests.conftest import SHARED, manifest
from tests.fakes import state_dicts_equal, write_hf_folder
from tests.model_fixtures import SAMPLE_CAM, SAMPLE_VIDEO, copy_models, tiny_models

safetensors_torch = pytest.importorskip("safetensors.torch")

MANIFEST = manifest("depth_anything_v2_small")
HF_CONFIG = json.loads((SHARED / "reference" / "depth_anything_v2_small_config.json").read_text())
PARAMETERS = 24_785_089  # from the reference notes
EXPORT_SIZE = 126


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def made_up_state_dict(seed: int = 7) -> dict[str, torch.Tensor]:
    """A value for every manifest entry: biases, LayerScales and norm scales away from their defaults, the
    neck and head convs unit-gain, so every parameter moves the output."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for key, info in MANIFEST.items():
        shape = info["shape"]
        noise = torch.randn(shape, generator=g)
        if key.endswith("bias"):
            value = 0.05 * noise
        elif key.endswith("lambda1"):
            value = 0.1 + 0.05 * noise
        elif len(shape) == 1:
            value = 1.0 + 0.1 * noise
        elif len(shape) == 4 and key.startswith(("neck.", "head.")):
            transposed = key.startswith(("neck.reassemble_stage.layers.0.resize", "neck.reassemble_stage.layers.1.resize"))
            value = noise / math.sqrt(shape[0] if transposed else math.prod(shape[1:]))
        else:
            value = 0.02 * noise
        sd[key] = value.contiguous()
    sd["head.conv3.bias"] = torch.ones(1)
    return sd


def to_transformers4(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The same weights under transformers 4's DINOv2 attention names (the hub file's own)."""
    names = {"q_proj": "attention.query", "k_proj": "attention.key", "v_proj": "attention.value",
             "o_proj": "output.dense"}
    out = {}
    for key, value in sd.items():
        parts = key.split(".")
        if key.startswith("backbone.encoder.layer.") and parts[5] in names:
            key = ".".join(parts[:5] + [names[parts[5]]] + parts[6:])
        out[key] = value
    return out


@pytest.fixture(scope="module")
def made_up() -> dict[str, torch.Tensor]:
    return made_up_state_dict()


@pytest.fixture(scope="module")
def hf_folder(tmp_path_factory, made_up) -> Path:
    return write_hf_folder(tmp_path_factory.mktemp("Depth-Anything-V2-Small-hf"), HF_CONFIG, made_up)


# --- architecture ---------------------------------------------------------------------------------------
def test_state_dict_is_the_hf_layout_key_for_key():
    with torch.device("meta"):
        model = DepthAnythingV2()
    sd = model.state_dict()
    assert list(sd) == list(MANIFEST)  # same keys, same order
    for key, info in MANIFEST.items():
        assert list(sd[key].shape) == info["shape"] and str(sd[key].dtype) == f"torch.{info['dtype']}", key
    assert sum(p.numel() for p in model.parameters()) == PARAMETERS


def test_feature_shapes_at_252():
    model, _ = build_depth_anything_v2()
    seen: dict[str, tuple] = {}
    for name in ("backbone", "neck.reassemble_stage", "neck.fusion_stage", "head.conv1"):
        model.get_submodule(name).register_forward_hook(
            lambda m, i, o, name=name: seen.__setitem__(name, [tuple(t.shape) for t in o] if isinstance(o, list)
                                                        else tuple(o.shape)))
    with torch.no_grad():
        out = model(torch.zeros(2, 3, 252, 252))
    assert seen["backbone"] == [(2, 1 + 18 * 18, 384)] * 4  # blocks 3/6/9/12, CLS still in
    assert seen["neck.reassemble_stage"] == [(2, 48, 72, 72), (2, 96, 36, 36), (2, 192, 18, 18), (2, 384, 9, 9)]
    assert seen["neck.fusion_stage"] == (2, 64, 144, 144)
    assert seen["head.conv1"] == (2, 32, 144, 144)
    assert out.shape == (2, 252, 252)


def test_sizes_must_be_multiples_of_14():
    model, _ = build_depth_anything_v2()
    for shape in ((1, 3, 250, 252), (1, 3, 252, 7), (1, 4, 252, 252)):
        with pytest.raises(ValueError, match="multiples of 14"):
            model(torch.zeros(shape))
    with pytest.raises(ValueError, match="multiple of 14"):
        fix_input_size(model, 520)


def test_untrained_init_is_deterministic_and_gives_a_spread_map():
    a, tag = build_depth_anything_v2()
    b, _ = build_depth_anything_v2()
    assert tag == "untrained"
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    with torch.no_grad():
        d = DepthAnythingStage(a)(sample_images(1, size=EXPORT_SIZE))
    assert float(d.min()) >= 0.0
    assert 1.0 < float(d.max() - d.min()) < 20.0 and float(d.std()) > 0.2  # measured: 0..3, std 0.55
    assert float((d == 0).float().mean()) < 0.3  # the final ReLU clamps few pixels (measured 8%)


# --- known answers on the pieces --------------------------------------------------------------------------
def cubic_weights(t: float, a: float = -0.75) -> list[float]:
    """Keys' cubic convolution weights of the 4 taps around a sample at fractional offset t."""
    def k(x: float) -> float:
        x = abs(x)
        return ((a + 2) * x - (a + 3)) * x * x + 1 if x <= 1 else (((x - 5) * x + 8) * x - 4) * a if x < 2 else 0.0

    return [k(t + 1), k(t), k(1 - t), k(2 - t)]


def bicubic_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) resampling matrix: half-pixel centres, scale n_in / n_out, edge taps clamped."""
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        src = (i + 0.5) * n_in / n_out - 0.5
        i0 = math.floor(src)
        for j, w in zip(range(i0 - 1, i0 + 3), cubic_weights(src - i0)):
            m[i, min(max(j, 0), n_in - 1)] += w
    return m


@pytest.mark.parametrize("grid", [18, 26, 9, 40])
def test_position_grid_resize_is_torch_bicubic_computed_independently(grid):
    g = torch.Generator().manual_seed(grid)
    table = torch.randn(1, 37 * 37, 5, generator=g)
    ours = resize_position_grid(table, (grid, grid)).numpy().reshape(grid, grid, 5)
    m = bicubic_matrix(37, grid)
    expected = np.einsum("ia,jb,abc->ijc", m, m, table.numpy().astype(np.float64).reshape(37, 37, 5))
    np.testing.assert_allclose(ours, expected, atol=2e-5)


def test_position_table_stored_at_518_resized_elsewhere_and_fixed_for_export():
    model, _ = build_depth_anything_v2()
    emb = model.backbone.embeddings
    assert emb.position_table((37, 37)) is emb.position_embeddings  # no resampling at the stored size
    table = emb.position_table((9, 9))
    assert table.shape == (1, 82, 384) and torch.equal(table[:, :1], emb.position_embeddings[:, :1])  # CLS kept
    x = sample_images(1, size=EXPORT_SIZE)
    stage = DepthAnythingStage(model)
    with torch.no_grad():
        before = stage(x)
        fix_input_size(model, EXPORT_SIZE)
        assert torch.equal(emb.position_table((9, 9)), table)
        assert torch.equal(stage(x), before)


def test_patch_embedding_is_one_product_per_patch_in_row_major_order():
    model, _ = build_depth_anything_v2()
    patch = model.backbone.embeddings.patch_embeddings
    x = torch.rand(1, 3, 28, 42, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        tokens = patch(x)[0].numpy()
    w = patch.projection.weight.detach().numpy().reshape(384, -1).astype(np.float64)
    b = patch.projection.bias.detach().numpy()
    xs = x[0].numpy().astype(np.float64)
    expected = [w @ xs[:, 14 * r:14 * r + 14, 14 * c:14 * c + 14].reshape(-1) + b for r in range(2) for c in range(3)]
    np.testing.assert_allclose(tokens, np.stack(expected), atol=1e-5)


def test_attention_matches_torch_multihead_attention():
    torch.manual_seed(0)
    attn = Attention().eval()
    mha = nn.MultiheadAttention(384, 6, batch_first=True).eval()
    with torch.no_grad():
        mha.in_proj_weight.copy_(torch.cat([attn.q_proj.weight, attn.k_proj.weight, attn.v_proj.weight]))
        mha.in_proj_bias.copy_(torch.cat([attn.q_proj.bias, attn.k_proj.bias, attn.v_proj.bias]))
        mha.out_proj.weight.copy_(attn.o_proj.weight)
        mha.out_proj.bias.copy_(attn.o_proj.bias)
        x = torch.randn(2, 10, 384)
        torch.testing.assert_close(attn(x), mha(x, x, x, need_weights=False)[0], atol=1e-5, rtol=1e-5)


def test_layer_is_pre_norm_with_layer_scale():
    torch.manual_seed(1)
    layer = Layer().eval()
    with torch.no_grad():
        for p in (layer.layer_scale1.lambda1, layer.layer_scale2.lambda1, layer.norm1.bias, layer.norm2.weight):
            p.copy_(torch.randn(384))
        x = torch.randn(1, 5, 384)
        h = x + layer.layer_scale1.lambda1 * layer.attention(F.layer_norm(x, (384,), layer.norm1.weight,
                                                                          layer.norm1.bias, 1e-6))
        n2 = F.layer_norm(h, (384,), layer.norm2.weight, layer.norm2.bias, 1e-6)
        expected = h + layer.layer_scale2.lambda1 * layer.mlp.fc2(F.gelu(layer.mlp.fc1(n2)))
        torch.testing.assert_close(layer(x), expected)


# transformers 5.27.1 DepthAnythingForDepthEstimation (eager attention, float64) with made_up_state_dict(7)
# on torch.rand(1, 3, 56, 56, generator=manual_seed(56)) ImageNet-normalised by hand: pixel -> value.
TRANSFORMERS_KNOWN_ANSWERS: dict[tuple[int, int], float] = {
    (0, 0): 2.0820287459536, (0, 55): 2.1372553212582805, (13, 27): 3.27469417482633, (28, 28): 3.423149599695407,
    (41, 3): 4.761297185453066, (55, 55): 2.14624175730591, (20, 44): 3.517307879824286,
}
TRANSFORMERS_MEAN = 3.0839331651031823


def test_matches_transformers_known_answers(made_up):
    model = DepthAnythingV2()
    model.load_state_dict(made_up)
    model = model.double().eval()
    x = torch.rand(1, 3, 56, 56, generator=torch.Generator().manual_seed(56), dtype=torch.float64)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float64).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float64).view(1, 3, 1, 1)
    with torch.no_grad():
        d = model((x - mean) / std)[0]
    for (r, c), value in TRANSFORMERS_KNOWN_ANSWERS.items():
        assert float(d[r, c]) == pytest.approx(value, rel=1e-9, abs=1e-12), (r, c)
    assert float(d.mean()) == pytest.approx(TRANSFORMERS_MEAN, rel=1e-9)


def test_float64_and_float32_agree(made_up):
    model = DepthAnythingV2()
    model.load_state_dict(made_up)
    stage = DepthAnythingStage(model.eval())
    x = sample_images(1, size=EXPORT_SIZE)
    with torch.no_grad():
        d32 = stage(x).double()
        d64 = stage.double()(x.double())
    rel = float((d32 - d64).abs().max()) / float(d64.max() - d64.min())
    assert rel < 1e-4  # fp32 noise of the whole network: measured ~2e-6 of the range


# --- the backend's resize: Pillow's antialiased BICUBIC, bit for bit -----------------------------------------
@pytest.mark.parametrize("in_wh,out_wh", [
    ((1280, 720), (518, 518)), ((1280, 720), (252, 252)), ((640, 480), (364, 364)), ((100, 50), (518, 518)),
    ((1279, 721), (383, 385)), ((518, 518), (518, 518)), ((3000, 20), (7, 30)),
])
def test_bicubic_resize_equals_pillow_pixel_for_pixel(in_wh, out_wh):
    from runtime.core.pil_resize import resize_bicubic_pil

    rng = np.random.default_rng(in_wh[0] + out_wh[1])
    img = rng.integers(0, 256, (in_wh[1], in_wh[0], 3), dtype=np.uint8)
    img[:, ::7], img[:, 3::7] = 255, 0  # hard edges: the cubic's negative lobes overshoot both ends
    np.testing.assert_array_equal(resize_bicubic_pil(img, out_wh), pillow_horizontal_then_vertical(img, out_wh, "BICUBIC"))


def test_bicubic_hand_worked_upscale_clips_its_overshoot():
    """[0, 255] -> 4 pixels, a = -0.5: centres 0.25..1.75; pixel 1 has normalised weights (0.793, 0.207), so
    255 * 0.207 = 52.8 -> 53; pixels 0 and 3 overshoot to -22.5 and 277.5 and are clipped."""
    from runtime.core.pil_resize import resize_bicubic_pil

    row = np.array([[0, 255]], np.uint8)
    assert resize_bicubic_pil(row, (4, 1)).tolist() == [[0, 53, 202, 255]]


# --- loading ----------------------------------------------------------------------------------------------
def test_hf_folder_with_safetensors_loads_exactly(hf_folder, made_up):
    model, tag = build_depth_anything_v2(hf_folder)
    assert tag == sha256(hf_folder / "model.safetensors")
    state_dicts_equal(model, made_up)


def test_pytorch_model_bin_single_file_and_transformers4_names_load_exactly(tmp_path, made_up):
    (tmp_path / "config.json").write_text(json.dumps(HF_CONFIG))
    old = to_transformers4(made_up)
    assert "backbone.encoder.layer.11.attention.attention.query.weight" in old
    assert "backbone.encoder.layer.0.attention.output.dense.bias" in old
    torch.save(old, tmp_path / "pytorch_model.bin")
    model, tag = build_depth_anything_v2(tmp_path)
    assert tag == sha256(tmp_path / "pytorch_model.bin")
    state_dicts_equal(model, made_up)
    single = tmp_path / "weights.safetensors"
    safetensors_torch.save_file({f"module.{k}": v for k, v in made_up.items()}, str(single))
    model, tag = build_depth_anything_v2(single)  # a bare file in the HF layout, DataParallel prefix too
    assert tag == sha256(single)
    state_dicts_equal(model, made_up)


def test_sharded_folder_and_hub_cache_root_load_exactly(tmp_path, made_up):
    snap = tmp_path / "models--depth-anything--Depth-Anything-V2-Small-hf" / "snapshots" / "5d2b3f1a"
    snap.mkdir(parents=True)
    (snap / "config.json").write_text(json.dumps(HF_CONFIG))
    keys = list(made_up)
    shards = {"model-00001-of-00002.safetensors": keys[:150], "model-00002-of-00002.safetensors": keys[150:]}
    for name, part in shards.items():
        safetensors_torch.save_file({k: made_up[k] for k in part}, str(snap / name))
    index = {"metadata": {}, "weight_map": {k: name for name, part in shards.items() for k in part}}
    (snap / "model.safetensors.index.json").write_text(json.dumps(index))
    model, tag = build_depth_anything_v2(snap.parents[1])
    state_dicts_equal(model, made_up)
    expected = hashlib.sha256("".join(sha256(snap / n) for n in sorted(shards)).encode()).hexdigest()
    assert tag == expected
    (snap.parent / "77aa").mkdir()
    (snap.parent / "77aa" / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="2 snapshots"):
        read_depth_anything_checkpoint(snap.parents[1])


def test_reference_config_is_accepted_and_omitted_defaults_too():
    validate_depth_anything_config(HF_CONFIG, "config.json")
    lean = {"model_type": "depth_anything", "backbone_config": {
        "model_type": "dinov2", "hidden_size": 384, "num_attention_heads": 6, "image_size": 518,
        "out_indices": [3, 6, 9, 12], "reshape_hidden_states": False}}
    validate_depth_anything_config(lean, "config.json")  # everything else at the class defaults
    by_features = {**lean, "backbone_config": {**lean["backbone_config"], "out_indices": None,
                                               "out_features": ["stage3", "stage6", "stage9", "stage12"]}}
    validate_depth_anything_config(by_features, "config.json")


BACKBONE = HF_CONFIG["backbone_config"]


@pytest.mark.parametrize("change,message", [
    ({"model_type": "dpt"}, r"'dpt' model.*--depth-backend dpt-hybrid"),
    ({"backbone_config": {**BACKBONE, "model_type": "vit"}}, "'vit' backbone"),
    ({"backbone_config": {**BACKBONE, "hidden_size": 768, "num_attention_heads": 12}}, "hidden_size is 768"),
    ({"neck_hidden_sizes": [96, 192, 384, 768]}, "neck_hidden_sizes"),
    ({"backbone_config": None}, r"out_indices is \[9, 10, 11, 12\]"),  # DepthAnythingConfig's own default
    ({"depth_estimation_type": "metric", "max_depth": 20}, "depth_estimation_type is 'metric'"),
    ({"backbone_config": {**BACKBONE, "use_swiglu_ffn": True}}, "use_swiglu_ffn"),
    ({"fusion_hidden_size": 256}, "fusion_hidden_size is 256"),
])
def test_other_configs_are_refused_clearly(tmp_path, change, message):
    (tmp_path / "config.json").write_text(json.dumps({**HF_CONFIG, **change}))
    with pytest.raises(CheckpointError, match=message) as err:
        read_depth_anything_checkpoint(tmp_path)  # refused before any weights are looked for
    assert str(tmp_path / "config.json") in str(err.value)


def test_mismatched_checkpoints_name_the_file_and_the_keys(tmp_path, made_up):
    dpt = tmp_path / "dpt.safetensors"
    safetensors_torch.save_file({"dpt.embeddings.cls_token": torch.zeros(1, 1, 768)}, str(dpt))
    with pytest.raises(CheckpointError, match=r"not a Depth Anything checkpoint.*dpt-hybrid"):
        build_depth_anything_v2(dpt)
    partial = dict(made_up)
    del partial["head.conv2.bias"]
    partial["backbone.embeddings.position_embeddings"] = torch.zeros(1, 577, 384)  # a 24x24 (ViT-B/16-like) table
    partial["head.conv4.weight"] = torch.zeros(1)
    path = tmp_path / "partial.safetensors"
    safetensors_torch.save_file(partial, str(path))
    with pytest.raises(CheckpointError) as err:
        build_depth_anything_v2(path)
    text = str(err.value)
    assert text.startswith(str(path)) and "DepthAnythingV2" in text
    assert "1 missing key(s): head.conv2.bias" in text
    assert "1 unexpected key(s): head.conv4.weight" in text
    assert "backbone.embeddings.position_embeddings: file (1, 577, 384) vs model (1, 1370, 384)" in text


def test_cli_reports_a_bad_checkpoint_in_one_line(tmp_path, capsys):
    bad = tmp_path / "depth-anything-base"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({**HF_CONFIG, "backbone_config": {**BACKBONE, "hidden_size": 768}}))
    out = tmp_path / "models"
    rc = export_main(["--stages", "depth", "--depth-backend", DEPTH_ANYTHING_V2_SMALL, "--depth-size", "126",
                      "--depth-weights", str(bad), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and err[0].startswith("sharp-export: error:") and "hidden_size" in err[0]
    assert not (out / "depth.onnx").exists()


@pytest.mark.parametrize("argv,message", [
    (["--depth-backend", DEPTH_ANYTHING_V2_SMALL, "--depth-size", "130"], "positive multiple of 14"),
    (["--depth-backend", DEPTH_ANYTHING_V2_SMALL, "--depth-size", "0"], "positive multiple of 14"),
    (["--depth-size", "518"], "DPT-Hybrid takes 384x384 only"),
    (["--depth-backend", DEPTH_ANYTHING_V2_SMALL, "--depth-size", "130", "--frame"], "positive multiple of 14"),
])
def test_cli_refuses_depth_options_that_do_not_fit(tmp_path, argv, message):
    with pytest.raises(SystemExit) as err:
        export_main(["--stages", "depth", *argv, "--out", str(tmp_path / "m")])
    assert str(err.value).startswith("sharp-export: error:") and message in str(err.value)
    assert not (tmp_path / "m").exists()  # refused before anything was exported


# --- depth.onnx at a small size -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def da_export(tmp_path_factory, hf_folder) -> Path:
    """depth.onnx (Depth Anything V2 Small at 126x126) from the HF folder, exported once per module."""
    out = tmp_path_factory.mktemp("models-da")
    assert export_main(["--stages", "depth", "--depth-backend", DEPTH_ANYTHING_V2_SMALL, "--depth-size",
                        str(EXPORT_SIZE), "--depth-weights", str(hf_folder), "--out", str(out)]) == 0
    return out


def file_facts(path: Path) -> tuple[onnx.ModelProto, dict, dict]:
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    return model, meta, json.loads(meta[C.META_FACTS])


def test_exported_file_records_its_backend_size_and_preprocessing(da_export, hf_folder):
    model, meta, facts = file_facts(da_export / "depth.onnx")
    assert meta[C.META_STAGE] == "depth" and meta[C.META_UNTRAINED] == "false"
    assert meta[C.META_WEIGHTS] == sha256(hf_folder / "model.safetensors")
    assert facts["backend"] == DEPTH_ANYTHING_V2_SMALL and facts["input_size"] == [EXPORT_SIZE, EXPORT_SIZE]
    assert facts["mean"] == list(IMAGENET_MEAN) and facts["std"] == list(IMAGENET_STD)
    assert facts["resample"] == "pil_bicubic" and facts["size_multiple"] == 14
    assert json.loads(meta[C.META_IO]) == C.depth_contract(EXPORT_SIZE).as_dict()
    dims = [[d.dim_param or d.dim_value for d in t.type.tensor_type.shape.dim]
            for t in (model.graph.input[0], model.graph.output[0])]
    assert dims == [["batch", 3, EXPORT_SIZE, EXPORT_SIZE], ["batch", EXPORT_SIZE, EXPORT_SIZE]]
    constants = {i.name for i in model.graph.initializer}
    resizes = [n for n in model.graph.node if n.op_type == "Resize"]
    assert resizes and not any(n.input[0] in constants for n in resizes)  # position table precomputed
    assert "Depth Anything V2 Small" in model.doc_string and not model.doc_string.startswith("UNTRAINED")


def test_exported_depth_is_within_fp32_noise_of_the_float64_reference(da_export, made_up):
    model = DepthAnythingV2()
    model.load_state_dict(made_up)
    stage = DepthAnythingStage(model.eval())
    x = sample_images(2, seed=11, size=EXPORT_SIZE)  # not the export's own check sample
    with torch.no_grad():
        d32 = stage(x).numpy().astype(np.float64)
        d64 = stage.double()(x.double()).numpy()
    got = run_onnx(da_export / "depth.onnx", {"image": x.numpy()})["depth"].astype(np.float64)
    span = d64.max() - d64.min()
    torch_noise = np.abs(d32 - d64).max()
    assert np.abs(got - d32).max() <= RANGE_FRACTION * span  # the contract's bound: 1e-3 of the map's range
    assert np.abs(got - d64).max() <= NOISE_FACTOR * torch_noise  # measured ~1x torch's own fp32 error
    assert not judge_against_float64("depth", {"depth": got}, {"depth": d32}, {"depth": d64})
    _, _, facts = file_facts(da_export / "depth.onnx")
    entry = json.loads((da_export / "manifest.json").read_text())["files"][0]
    f = entry["parity"]["depth"]
    assert f["error"] <= f["bound"] <= RANGE_FRACTION and 0 < f["torch_fp32_noise"]
    assert facts["parity_oracle"]["reference"] == "float64 torch"


def test_exported_batch_axis_is_dynamic(da_export):
    x = sample_images(3, seed=4, size=EXPORT_SIZE).numpy()
    whole = run_onnx(da_export / "depth.onnx", {"image": x})["depth"]
    rows = [run_onnx(da_export / "depth.onnx", {"image": x[i:i + 1]})["depth"][0] for i in range(3)]
    np.testing.assert_allclose(whole, np.stack(rows), atol=1e-5)


def test_untrained_build_is_marked_untrained():
    args = argparse.Namespace(depth_weights=None, depth_backend=DEPTH_ANYTHING_V2_SMALL, depth_size=28)
    (stage,) = build_depth(args)
    assert stage.untrained and stage.weights == "untrained" and stage.source == "deterministic initialisation"
    assert stage.contract.inputs[0].shape == ("batch", 3, 28, 28)
    assert stage.extra_facts["backend"] == DEPTH_ANYTHING_V2_SMALL


# --- runtime --------------------------------------------------------------------------------------------------
def test_resize_rule_is_read_from_the_machine_readable_key():
    assert resample_rule(depth_facts(DEPTH_ANYTHING_V2_SMALL, 252)) == "pil_bicubic"
    assert resample_rule(depth_facts(DPT_HYBRID)) == "pil_bilinear"
    legacy = {k: v for k, v in depth_facts(DPT_HYBRID).items() if k not in ("resample", "backend")}  # a 1.0 file
    assert resample_rule(legacy) == "pil_bilinear" and depth_backend(legacy) == DPT_HYBRID
    assert resample_rule({"resize": "bilinear to 512x512 (cv2.INTER_LINEAR)"}) == "cv2_linear"  # 1.0 pose file
    assert resample_rule({"resize": "a text that mentions PIL", "resample": "cv2_linear"}) == "cv2_linear"
    with pytest.raises(RuntimeModelError, match="lanczos"):
        resample_rule({"resample": "lanczos"}, "depth.onnx")


@pytest.fixture(scope="module")
def da_models(da_export, tmp_path_factory) -> Path:
    """The tiny pose, action and detector stages with the Depth Anything depth file."""
    folder = copy_models(tiny_models().models_dir, tmp_path_factory.mktemp("da-models"),
                         stages=("pose", "action", "detector"))
    shutil.copyfile(da_export / "depth.onnx", folder / "depth.onnx")
    doc = json.loads((folder / "manifest.json").read_text())
    doc["files"] += json.loads((da_export / "manifest.json").read_text())["files"]
    (folder / "manifest.json").write_text(json.dumps(doc))
    return folder


def test_sharp_run_end_to_end_with_the_depth_anything_file(da_models, made_up, tmp_path, capsys):
    from runtime.cli import main as run_main
    from runtime.core.resize import preprocess_depth
    from runtime.sources import open_source
    from runtime.stage_models import load_models

    out = tmp_path / "out"
    rc = run_main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(da_models), "--out", str(out),
                   "--window", "8", "--stride", "4"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["depth_backend"] == DEPTH_ANYTHING_V2_SMALL
    assert summary["resize"]["depth"] == "pil_bicubic" and summary["models"]["depth"]["untrained"] is False
    assert summary["untrained"] is True  # the tiny pose and action stand-ins
    assert any("re-tune" in n and DEPTH_ANYTHING_V2_SMALL in n for n in summary["notes"])
    assert summary["frames"] == 32 and summary["latency"]["depth"]["count"] == 32
    assert len((out / "frames.jsonl").read_text().splitlines()) == 32

    # the runtime's depth map of frame 0 is the reference's on the Pillow-bicubic 126x126 squash
    models = load_models(da_models)
    assert models.depth.size == (EXPORT_SIZE, EXPORT_SIZE) and models.depth.backend == DEPTH_ANYTHING_V2_SMALL
    frame = next(iter(open_source(str(SAMPLE_VIDEO)))).rgb
    got = models.depth(frame)
    model = DepthAnythingV2()
    model.load_state_dict(made_up)
    with torch.no_grad():
        ref = DepthAnythingStage(model.eval())(
            torch.from_numpy(preprocess_depth(frame, (EXPORT_SIZE, EXPORT_SIZE), resample="pil_bicubic"))[None])
    assert got.shape == (1, 1, EXPORT_SIZE, EXPORT_SIZE)
    assert np.abs(got[:, 0] - ref.numpy()).max() <= RANGE_FRACTION * float(ref.max() - ref.min())

    # the torch reference pipeline prepares the frame by the same facts
    from sharp_ref.pipeline import ReferencePipeline

    tiny = tiny_models()
    _, _, facts = file_facts(da_models / "depth.onnx")
    pipeline = ReferencePipeline(tiny.pose, tiny.action, depth=DepthAnythingStage(model.eval()), depth_facts=facts)
    K = np.array([[636.7, 0, 635.3], [0, 636.3, 366.9], [0, 0, 1]], np.float32)
    np.testing.assert_array_equal(pipeline.frame(frame, K).depth, ref[0].numpy())


def test_sharp_bench_times_the_depth_anything_file_beside_its_torch_reference(da_models, tmp_path):
    from runtime.bench import main as bench_main
    from sharp_ref.bench_torch import depth_graph

    report = tmp_path / "report.json"
    assert bench_main(["--models", str(da_models), "--stages", "depth", "--runs", "1", "--warmup", "0", "--min-seconds", "0",
                       "--quick-peak", "--compare-torch", "--out", str(report)]) == 0
    (row,) = json.loads(report.read_text())["stages"]
    assert row["depth_backend"] == DEPTH_ANYTHING_V2_SMALL and row["input_size"] == [EXPORT_SIZE, EXPORT_SIZE]
    assert 2.0 < row["gflops_per_item"] < 6.0  # ~19.1 GFLOPs at 252 scaled by (126/252)^2, plus the head
    assert row["torch"]["median_ms"] > 0
    _, _, facts = file_facts(da_models / "depth.onnx")
    assert isinstance(depth_graph(facts), DepthAnythingStage)


def test_int8_calibration_feeds_follow_the_depth_file(da_export):
    from export import calibration_data as Q
    from export.variants import model_facts
    from runtime.core.resize import preprocess_depth

    frame = np.random.default_rng(0).integers(0, 256, (180, 320, 3), dtype=np.uint8)
    facts = model_facts(da_export / "depth.onnx")
    (feed,) = Q.depth_feeds([frame], facts)
    np.testing.assert_array_equal(feed["image"][0], preprocess_depth(frame, (126, 126), resample="pil_bicubic"))
    (dpt,) = Q.depth_feeds([frame])  # no facts: DPT-Hybrid's rule, as before
    np.testing.assert_array_equal(dpt["image"][0], preprocess_depth(frame))


def test_depth_cache_feeds_the_depth_anything_file_at_its_own_size(da_export, tmp_path):
    import cv2

    from runtime.core.resize import preprocess_depth
    from sharp_ref.masking import quantise_depth
    from sharp_ref.training.depth_cache import main as cache_main

    rgb = tmp_path / "data" / "subject1" / "h1" / "0" / "cam4" / "rgb"
    rgb.mkdir(parents=True)
    frame = np.random.default_rng(3).integers(0, 256, (72, 128, 3), dtype=np.uint8)
    cv2.imwrite(str(rgb / "000000.png"), frame[:, :, ::-1])
    assert cache_main([str(tmp_path / "data"), "--onnx", str(da_export / "depth.onnx"), "--quiet"]) == 0
    png = cv2.imread(str(rgb.parent / "depth_est_low" / "000000.png"), cv2.IMREAD_UNCHANGED)
    image = preprocess_depth(frame, (EXPORT_SIZE, EXPORT_SIZE), resample="pil_bicubic")[None]
    expected = quantise_depth(run_onnx(da_export / "depth.onnx", {"image": image})["depth"][0])
    assert png.shape == (EXPORT_SIZE, EXPORT_SIZE)
    assert np.abs(png.astype(int) - expected.astype(int)).max() <= 1  # truncation ties under fp32 rounding
