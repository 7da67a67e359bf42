"""Checkpoint files in upstream formats with made-up values, built from the reference manifests.

Values are seeded and plausible (a deterministic model's weights plus noise), so models loading them
are well-conditioned and parity checks on them mean something.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path

import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def manifest(name: str) -> dict:
    return json.loads((SHARED / "reference" / f"{name}.json").read_text())


def made_up_like(template: dict[str, torch.Tensor], name: str, seed: int = 1, noise: float = 0.02) -> OrderedDict:
    """Every manifest key with its shape and dtype; floats = template * (1 + noise * N(0,1)), ints = 0."""
    g = torch.Generator().manual_seed(seed)
    out: OrderedDict[str, torch.Tensor] = OrderedDict()
    for key, info in manifest(name).items():
        shape = info["shape"]
        if info["dtype"] == "int64":
            out[key] = torch.zeros(shape, dtype=torch.int64)
            continue
        base = template[key].detach().clone().float()
        assert list(base.shape) == shape, key
        out[key] = base * (1 + noise * torch.randn(shape, generator=g))
        if key.endswith("running_var"):
            out[key] = out[key].abs() + 1e-3
    return out


@lru_cache(maxsize=1)
def untrained_pose_state() -> dict[str, torch.Tensor]:
    """The deterministic untrained pose net's weights (built once: its BN calibration takes seconds)."""
    from sharp_ref.effhandegonet3d import build_effhandegonet3d

    return build_effhandegonet3d()[0].state_dict()


def write_authors_pose(path: Path, seed: int = 1) -> Path:
    """EffHandEgoNet3D checkpoint_best.pth as the authors save it: torch.save(model.state_dict())."""
    torch.save(made_up_like(untrained_pose_state(), "effhandegonet3d", seed), path)
    return path


def write_authors_action(path: Path, seed: int = 1) -> Path:
    from sharp_ref.action_transformer import build_action_transformer

    model, _ = build_action_transformer()
    sd = made_up_like(model.state_dict(), "action_transformer", seed, noise=0.5)
    torch.save(sd, path)
    return path


def write_torchvision_effnet(path: Path, seed: int = 2) -> Path:
    """torchvision's efficientnet_v2_s ImageNet file layout (features.*, classifier.1.*)."""
    prefix = "backbone.backbone.0."
    trunk = {f"features.{k[len(prefix):]}": v for k, v in untrained_pose_state().items() if k.startswith(prefix)}
    g = torch.Generator().manual_seed(seed)
    trunk["classifier.1.weight"] = torch.randn(1000, 1280, generator=g) * 0.01
    trunk["classifier.1.bias"] = torch.zeros(1000)
    torch.save(made_up_like(trunk, "efficientnet_v2_s", seed), path)
    return path


def write_hf_folder(folder: Path, config: dict, sd: dict[str, torch.Tensor]) -> Path:
    """A Hugging Face model folder as the hub serves it: config.json + model.safetensors."""
    from safetensors import torch as safetensors_torch

    (folder / "config.json").write_text(json.dumps(config))
    safetensors_torch.save_file(sd, str(folder / "model.safetensors"))
    return folder


def state_dicts_equal(model: torch.nn.Module, expected: dict[str, torch.Tensor]) -> None:
    """`model` holds exactly `expected`: the same keys in the same order, every tensor equal."""
    sd = model.state_dict()
    assert list(sd) == list(expected)
    for key, value in expected.items():
        assert torch.equal(sd[key], value), key
