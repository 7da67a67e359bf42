"""Load Depth Anything V2 Small weights from what users have, safely, into `sharp_ref.depth_anything_v2`.

Accepted:
- a Hugging Face model folder (`depth-anything/Depth-Anything-V2-Small-hf` snapshot): `config.json` plus
  `model.safetensors` or `pytorch_model.bin` (or their sharded `*.index.json` forms); the config is checked
  to describe this exact network before any weights are read. A hub cache root
  (`models--depth-anything--Depth-Anything-V2-Small-hf`) with a single snapshot is accepted too;
- a single weights file in the HF layout (`.safetensors`, `.bin`, `.pt`, `.pth`).

Both HF key spellings load: transformers 5 names the attention projections `attention.{q,k,v,o}_proj`
(the project's reference manifest), files saved by transformers 4 (the hub's own) say
`attention.attention.{query,key,value}` and `attention.output.dense`; those are renamed, nothing else.
Folder and file reading are shared with DPT-Hybrid (`sharp_ref.hf_checkpoint`); problems raise
`CheckpointError` naming the file and what does not fit.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from sharp_ref.checkpoints import CheckpointError, load_into
from sharp_ref.depth_anything_v2 import (
    FUSION,
    HEAD_HIDDEN,
    HEADS,
    HIDDEN,
    LAYERS,
    LN_EPS,
    MAX_DEPTH,
    NECK_WIDTHS,
    OUT_INDICES,
    PATCH,
    PRETRAINED_GRID,
    REASSEMBLE_FACTORS,
)
from sharp_ref.hf_checkpoint import config_mismatches, config_value_equal, read_hf_checkpoint

PREFIXES = ("backbone.", "neck.", "head.")

# transformers 4 attention names -> transformers 5 (the manifest's), inside backbone.encoder.layer.<i>.
_LEGACY_ATTENTION = re.compile(r"^(backbone\.encoder\.layer\.\d+\.attention\.)(attention\.(query|key|value)|output\.dense)\.")
_LEGACY_NAMES = {"attention.query": "q_proj", "attention.key": "k_proj", "attention.value": "v_proj",
                 "output.dense": "o_proj"}

# --- Config validation ----------------------------------------------------------------------------------
# key: (value this network needs, DepthAnythingConfig class default when config.json omits the key)
DEPTH_ANYTHING_REQUIRED: dict[str, tuple[object, object]] = {
    "patch_size": (PATCH, 14),
    "reassemble_hidden_size": (HIDDEN, 384),
    "reassemble_factors": (list(REASSEMBLE_FACTORS), [4, 2, 1, 0.5]),
    "neck_hidden_sizes": (list(NECK_WIDTHS), [48, 96, 192, 384]),
    "fusion_hidden_size": (FUSION, 64),
    "head_in_index": (-1, -1),
    "head_hidden_size": (HEAD_HIDDEN, 32),
    "depth_estimation_type": ("relative", "relative"),
    "max_depth": (MAX_DEPTH, 1),
}
# Dinov2Config values needed, with Dinov2Config's class defaults.
DINOV2_REQUIRED: dict[str, tuple[object, object]] = {
    "hidden_size": (HIDDEN, 768),
    "num_hidden_layers": (LAYERS, 12),
    "num_attention_heads": (HEADS, 12),
    "mlp_ratio": (4, 4),
    "hidden_act": ("gelu", "gelu"),
    "layer_norm_eps": (LN_EPS, 1e-6),
    "image_size": (PATCH * PRETRAINED_GRID, 224),
    "patch_size": (PATCH, 14),
    "num_channels": (3, 3),
    "qkv_bias": (True, True),
    "use_swiglu_ffn": (False, False),
    "use_mask_token": (True, True),
    "apply_layernorm": (True, True),
    "reshape_hidden_states": (False, True),
}
# DepthAnythingConfig's own backbone defaults when config.json has no backbone_config at all.
_DEFAULT_BACKBONE = {"model_type": "dinov2", "image_size": 518, "hidden_size": 384, "num_attention_heads": 6,
                     "out_indices": [9, 10, 11, 12], "reshape_hidden_states": False}


def _out_indices(backbone: Mapping) -> list[int] | None:
    """The stages the backbone hands the neck, from out_indices or else out_features ("stageN")."""
    if backbone.get("out_indices") is not None:
        return list(backbone["out_indices"])
    features = backbone.get("out_features")
    if features:
        return [int(str(f).removeprefix("stage")) if str(f).startswith("stage") else -1 for f in features]
    return None


def validate_depth_anything_config(config: Mapping, source: str) -> None:
    """Raise CheckpointError unless `config` (a parsed config.json) describes Depth Anything V2 Small."""
    model_type = config.get("model_type")
    if model_type != "depth_anything":
        hint = " (use --depth-backend dpt-hybrid for DPT checkpoints)" if model_type == "dpt" else ""
        raise CheckpointError(
            f"{source}: describes a {model_type!r} model, not Depth Anything (model_type 'depth_anything'){hint}")
    problems = config_mismatches(config, DEPTH_ANYTHING_REQUIRED, "Depth Anything V2 Small")
    if config.get("backbone") or config.get("use_timm_backbone"):
        problems.append(f"a named/timm backbone ({config.get('backbone')!r}) instead of the built-in DINOv2")
    backbone = config.get("backbone_config")
    backbone = _DEFAULT_BACKBONE if backbone is None else backbone
    if not isinstance(backbone, Mapping):
        problems.append(f"backbone_config is a {type(backbone).__name__}, not a DINOv2 configuration")
    elif backbone.get("model_type") != "dinov2":
        problems.append(f"backbone_config is a {backbone.get('model_type')!r} backbone, not 'dinov2'")
    else:
        problems += config_mismatches(backbone, DINOV2_REQUIRED, "Depth Anything V2 Small", prefix="backbone_config.")
        indices = _out_indices(backbone)
        if indices is None or not config_value_equal(indices, list(OUT_INDICES)):
            problems.append(f"backbone_config.out_indices is {indices!r}, Depth Anything V2 Small has "
                            f"{list(OUT_INDICES)!r}")
    if problems:
        raise CheckpointError(f"{source}: not the Depth Anything V2 Small architecture: " + "; ".join(problems))


# --- Keys -------------------------------------------------------------------------------------------
def to_current_layout(sd: Mapping[str, torch.Tensor], source: str) -> dict[str, torch.Tensor]:
    """Strip a `module.` wrapper, rename transformers-4 attention keys; refuse a file of another family."""
    sd = {k.removeprefix("module."): v for k, v in sd.items()}
    if not any(k.startswith(PREFIXES) for k in sd):
        sample = ", ".join(list(sd)[:3])
        dpt = " (a DPT checkpoint: use --depth-backend dpt-hybrid)" if any(
            k.startswith(("dpt.", "pretrained.", "scratch.")) for k in sd) else ""
        raise CheckpointError(
            f"{source}: not a Depth Anything checkpoint: no key starts with {'/'.join(PREFIXES)} (Hugging Face "
            f"DepthAnythingForDepthEstimation){dpt}; first keys: {sample}")
    return {_LEGACY_ATTENTION.sub(lambda m: f"{m[1]}{_LEGACY_NAMES[m[2]]}.", k): v for k, v in sd.items()}


def read_depth_anything_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], str, str]:
    """A folder or file -> (state dict in the current HF layout, sha256 of the weights, description)."""
    sd, digest, source = read_hf_checkpoint(path, validate_depth_anything_config, "Depth Anything")
    return to_current_layout(sd, source), digest, source


def load_depth_anything_weights(model: nn.Module, path: str | Path) -> str:
    """Strictly load a Depth Anything V2 Small checkpoint (any accepted form) into `model`; returns its sha256."""
    sd, digest, source = read_depth_anything_checkpoint(path)
    load_into(model, sd, source)
    return digest
