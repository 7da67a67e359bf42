"""Read a Hugging Face model folder or weights file safely, for any model the project loads from the hub.

Both depth backends (`sharp_ref.dpt_loading`, `sharp_ref.depth_anything_loading`) accept the same
forms, so the reading lives here once:
- a model folder: `config.json` plus `model.safetensors` or `pytorch_model.bin` (or their sharded
  `*.index.json` forms). The config is checked by the caller's `validate` before any weights are read;
- a hub cache root (`models--<org>--<name>`) holding a single snapshot;
- a single weights file (`.safetensors`, `.bin`, `.pt`, `.pth`).

Nothing is unpickled beyond tensors (`read_state_dict`); JSON files are read with a size cap; problems
raise `CheckpointError` naming the file and what does not fit. Key layouts stay each model's own.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from pathlib import Path

import torch

from sharp_ref.checkpoints import CheckpointError, read_state_dict, sha256_file

HF_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
JSON_FILE_CAP = 16 * 1024 * 1024  # a config.json or shard index is kilobytes; never read a device or a huge file

ConfigCheck = Callable[[Mapping, str], None]  # (parsed config.json, its path) -> raises CheckpointError


def config_value_equal(a: object, b: object) -> bool:
    """Config equality: strings case-insensitively ('SAME' == 'same'), lists item by item, bools exactly."""
    if isinstance(a, str) and isinstance(b, str):
        return a.lower() == b.lower()
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(config_value_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    return a == b


def config_mismatches(config: Mapping, required: Mapping[str, tuple[object, object]], model: str,
                      prefix: str = "") -> list[str]:
    """One line per key whose value (or the class default when omitted) is not what `model` needs.

    `required` maps key -> (needed value, the config class's default); transformers may leave defaults out.
    """
    problems = []
    for key, (needed, default) in required.items():
        value = config.get(key, default)
        if not config_value_equal(value, needed):
            problems.append(f"{prefix}{key} is {value!r}, {model} has {needed!r}")
    return problems


def _read_json_text(path: Path) -> str:
    from runtime.core.validate import InputFileError, read_text_capped

    try:
        return read_text_capped(path, JSON_FILE_CAP, "JSON file")
    except InputFileError as e:
        raise CheckpointError(str(e)) from None


def _read_sharded(index: Path) -> tuple[dict[str, torch.Tensor], str]:
    """A `*.index.json` naming shards: all shards merged, and a sha256 over the shards' own hashes."""
    try:
        weight_map = json.loads(_read_json_text(index))["weight_map"]
        shards = sorted(set(weight_map.values()))
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise CheckpointError(f"{index}: unreadable shard index ({e})") from None
    sd: dict[str, torch.Tensor] = {}
    digest = hashlib.sha256()
    for name in shards:
        shard = index.parent / name
        if not shard.is_file():
            raise CheckpointError(f"{index}: names shard {name}, which is missing")
        sd.update(read_state_dict(shard))
        digest.update(sha256_file(shard).encode())
    return sd, digest.hexdigest()


def read_hf_folder(folder: Path, validate: ConfigCheck) -> tuple[dict[str, torch.Tensor], str, str]:
    """Check config.json with `validate`, then read the weights: (state dict, sha256, file description)."""
    config_path = folder / "config.json"
    if not config_path.is_file():
        raise CheckpointError(f"{folder}: a folder without config.json is not a Hugging Face model folder")
    try:
        config = json.loads(_read_json_text(config_path))
    except ValueError as e:
        raise CheckpointError(f"{config_path}: not valid JSON ({e})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{config_path}: not a model config (a JSON {type(config).__name__})")
    validate(config, str(config_path))
    for name in HF_WEIGHT_FILES:
        path = folder / name
        if path.is_file():
            return read_state_dict(path), sha256_file(path), str(path)
        index = folder / f"{name}.index.json"
        if index.is_file():
            sd, digest = _read_sharded(index)
            return sd, digest, str(index)
    raise CheckpointError(f"{folder}: has config.json but none of {', '.join(HF_WEIGHT_FILES)}")


def resolve_hub_cache(folder: Path) -> Path:
    """A hub cache root (`models--<org>--<name>`, holding `snapshots/<rev>/`) -> its one snapshot."""
    snapshots = folder / "snapshots"
    if (folder / "config.json").exists() or not snapshots.is_dir():
        return folder
    revisions = sorted(p for p in snapshots.iterdir() if (p / "config.json").is_file())
    if len(revisions) == 1:
        return revisions[0]
    if not revisions:
        raise CheckpointError(f"{folder}: a hub cache folder with no complete snapshot under snapshots/")
    raise CheckpointError(
        f"{folder}: holds {len(revisions)} snapshots ({', '.join(p.name[:12] for p in revisions)}); "
        "pass the one to use, snapshots/<revision>"
    )


def read_hf_checkpoint(path: str | Path, validate: ConfigCheck, model: str) -> tuple[dict[str, torch.Tensor], str, str]:
    """A folder (model folder or hub cache root) or a weights file -> (state dict as stored, sha256, source).

    `model` names the network in the "no such file" message; keys are returned unchanged.
    """
    path = Path(path)
    if path.is_dir():
        return read_hf_folder(resolve_hub_cache(path), validate)
    if path.is_file():
        return read_state_dict(path), sha256_file(path), str(path)
    if path.exists():
        raise CheckpointError(f"{path}: not a file or a folder (a device, FIFO or socket)")
    raise CheckpointError(f"{path}: no such {model} checkpoint file or folder")
