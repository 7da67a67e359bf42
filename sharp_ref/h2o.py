"""The H2O dataset on disk: split lists, per-frame annotation files, intrinsics and projection (numpy only).

Layout of one sequence folder `subjectS/<scene>/<n>/cam4/` (see the H2O README): `rgb/%06d.png` 1280x720,
`depth/%06d.png` 16-bit mm, `hand_pose/%06d.txt` (128 numbers: left [valid, 21 x xyz], right the same,
metres), `obj_pose/%06d.txt` (64 numbers: class id, 21 x xyz metres), `cam_intrinsics.txt`
(`fx fy cx cy width height`). SHARP adds its pseudo-depth cache `depth_est_low/%06d.png` (uint8, 384x384).

Everything a loader reads goes through here so a malformed file fails with its path in the message.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from runtime.core.facts import FRAME_VECTOR_LENGTH, H2O_INTRINSICS, JOINTS_PER_HAND, NUM_JOINTS
from runtime.core.frame_vector import frame_vector
from runtime.core.intrinsics import Intrinsics, IntrinsicsError
from runtime.h2o import CAMERA, INTRINSICS_FILE, RGB_DIR  # the layout's names, shared with the runtime

DEPTH_DIR = "depth"
HAND_POSE_DIR = "hand_pose"
OBJ_POSE_DIR = "obj_pose"
ACTION_LABEL_DIR = "action_label"
DEPTH_CACHE_DIR = "depth_est_low"  # the authors' name for the cached DPT-Hybrid uint8 maps
DETECTOR_DIR = "obj_pose_ownmodel"  # YOLOv7 --save-txt files, one a frame (the authors' name)
PRED_POSE_DIR = "hand_pose_3d_own"  # cached network poses: 42 x (u px, v px, z mm) a frame
HAND_POSE_VALUES = 2 * (1 + 3 * JOINTS_PER_HAND)  # 128
OBJ_POSE_VALUES = 1 + 3 * 21  # 64
SPLITS = ("train", "val", "test")
ACTION_HEADER = ("id", "path", "action_label", "start_act", "end_act", "start_frame", "end_frame")


class H2OError(ValueError):
    """The dataset folder or one of its files does not have the H2O layout; the message names the file."""


# --- files -----------------------------------------------------------------------------------------
def _numbers(path: Path, expected: int) -> np.ndarray:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise H2OError(f"{path}: missing annotation file") from None
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise H2OError(f"{path}: not a list of numbers") from None
    if values.size != expected:
        raise H2OError(f"{path}: expected {expected} numbers, found {values.size}")
    return values


def read_hand_pose(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """hand_pose txt -> (xyz (42,3) metres, camera space; present (2,) bool for left, right)."""
    v = _numbers(Path(path), HAND_POSE_VALUES)
    half = HAND_POSE_VALUES // 2
    left, right = v[:half], v[half:]
    xyz = np.concatenate([left[1:].reshape(JOINTS_PER_HAND, 3), right[1:].reshape(JOINTS_PER_HAND, 3)])
    return xyz, np.array([left[0] != 0, right[0] != 0])


def read_obj_pose(path: str | Path) -> tuple[int, np.ndarray]:
    """obj_pose txt -> (H2O object id, 0 = none; 21 points (centre, 8 corners, 12 edge midpoints) metres)."""
    v = _numbers(Path(path), OBJ_POSE_VALUES)
    return int(round(v[0])), v[1:].reshape(21, 3)


def read_pred_pose(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Cached network pose txt (42 x u v z: pixels, mm; the authors' kpts25d files) -> (uv (42,2), z_mm (42,))."""
    v = _numbers(Path(path), NUM_JOINTS * 3).reshape(NUM_JOINTS, 3)
    return v[:, :2], v[:, 2]


