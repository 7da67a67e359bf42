"""Training augmentations as the SHARP authors apply them, in numpy and OpenCV (no albumentations).

Pose frames (their albumentations ReplayCompose, reproduced step by step): with p 0.6 one of
{horizontal flip, vertical flip, both} -- a single mirror turns a left hand into a right one, so the
two hands' labels are swapped, while both flips (a 180 degree rotation) keep them; then one of
{resize (weight 1), random resized crop (weight 0.5), rotation +-30 deg then random resized crop
(weight 1)} to the network size. Crops use scale (0.7, 1) and aspect 1 with albumentations' fallback to
a centred crop, which on a 16:9 frame is always taken (a 0.7-area square does not fit): the authors'
"random crop" is a centre square crop on H2O, kept here as it is. Blur is listed in the paper but not
applied by the public code (d4ad0ac); it is an option (`blur_p`). The masking threshold is drawn per
sample from {0, 120} (0 = unmasked) by the dataset.

Action clips (their H2O_actions): with p 0.2 one of {left hand, right hand, object box, object label}
is zeroed for the whole clip; otherwise with p 0.5 the 2D points and box corners are rotated by an
integer angle in [-45, 45] deg about the frame centre. Unlike theirs, all-zero (absent) hands and boxes
stay zero instead of being rotated to arbitrary points.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from runtime.core.facts import FRAME_VECTOR_LAYOUT, JOINTS_PER_HAND

# --- hands -----------------------------------------------------------------------------------------


def swap_hands(joints: np.ndarray) -> np.ndarray:
    """(42,...) -> the same with joints 0..20 and 21..41 exchanged (also works on (2,) presence flags)."""
    a = np.asarray(joints)
    if a.shape[0] == 2:
        return a[::-1].copy()
    return np.concatenate([a[JOINTS_PER_HAND:], a[:JOINTS_PER_HAND]])


# --- pose frames -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseAugmentation:
    """Probabilities and ranges of the pose augmentations (defaults: the authors' training recipe)."""

    flip_p: float = 0.6
    rotate_limit: float = 30.0
    crop_scale: tuple[float, float] = (0.7, 1.0)
    crop_ratio: tuple[float, float] = (1.0, 1.0)
    geometry_weights: tuple[float, float, float] = (1.0, 0.5, 1.0)  # resize, crop, rotate + crop
    blur_p: float = 0.0
    blur_sigma: tuple[float, float] = (0.5, 2.0)


@dataclass
class PoseSample:
    """An image and its hands: uv (42,2) pixels of `image`, present (2,), z mm (42,), xyz mm (42,3)."""

    image: np.ndarray
    uv: np.ndarray
    present: np.ndarray
    z: np.ndarray
    xyz: np.ndarray


def hflip(s: PoseSample) -> PoseSample:
    w = s.image.shape[1]
    uv = s.uv.copy()
    uv[:, 0] = (w - 1) - uv[:, 0]
    return PoseSample(np.ascontiguousarray(s.image[:, ::-1]), uv, s.present, s.z, s.xyz)


def vflip(s: PoseSample) -> PoseSample:
    h = s.image.shape[0]
    uv = s.uv.copy()
    uv[:, 1] = (h - 1) - uv[:, 1]
    return PoseSample(np.ascontiguousarray(s.image[::-1]), uv, s.present, s.z, s.xyz)


def mirror_labels(s: PoseSample) -> PoseSample:
    """After a single mirror: the left hand is now the right one (uv, flags, z and xyz all swap)."""
    return PoseSample(s.image, swap_hands(s.uv), swap_hands(s.present), swap_hands(s.z), swap_hands(s.xyz))


def rotate(s: PoseSample, angle_deg: float) -> PoseSample:
    """Rotate about the image centre (counter-clockwise for positive angles), nearest, reflected border."""
    h, w = s.image.shape[:2]
    m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), angle_deg, 1.0)
    image = cv2.warpAffine(s.image, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT_101)
    uv = s.uv @ m[:, :2].T + m[:, 2]
    return PoseSample(image, uv, s.present, s.z, s.xyz)


def crop(s: PoseSample, x0: int, y0: int, w: int, h: int) -> PoseSample:
    uv = s.uv - np.array([x0, y0], np.float64)
    return PoseSample(s.image[y0:y0 + h, x0:x0 + w], uv, s.present, s.z, s.xyz)


def resize(s: PoseSample, size: int, interpolation: int = cv2.INTER_LINEAR) -> PoseSample:
    """Squash to size x size; points scale by size/W, size/H (albumentations' keypoint rule)."""
    h, w = s.image.shape[:2]
    image = cv2.resize(s.image, (size, size), interpolation=interpolation)
    uv = s.uv * np.array([size / w, size / h])
    return PoseSample(image, uv, s.present, s.z, s.xyz)


