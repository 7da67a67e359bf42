"""Frame vectors (135 numbers a frame) and the 20-frame clip sampling rule, torch-free.

Shared by the runtime, the reference pipeline and training, so the layout in `runtime.core.facts`
has exactly one implementation.
"""

from __future__ import annotations

import numpy as np

from runtime.core.facts import CLIP_LENGTH, FRAME_VECTOR_LAYOUT, FRAME_VECTOR_LENGTH, H2O_OBJECTS, JOINTS_PER_HAND

_L = FRAME_VECTOR_LAYOUT


def hand_block(uv: np.ndarray, z_mm: np.ndarray, frame_size: tuple[float, float]) -> np.ndarray:
    """21 joints -> 63 numbers, interleaved (u/W, v/H, z in metres)."""
    w, h = frame_size
    block = np.empty((JOINTS_PER_HAND, 3), np.float32)
    block[:, 0] = uv[:, 0] / w
    block[:, 1] = uv[:, 1] / h
    block[:, 2] = z_mm / 1000.0
    return block.reshape(-1)


def box_block(box_xyxy: np.ndarray | None, frame_size: tuple[float, float]) -> np.ndarray:
    """(xmin,ymin,xmax,ymax) px -> corners (xmin,ymin) (xmax,ymin) (xmin,ymax) (xmax,ymax) normalised; zeros if None."""
    if box_xyxy is None:
        return np.zeros(8, np.float32)
    w, h = frame_size
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    return np.array([x0 / w, y0 / h, x1 / w, y0 / h, x0 / w, y1 / h, x1 / w, y1 / h], np.float32)


def frame_vector(
    uv: np.ndarray,
    z_mm: np.ndarray,
    frame_size: tuple[float, float],
    box_xyxy: np.ndarray | None = None,
    object_id: int = 0,
    present: np.ndarray | None = None,
    zero_absent: bool = False,
) -> np.ndarray:
    """One frame's 135 numbers from 42 joints (uv pixels, z mm), the object box (px) and H2O object id.

    `zero_absent`: zero the 63 numbers of a hand whose `present` flag is False. The authors' own-pose
    path does not (their files hold the unzeroed 2.5D array), the ground-truth path does; both exist.
    """
    v = np.zeros(FRAME_VECTOR_LENGTH, np.float32)
    for hand, key in enumerate(("left_hand", "right_hand")):
        s, e = _L[key]
        j = slice(hand * JOINTS_PER_HAND, (hand + 1) * JOINTS_PER_HAND)
        if zero_absent and present is not None and not bool(present[hand]):
            continue
        v[s:e] = hand_block(np.asarray(uv)[j], np.asarray(z_mm)[j], frame_size)
    s, e = _L["object_box"]
    v[s:e] = box_block(box_xyxy, frame_size)
    v[_L["object_label"][0]] = float(object_id)
    return v


def sample_indices(length: int, n: int = CLIP_LENGTH, mode: str = "uniform",
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """Which of `length` frames a clip uses, as the authors choose them.

    uniform (inference): float32 linspace(0, T-1, n) truncated; random (training): a sorted sample
    without replacement; T < n: floor(i*T/n) in both modes.
    """
    if length <= 0:
        raise ValueError("a clip needs at least one frame")
    if length < n:
        return (np.arange(n) * length) // n
    if mode == "uniform":
        return np.linspace(0, length - 1, n, dtype=np.float32).astype(np.int64)
    if mode == "random":
        rng = rng or np.random.default_rng()
        return np.sort(rng.choice(length, n, replace=False)).astype(np.int64)
    raise ValueError(f"unknown sampling mode {mode!r} (uniform or random)")


def synthetic_clips(num_clips: int, seed: int = 0) -> np.ndarray:
    """(num_clips, CLIP_LENGTH, FRAME_VECTOR_LENGTH) seeded clips in the value ranges real frame vectors
    have, for calibrating or timing the action stage without pose outputs: joints drift smoothly over the
    clip (u/W, v/H in [0,1], z 0.2..0.6 m), one object box and one object label per clip."""
    rng = np.random.default_rng(seed)
    clips = np.zeros((num_clips, CLIP_LENGTH, FRAME_VECTOR_LENGTH), np.float32)
    hands = slice(0, FRAME_VECTOR_LAYOUT["right_hand"][1])
    box = slice(*FRAME_VECTOR_LAYOUT["object_box"])
    for clip in clips:
        start, end = rng.uniform(0.2, 0.8, (2, 2 * JOINTS_PER_HAND, 3))
        t = np.linspace(0, 1, CLIP_LENGTH)[:, None, None]
        joints = start + t * (end - start)
        joints[..., 2] = 0.2 + 0.4 * joints[..., 2]
        clip[:, hands] = joints.reshape(CLIP_LENGTH, -1)
        x0, y0 = rng.uniform(0.1, 0.6, 2)
        clip[:, box] = [x0, y0, x0 + 0.2, y0, x0, y0 + 0.2, x0 + 0.2, y0 + 0.2]
        clip[:, FRAME_VECTOR_LAYOUT["object_label"][0]] = rng.integers(1, len(H2O_OBJECTS))
    return clips