def read_yolo_labels(path: str | Path, frame_size: tuple[int, int]) -> tuple[np.ndarray | None, int | None]:
    """YOLOv7 `--save-txt` lines `cls cx cy w h` (normalised) -> (box xyxy px, H2O object id) the authors' way.

    Per class the first line is kept; going through classes in order of first appearance the last one
    wins; object id = cls + 1. No file or no line gives (None, None): the caller keeps the GT label.
    """
    path = Path(path)
    if not path.exists():
        return None, None
    first: dict[int, list[float]] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        words = line.split()
        if not words:
            continue
        try:
            cls, cx, cy, w, h = int(float(words[0])), *(float(x) for x in words[1:5])
        except (ValueError, TypeError):
            raise H2OError(f"{path}:{n}: expected `cls cx cy w h`, got {line!r}") from None
        first.setdefault(cls, [cx, cy, w, h])
    if not first:
        return None, None
    cls, (cx, cy, w, h) = list(first.items())[-1]
    fw, fh = frame_size
    box = np.array([(cx - w / 2) * fw, (cy - h / 2) * fh, (cx + w / 2) * fw, (cy + h / 2) * fh])
    return box, cls + 1


def frame_name(index: int, suffix: str) -> str:
    return f"{index:06d}{suffix}"


def read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise H2OError(f"{path}: missing or unreadable frame")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth_cache(path: Path) -> np.ndarray:
    q = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if q is None:
        raise H2OError(f"{path}: missing pseudo-depth; run `sharp-depth-cache` on the dataset first")
    if q.dtype != np.uint8 or q.ndim != 2:
        raise H2OError(f"{path}: expected an 8-bit single-channel depth PNG, got {q.dtype} {q.shape}")
    return q


# --- camera ----------------------------------------------------------------------------------------
def authors_intrinsics() -> Intrinsics:
    """The cam4 intrinsics the SHARP authors hard-code (1280x720)."""
    return Intrinsics(**H2O_INTRINSICS)


def sequence_intrinsics(cam_dir: str | Path) -> Intrinsics:
    """The sequence's `cam_intrinsics.txt` when present, else the authors' cam4 constants."""
    path = Path(cam_dir) / INTRINSICS_FILE
    if not path.exists():
        return authors_intrinsics()
    try:
        return Intrinsics.from_h2o_txt(path)
    except IntrinsicsError as e:
        raise H2OError(str(e)) from None