def random_resized_crop_box(h: int, w: int, rng: np.random.Generator, scale: tuple[float, float],
                            ratio: tuple[float, float]) -> tuple[int, int, int, int]:
    """(x0, y0, cw, ch) as albumentations' RandomResizedCrop picks it: 10 tries, then a centred crop."""
    area = h * w
    log_ratio = (np.log(ratio[0]), np.log(ratio[1]))
    for _ in range(10):
        target = rng.uniform(*scale) * area
        aspect = float(np.exp(rng.uniform(*log_ratio)))
        cw, ch = int(round(np.sqrt(target * aspect))), int(round(np.sqrt(target / aspect)))
        if 0 < cw <= w and 0 < ch <= h:
            return int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1)), cw, ch
    in_ratio = w / h
    if in_ratio < min(ratio):
        cw, ch = w, int(round(w / min(ratio)))
    elif in_ratio > max(ratio):
        ch, cw = h, int(round(h * max(ratio)))
    else:
        cw, ch = w, h
    return (w - cw) // 2, (h - ch) // 2, cw, ch


def blur(s: PoseSample, sigma: float) -> PoseSample:
    return PoseSample(cv2.GaussianBlur(s.image, (0, 0), sigma), s.uv, s.present, s.z, s.xyz)


def augment_pose(s: PoseSample, size: int, rng: np.random.Generator,
                 cfg: PoseAugmentation = PoseAugmentation()) -> tuple[PoseSample, bool]:
    """One training draw; returns the sample at size x size and whether the hands were swapped."""
    swapped = False
    if rng.random() < cfg.flip_p:
        kind = int(rng.integers(0, 3))  # 0: horizontal, 1: vertical, 2: both
        if kind in (0, 2):
            s = hflip(s)
        if kind in (1, 2):
            s = vflip(s)
        if kind != 2:
            s, swapped = mirror_labels(s), True
    weights = np.asarray(cfg.geometry_weights, np.float64)
    choice = int(rng.choice(3, p=weights / weights.sum()))
    if choice == 0:
        s = resize(s, size)
    else:
        if choice == 2:
            s = rotate(s, float(rng.uniform(-cfg.rotate_limit, cfg.rotate_limit)))
        h, w = s.image.shape[:2]
        s = crop(s, *random_resized_crop_box(h, w, rng, cfg.crop_scale, cfg.crop_ratio))
        s = resize(s, size, cv2.INTER_NEAREST)
    if cfg.blur_p > 0 and rng.random() < cfg.blur_p:
        s = blur(s, float(rng.uniform(*cfg.blur_sigma)))
    return s, swapped


# --- action clips ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActionAugmentation:
    """The authors' ar_train.yaml: vanishing p 0.2 over 4 blocks, else rotation with p 0.5 up to 45 deg."""

    vanish_p: float = 0.2
    rotate_p: float = 0.5
    rotate_limit: int = 45


VANISH_BLOCKS: tuple[tuple[int, int], ...] = (
    FRAME_VECTOR_LAYOUT["left_hand"], FRAME_VECTOR_LAYOUT["right_hand"],
    FRAME_VECTOR_LAYOUT["object_box"], FRAME_VECTOR_LAYOUT["object_label"],
)


def vanish(frames: np.ndarray, block: int) -> np.ndarray:
    """Zero one of {0: left hand, 1: right hand, 2: object box, 3: object label} in every frame."""
    out = frames.copy()
    s, e = VANISH_BLOCKS[block]
    out[:, s:e] = 0
    return out


def rotate_clip(frames: np.ndarray, angle_deg: float, frame_size: tuple[float, float]) -> np.ndarray:
    """Rotate every hand joint (u, v) and box corner about the frame centre, in pixels; z and label untouched.

    Positive angles turn +x towards +y (the authors' matrix [[c, -s], [s, c]] in image coordinates).
    All-zero hand blocks and boxes (absent) stay zero.
    """
    w, h = frame_size
    t = np.radians(angle_deg)
    c, s_ = np.cos(t), np.sin(t)
    out = frames.astype(np.float32, copy=True)

    def turn(xy: np.ndarray) -> np.ndarray:  # (...,2) normalised
        x, y = xy[..., 0] * w - w / 2, xy[..., 1] * h - h / 2
        return np.stack([(x * c - y * s_ + w / 2) / w, (x * s_ + y * c + h / 2) / h], axis=-1)

    for key in ("left_hand", "right_hand"):
        a, b = FRAME_VECTOR_LAYOUT[key]
        block = out[:, a:b].reshape(len(out), JOINTS_PER_HAND, 3)
        live = np.abs(block).sum(axis=(1, 2)) > 0
        block[live, :, :2] = turn(block[live, :, :2])
        out[:, a:b] = block.reshape(len(out), -1)
    a, b = FRAME_VECTOR_LAYOUT["object_box"]
    box = out[:, a:b].reshape(len(out), 4, 2)
    live = np.abs(box).sum(axis=(1, 2)) > 0
    box[live] = turn(box[live])
    out[:, a:b] = box.reshape(len(out), -1)
    return out


def augment_clip(frames: np.ndarray, rng: np.random.Generator, frame_size: tuple[float, float],
                 cfg: ActionAugmentation = ActionAugmentation()) -> np.ndarray:
    """One training draw on a (20,135) clip: vanishing or (exclusively) rotation, as the authors do."""
    if rng.random() < cfg.vanish_p:
        return vanish(frames, int(rng.integers(0, len(VANISH_BLOCKS))))
    if rng.random() < cfg.rotate_p:
        return rotate_clip(frames, float(rng.integers(-cfg.rotate_limit, cfg.rotate_limit + 1)), frame_size)
    return frames
