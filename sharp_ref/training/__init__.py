"""Training and evaluation of SHARP's two networks, and the run plumbing both trainers share.

Shared here: seeding, the step learning-rate schedule, the two checkpoint files (the authors'
`checkpoint_best.pth`, a flat state dict that `sharp-export` loads, and `last.pth`, the resume state
holding only tensors and plain containers so it loads with `weights_only=True`), and the metrics log.
torch is imported inside the functions that need it, so the ONNX evaluation path runs without it.
"""

from __future__ import annotations

import json
import random
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

import numpy as np

from runtime.core.atomic import atomic_path, atomic_write_text  # noqa: F401 (re-exported for training modules)

BEST_NAME = "checkpoint_best.pth"
LAST_NAME = "last.pth"
METRICS_NAME = "metrics.jsonl"


class TrainingError(Exception):
    """A training or evaluation run cannot go on for a reason the user can fix; the message says which."""


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def start_run(threads: int | None, seed: int, device: str, out: str | Path) -> tuple["torch.device", Path]:
    """What every training does first: threads, seeds, device, the run folder."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    seed_everything(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return pick_device(device), out


def pick_device(name: str = "auto") -> "torch.device":
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise TrainingError(f"device {name!r} asked for, but torch sees no CUDA GPU")
    return torch.device(name)


def step_lr(base: float, epoch: int, milestones: Sequence[int], gamma: float) -> float:
    """MultiStepLR as a pure function: base * gamma ** (milestones reached); epochs count from 0."""
    return base * gamma ** sum(1 for m in milestones if epoch >= m)


def set_lr(optimizer: "torch.optim.Optimizer", lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def atomic_save(obj: Any, path: str | Path) -> Path:
    """torch.save to a temporary name in the same folder, then rename: a crash never leaves half a file."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def save_best(model: "torch.nn.Module", out: Path) -> Path:
    """The authors' format: torch.save(model.state_dict()), CPU tensors."""
    return atomic_save({k: v.detach().cpu() for k, v in model.state_dict().items()}, out / BEST_NAME)


def save_last(out: Path, model: "torch.nn.Module", optimizer: "torch.optim.Optimizer", epoch: int, best: float,
              extra: dict[str, Any] | None = None) -> Path:
    import torch

    state = {
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "epoch": epoch,
        "best": best,
        "torch_rng": torch.get_rng_state(),
        **(extra or {}),
    }
    return atomic_save(state, out / LAST_NAME)


def load_last(out: Path) -> dict[str, Any] | None:
    """The resume state, or None when the run folder has none; refuses anything that is not plain data."""
    import torch

    from sharp_ref.checkpoints import CheckpointError

    path = out / LAST_NAME
    if not path.exists():
        return None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupt, truncated or code-carrying pickles all land here
        raise CheckpointError(f"{path}: cannot resume from this file ({str(e).splitlines()[0]})") from None
    if not isinstance(state, dict) or not {"model", "optimizer", "epoch"} <= set(state):
        raise CheckpointError(f"{path}: not a resume file written by sharp-train")
    return state


def restore(state: dict[str, Any], model: "torch.nn.Module", optimizer: "torch.optim.Optimizer") -> None:
    import torch

    from sharp_ref.checkpoints import CheckpointError, load_into

    load_into(model, state["model"], str(LAST_NAME))
    try:
        optimizer.load_state_dict(state["optimizer"])
    except (ValueError, KeyError) as e:
        raise CheckpointError(f"{LAST_NAME}: optimizer state does not fit this model ({e})") from None
    if isinstance(state.get("torch_rng"), torch.Tensor):
        torch.set_rng_state(state["torch_rng"])


class MetricsLog:
    """One JSON object a line (epoch metrics), appended so a resumed run continues the same file."""

    def __init__(self, path: Path, truncate_after_epoch: int | None = None) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        if truncate_after_epoch is not None and path.exists():
            keep = [line for line in path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("epoch", -1) <= truncate_after_epoch]
            atomic_write_text(path, "".join(k + "\n" for k in keep))
        elif truncate_after_epoch is None:
            path.write_text("")

    def write(self, record: dict[str, Any]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def progress(total: int | None, enabled: bool = True):
    """The project's stderr progress bar (runtime.progress)."""
    from runtime.progress import Progress

    return Progress(total, enabled=enabled)
