"""The H2O dataset facts a torch-free run needs: where a sequence's frames and camera are, what a split
lists, and the action challenge's submission file.

A sequence `subjectS/<scene>/<n>` keeps its egocentric frames in `cam4/rgb/%06d.png` and its camera in
`cam4/cam_intrinsics.txt`. Action splits (`action_*.txt`) list clips (`id path [action_label] start_act
end_act start_frame end_frame`); pose splits (`pose_*.txt`) list frames (`path/cam4/rgb/000000.png`).
The challenge file is `{"modality": "hand+obj", "<clip id>": action_label}`, as the SHARP authors'
test_h2o writes it (action_label = class + 1). `sharp_ref` (training, evaluation) uses these too.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from runtime.core.atomic import atomic_write_text

CAMERA = "cam4"
RGB_DIR = "rgb"
INTRINSICS_FILE = "cam_intrinsics.txt"
SUBMISSION_NAME = "action_labels.json"
SUBMISSION_MODALITY = "hand+obj"


class H2OSplitError(ValueError):
    """A split list that is neither an H2O action list nor a pose list; the message names the file and line."""


@dataclass
class H2OSplit:
    """One split list: its kind, the sequences it names in file order, and what it lists of each."""

    path: Path
    kind: str  # "action" or "pose"
    sequences: list[str] = field(default_factory=list)
    clips: dict[str, list[str]] = field(default_factory=dict)  # action: sequence -> clip ids
    labels: dict[str, int | None] = field(default_factory=dict)  # action: clip id -> action_label (None: hidden)
    frames: dict[str, int] = field(default_factory=dict)  # pose: sequence -> frames listed

    @property
    def labelled(self) -> bool:
        return bool(self.labels) and all(v is not None for v in self.labels.values())


def rgb_folder(root: Path, sequence: str) -> Path:
    return Path(root) / sequence / CAMERA / RGB_DIR


def intrinsics_file(root: Path, sequence: str) -> Path:
    return Path(root) / sequence / CAMERA / INTRINSICS_FILE


def read_split(path: str | Path) -> H2OSplit:
    """An action list (header `id path ...`) or a pose list (`.../cam4/rgb/NNNNNN.png` a line)."""
    from runtime.windows import SegmentsError, parse_segments

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise H2OSplitError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise H2OSplitError(f"{path}: cannot read ({getattr(e, 'strerror', None) or 'not text'})") from None
    rows = [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if not rows:
        raise H2OSplitError(f"{path}: the split list is empty")
    split = H2OSplit(path=path, kind="action" if rows[0][1].split()[0] == "id" else "pose")
    if split.kind == "action":
        try:
            segments = parse_segments(path, every_sequence=True)
        except SegmentsError as e:
            raise H2OSplitError(str(e)) from None
        if any(s.sequence is None or s.id is None for s in segments):
            raise H2OSplitError(f"{path}: not an H2O action list (header 'id path [action_label] start_act ...')")
        for s in segments:
            if s.sequence not in split.clips:
                split.sequences.append(s.sequence)
                split.clips[s.sequence] = []
            split.clips[s.sequence].append(s.id)
            split.labels[s.id] = s.label
        return split
    marker = f"/{CAMERA}/{RGB_DIR}/"
    for n, row in rows:
        sequence, found, frame = row.partition(marker)
        if not found or not sequence or "/" in frame or not frame.endswith(".png"):
            raise H2OSplitError(f"{path} line {n}: neither an action list (header 'id path ...') nor a pose list "
                                f"(lines like subject1/h1/0{marker}000000.png); got {row!r}")
        if sequence not in split.frames:
            split.sequences.append(sequence)
            split.frames[sequence] = 0
        split.frames[sequence] += 1
    return split


def write_submission(predictions: dict[int, int], path: Path) -> Path:
    """The H2O challenge file: {"modality": "hand+obj", "<id>": action_label (class + 1)}, atomically."""
    path = Path(path)
    if path.is_dir():
        path = path / SUBMISSION_NAME
    content = {"modality": SUBMISSION_MODALITY, **{str(k): int(v) + 1 for k, v in sorted(predictions.items())}}
    return atomic_write_text(path, json.dumps(content))