def project(xyz: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-space points (...,3) -> pixels (...,2): uv = (K xyz)[:2] / (K xyz)[2] (what the authors do)."""
    p = np.asarray(xyz, np.float64) @ np.asarray(K, np.float64).T
    z = p[..., 2:3]
    safe = np.where(np.abs(z) < 1e-12, 1.0, z)
    return p[..., :2] / safe


def object_box(points_xyz: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Box (xmin, ymin, xmax, ymax) px around the 21 projected object points (the authors' GT box)."""
    uv = project(points_xyz, K)
    return np.concatenate([uv.min(axis=0), uv.max(axis=0)])


# --- split lists -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseFrame:
    """One egocentric frame of a pose split: `rgb` is relative to the dataset root."""

    rgb: str

    @property
    def cam_dir(self) -> Path:
        return Path(self.rgb).parent.parent

    @property
    def index(self) -> int:
        return int(Path(self.rgb).stem)

    def sibling(self, folder: str, suffix: str) -> Path:
        """The same frame's file in another cam4 folder (hand_pose/....txt, depth_est_low/....png)."""
        return self.cam_dir / folder / frame_name(self.index, suffix)


@dataclass(frozen=True)
class ActionClip:
    """One row of an action split; frames start_act..end_act inclusive; label None on the hidden test split."""

    id: int
    path: str
    label: int | None
    start_act: int
    end_act: int
    start_frame: int
    end_frame: int

    @property
    def cam_dir(self) -> Path:
        return Path(self.path) / CAMERA

    @property
    def frames(self) -> range:
        return range(self.start_act, self.end_act + 1)


def split_file(split_dir: str | Path, kind: str, split: str) -> Path:
    """`pose_train.txt` (as published) or `train_pose.txt` (as the authors' code names them)."""
    if split not in SPLITS:
        raise H2OError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    d = Path(split_dir)
    for name in (f"{kind}_{split}.txt", f"{split}_{kind}.txt"):
        if (d / name).is_file():
            return d / name
    raise H2OError(f"{d}: no {kind} split list for {split!r} (expected {kind}_{split}.txt)")


def read_pose_split(path: str | Path) -> list[PoseFrame]:
    path = Path(path)
    rows = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    bad = [r for r in rows[:1000] if not r.endswith(".png") or f"/{RGB_DIR}/" not in f"/{r}"]
    if bad:
        raise H2OError(f"{path}: not a pose split list (line like {bad[0]!r}; expected .../cam4/rgb/000000.png)")
    return [PoseFrame(r) for r in rows]


def read_action_split(path: str | Path) -> list[ActionClip]:
    """Parse `id path [action_label] start_act end_act start_frame end_frame` with its header line."""
    path = Path(path)
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if not lines:
        raise H2OError(f"{path}: empty action split list")
    header = tuple(lines[0])
    labelled = header == ACTION_HEADER
    if not labelled and header != tuple(h for h in ACTION_HEADER if h != "action_label"):
        raise H2OError(f"{path}: unexpected header {' '.join(header)!r}; expected {' '.join(ACTION_HEADER)!r}")
    clips = []
    for n, words in enumerate(lines[1:], 2):
        if len(words) != len(header):
            raise H2OError(f"{path}:{n}: expected {len(header)} fields, found {len(words)}")
        try:
            f = dict(zip(header, words))
            clip = ActionClip(
                id=int(f["id"]), path=f["path"], label=int(f["action_label"]) if labelled else None,
                start_act=int(f["start_act"]), end_act=int(f["end_act"]),
                start_frame=int(f["start_frame"]), end_frame=int(f["end_frame"]),
            )
        except ValueError:
            raise H2OError(f"{path}:{n}: a field is not a whole number") from None
        if clip.end_act < clip.start_act:
            raise H2OError(f"{path}:{n}: end_act {clip.end_act} < start_act {clip.start_act}")
        clips.append(clip)
    return clips


def check_root(root: str | Path) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise H2OError(f"{root}: dataset folder not found")
    return root


# --- action clips as frame vectors ------------------------------------------------------------
POSE_SOURCES = ("gt", "pred")
OBJECT_SOURCES = ("gt", "detector")


def clip_vectors(root: Path, clip: ActionClip, pose_source: str = "gt", object_source: str = "gt",
                 pose_root: Path | None = None, pose_folder: str = PRED_POSE_DIR,
                 detector_folder: str = DETECTOR_DIR) -> np.ndarray:
    """Every frame of a clip (start_act..end_act) as the authors' 135-number vector -> (T,135) float32.

    pose_source gt: GT joints projected with K, z in metres, unannotated hands zeroed; pred: cached network
    poses (u, v px, z mm) from `pose_root/<path>/cam4/<pose_folder>/`, not zeroed (as their files are).
    object_source gt: box around the 21 projected object points, label = obj_pose id; detector: YOLO
    txt files in `cam4/<detector_folder>/`, the GT label kept when a frame has no detection.
    """
    cam_dir = root / clip.cam_dir
    cam = sequence_intrinsics(cam_dir)
    K, size = cam.matrix(), (cam.width, cam.height)
    pred_dir = (pose_root or root) / clip.cam_dir / pose_folder
    out = np.zeros((len(clip.frames), FRAME_VECTOR_LENGTH), np.float32)
    for row, f in enumerate(clip.frames):
        if pose_source == "gt":
            xyz, present = read_hand_pose(cam_dir / HAND_POSE_DIR / frame_name(f, ".txt"))
            uv, z_mm = project(xyz, K), xyz[:, 2] * 1000.0
            absent = np.repeat(~present, JOINTS_PER_HAND)
            uv[absent], z_mm[absent] = 0.0, 0.0
        elif pose_source == "pred":
            uv, z_mm = read_pred_pose(pred_dir / frame_name(f, ".txt"))
            present = None
        else:
            raise ValueError(f"unknown pose source {pose_source!r}; choose from {', '.join(POSE_SOURCES)}")
        obj_id, points = read_obj_pose(cam_dir / OBJ_POSE_DIR / frame_name(f, ".txt"))
        box = object_box(points, K) if obj_id != 0 else None
        if object_source == "detector":
            det_box, det_id = read_yolo_labels(cam_dir / detector_folder / frame_name(f, ".txt"), size)
            box, obj_id = det_box, obj_id if det_id is None else det_id
        elif object_source != "gt":
            raise ValueError(f"unknown object source {object_source!r}; choose from {', '.join(OBJECT_SOURCES)}")
        out[row] = frame_vector(uv, z_mm, size, box, obj_id, present=present, zero_absent=present is not None)
    return out
