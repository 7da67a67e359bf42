"""Load DPT-Hybrid weights from what users actually have, safely, into `sharp_ref.dpt_hybrid.DPTHybrid`.

Accepted:
- a Hugging Face model folder (`Intel/dpt-hybrid-midas` snapshot): `config.json` plus `model.safetensors`
  or `pytorch_model.bin` (or their sharded `*.index.json` forms). The config is checked to describe
  DPT-Hybrid before any weights are read. A hub cache root (`models--Intel--dpt-hybrid-midas`) with a
  single snapshot is accepted too;
- a single weights file in the HF layout (`.safetensors`, `.bin`, `.pt`, `.pth`);
- the original MiDaS/DPT release (`dpt_hybrid_384.pt`, `dpt_hybrid-midas-501f0c75.pt`): timm/MiDaS key
  names, translated by `midas_to_hf` (the fused `attn.qkv` is split into query/key/value).

Folder and file reading are shared with the other hub model (`sharp_ref.hf_checkpoint`); this module
holds DPT-Hybrid's own part: its config check and key layouts. Nothing is unpickled beyond tensors;
problems raise `CheckpointError` naming the file and what does not fit.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torch import nn

from sharp_ref.checkpoints import CheckpointError, load_into
from sharp_ref.hf_checkpoint import config_mismatches, config_value_equal, read_hf_checkpoint

HF_PREFIXES = ("dpt.", "neck.", "head.")
MIDAS_PREFIXES = ("pretrained.", "scratch.")

_HF_BIT = "dpt.embeddings.backbone.bit."
_MIDAS_BIT = "pretrained.model.patch_embed.backbone."
_HF_VIT = "dpt.encoder.layer."

# Original MiDaS/DPT key (regex, full match) -> HF key. The fused qkv is handled in `midas_to_hf`.
MIDAS_TO_HF_RULES: tuple[tuple[str, Callable[[re.Match], str]], ...] = (
    (re.escape(_MIDAS_BIT) + r"stem\.conv\.(.+)", lambda m: _HF_BIT + f"embedder.convolution.{m[1]}"),
    (re.escape(_MIDAS_BIT) + r"stem\.norm\.(.+)", lambda m: _HF_BIT + f"embedder.norm.{m[1]}"),
    (re.escape(_MIDAS_BIT) + r"stages\.(\d+)\.blocks\.(\d+)\.(.+)",
     lambda m: _HF_BIT + f"encoder.stages.{m[1]}.layers.{m[2]}.{m[3]}"),
    (r"pretrained\.model\.patch_embed\.proj\.(.+)", lambda m: f"dpt.embeddings.projection.{m[1]}"),
    (r"pretrained\.model\.cls_token", lambda m: "dpt.embeddings.cls_token"),
    (r"pretrained\.model\.pos_embed", lambda m: "dpt.embeddings.position_embeddings"),
    (r"pretrained\.model\.blocks\.(\d+)\.attn\.proj\.(.+)",
     lambda m: _HF_VIT + f"{m[1]}.attention.output.dense.{m[2]}"),
    (r"pretrained\.model\.blocks\.(\d+)\.mlp\.fc1\.(.+)", lambda m: _HF_VIT + f"{m[1]}.intermediate.dense.{m[2]}"),
    (r"pretrained\.model\.blocks\.(\d+)\.mlp\.fc2\.(.+)", lambda m: _HF_VIT + f"{m[1]}.output.dense.{m[2]}"),
    (r"pretrained\.model\.blocks\.(\d+)\.norm1\.(.+)", lambda m: _HF_VIT + f"{m[1]}.layernorm_before.{m[2]}"),
    (r"pretrained\.model\.blocks\.(\d+)\.norm2\.(.+)", lambda m: _HF_VIT + f"{m[1]}.layernorm_after.{m[2]}"),
    (r"pretrained\.model\.norm\.(.+)", lambda m: f"dpt.layernorm.{m[1]}"),
    (r"pretrained\.act_postprocess([34])\.0\.project\.0\.(.+)",
     lambda m: f"neck.reassemble_stage.readout_projects.{int(m[1]) - 1}.0.{m[2]}"),
    (r"pretrained\.act_postprocess([34])\.3\.(.+)",
     lambda m: f"neck.reassemble_stage.layers.{int(m[1]) - 1}.projection.{m[2]}"),
    (r"pretrained\.act_postprocess4\.4\.(.+)", lambda m: f"neck.reassemble_stage.layers.3.resize.{m[1]}"),
    (r"scratch\.layer([1-4])_rn\.(.+)", lambda m: f"neck.convs.{int(m[1]) - 1}.{m[2]}"),
    (r"scratch\.refinenet([1-4])\.out_conv\.(.+)",
     lambda m: f"neck.fusion_stage.layers.{4 - int(m[1])}.projection.{m[2]}"),
    (r"scratch\.refinenet([1-4])\.resConfUnit([12])\.conv([12])\.(.+)",
     lambda m: f"neck.fusion_stage.layers.{4 - int(m[1])}.residual_layer{m[2]}.convolution{m[3]}.{m[4]}"),
    (r"scratch\.output_conv\.([024])\.(.+)", lambda m: f"head.head.{m[1]}.{m[2]}"),
)
_QKV = re.compile(r"pretrained\.model\.blocks\.(\d+)\.attn\.qkv\.(weight|bias)")
# The original file also holds timm's ImageNet classifier, which DPT never uses.
MIDAS_UNUSED_PREFIXES = ("pretrained.model.head.",)


def midas_to_hf(sd: Mapping[str, torch.Tensor], source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Rename an original MiDaS/DPT-Hybrid state dict to the HF layout; unknown keys are kept as they are
    so the strict load names them."""
    out: dict[str, torch.Tensor] = {}
    for key, value in sd.items():
        if key.startswith(MIDAS_UNUSED_PREFIXES):
            continue
        qkv = _QKV.fullmatch(key)
        if qkv:
            block, kind = qkv[1], qkv[2]
            if value.shape[0] % 3:
                raise CheckpointError(f"{source}: {key} has {value.shape[0]} rows, not a fused q/k/v (3 x hidden)")
            for name, part in zip(("query", "key", "value"), value.chunk(3, dim=0)):
                out[f"{_HF_VIT}{block}.attention.attention.{name}.{kind}"] = part.clone()
            continue
        for pattern, rename in MIDAS_TO_HF_RULES:
            m = re.fullmatch(pattern, key)
            if m:
                out[rename(m)] = value
                break
        else:
            out[key] = value
    return out


def checkpoint_layout(sd: Mapping[str, torch.Tensor]) -> str:
    """'hf', 'midas', 'mixed' or 'unknown', from the key prefixes (a 'module.' wrapper is ignored).

    Only the family is decided here; stray keys inside a family are named by the strict load.
    """
    keys = [k[len("module."):] if k.startswith("module.") else k for k in sd]
    hf = any(k.startswith(HF_PREFIXES) for k in keys)
    midas = any(k.startswith(MIDAS_PREFIXES) for k in keys)
    if hf and midas:
        return "mixed"
    return "hf" if hf else "midas" if midas else "unknown"


def to_hf_layout(sd: Mapping[str, torch.Tensor], source: str) -> dict[str, torch.Tensor]:
    """Any accepted layout -> HF keys, or a CheckpointError saying what the file looks like."""
    sd = {k[len("module."):] if k.startswith("module.") else k: v for k, v in sd.items()}
    layout = checkpoint_layout(sd)
    if layout == "hf":
        return dict(sd)
    if layout == "midas":
        return midas_to_hf(sd, source)
    if layout == "mixed":
        raise CheckpointError(
            f"{source}: mixes Hugging Face ({'/'.join(HF_PREFIXES)}) and original MiDaS "
            f"({'/'.join(MIDAS_PREFIXES)}) key names; expected one or the other"
        )
    sample = ", ".join(list(sd)[:3])
    raise CheckpointError(
        f"{source}: not a DPT-Hybrid checkpoint: no key starts with {'/'.join(HF_PREFIXES)} (Hugging Face "
        f"DPTForDepthEstimation) or {'/'.join(MIDAS_PREFIXES)} (original MiDaS/DPT); first keys: {sample}"
    )


# --- Config validation ----------------------------------------------------------------------------------
# Value DPT-Hybrid needs, and the DPTConfig class default that applies when config.json omits the key
# (transformers may leave default values out). `None` as needed value: the key must be absent or null.
DPT_REQUIRED: dict[str, tuple[object, object]] = {
    # key: (required, class default)
    "is_hybrid": (True, False),
    "hidden_size": (768, 768),
    "num_hidden_layers": (12, 12),
    "num_attention_heads": (12, 12),
    "intermediate_size": (3072, 3072),
    "hidden_act": ("gelu", "gelu"),
    "image_size": (384, 384),
    "patch_size": (16, 16),
    "num_channels": (3, 3),
    "qkv_bias": (True, True),
    "backbone_out_indices": ([2, 5, 8, 11], [2, 5, 8, 11]),
    "readout_type": ("project", "project"),
    "reassemble_factors": ([1, 1, 1, 0.5], [4, 2, 1, 0.5]),
    "neck_hidden_sizes": ([256, 512, 768, 768], [96, 192, 384, 768]),
    "fusion_hidden_size": (256, 256),
    "head_in_index": (-1, -1),
    "use_batch_norm_in_fusion_residual": (False, False),
    "add_projection": (False, False),
    "neck_ignore_stages": ([0, 1], [0, 1]),
    "backbone_featmap_shape": ([1, 1024, 24, 24], [1, 1024, 24, 24]),
}
# BitConfig values DPT-Hybrid needs, with BitConfig's class defaults.
BIT_REQUIRED: dict[str, tuple[object, object]] = {
    "layer_type": ("bottleneck", "preactivation"),
    "global_padding": ("same", None),
    "depths": ([3, 4, 9], [3, 4, 6, 3]),
    "embedding_size": (64, 64),
    "num_groups": (32, 32),
    "hidden_act": ("relu", "relu"),
    "embedding_dynamic_padding": (True, False),
    "width_factor": (1, 1),
    "num_channels": (3, 3),
}


def validate_dpt_hybrid_config(config: Mapping, source: str) -> None:
    """Raise CheckpointError unless `config` (a parsed config.json) describes Intel/dpt-hybrid-midas's net."""
    model_type = config.get("model_type")
    if model_type != "dpt":
        raise CheckpointError(f"{source}: describes a {model_type!r} model, not DPT-Hybrid (model_type 'dpt')")
    if not config.get("is_hybrid", False):
        raise CheckpointError(
            f"{source}: a DPT config without is_hybrid (DPT-Large/Base or a BEiT/Swin/DINOv2 variant), "
            "not DPT-Hybrid"
        )
    problems = config_mismatches(config, DPT_REQUIRED, "DPT-Hybrid")
    bias = config.get("use_bias_in_fusion_residual")
    if bias not in (None, True):
        problems.append(f"use_bias_in_fusion_residual is {bias!r}, DPT-Hybrid has biased fusion convs")
    if config.get("backbone") or config.get("use_timm_backbone"):
        problems.append(f"a named/timm backbone ({config.get('backbone')!r}) instead of the built-in BiT")
    bit = config.get("backbone_config")
    if bit is not None:
        if bit.get("model_type", "bit") != "bit":
            problems.append(f"backbone_config is a {bit.get('model_type')!r} backbone, DPT-Hybrid uses BiT")
        problems += config_mismatches(bit, BIT_REQUIRED, "DPT-Hybrid", prefix="backbone_config.")
        widths = bit.get("hidden_sizes", [256, 512, 1024, 2048])
        if not config_value_equal(list(widths)[:3], [256, 512, 1024]):
            problems.append(f"backbone_config.hidden_sizes is {widths!r}, DPT-Hybrid starts [256, 512, 1024]")
    if problems:
        raise CheckpointError(f"{source}: not the DPT-Hybrid architecture: " + "; ".join(problems))


# --- Reading ------------------------------------------------------------------------------------------
def read_dpt_hybrid_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], str, str]:
    """A folder or file -> (state dict in HF layout, sha256 of the weights, description of the source)."""
    sd, digest, source = read_hf_checkpoint(path, validate_dpt_hybrid_config, "DPT-Hybrid")
    return to_hf_layout(sd, source), digest, source


def load_dpt_hybrid_weights(model: nn.Module, path: str | Path) -> str:
    """Strictly load a DPT-Hybrid checkpoint (any accepted form) into `model`; returns its sha256."""
    sd, digest, source = read_dpt_hybrid_checkpoint(path)
    load_into(model, sd, source)
    return digest
