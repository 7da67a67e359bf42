"""Render the bundled sample: a short synthetic egocentric clip (sample.mp4) and its camera (cam.json).

Why synthetic: the README's main command must run on a fresh machine, and H2O's videos may not be
redistributed. The scene is drawn in 3D and projected with H2O cam4's intrinsics (the same numbers
written to cam.json), so the clip and its camera agree: two skin-coloured hands near the camera reach
over a dark table toward a box. Deterministic: the same script gives the same frames.

    python samples/make_sample.py            # writes samples/sample.mp4 and samples/cam.json
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import numpy as np

try:
    from runtime.core.facts import H2O_INTRINSICS
    from runtime.core.intrinsics import Intrinsics
except ImportError:  # run from a plain checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from runtime.core.facts import H2O_INTRINSICS
    from runtime.core.intrinsics import Intrinsics

FPS = 30
NUM_FRAMES = 32
SEED = 5
SKIN_BGR = (120, 152, 212)
SKIN_EDGE_BGR = (82, 108, 160)
# Camera: 0.45 m above the table, pitched 35 degrees down (head-mounted view).
CAMERA_HEIGHT_M = 0.45
CAMERA_PITCH_DEG = 35.0


def camera_from_table() -> tuple[np.ndarray, np.ndarray]:
    """R, t taking table coordinates (x right, y up, z forward; table at y=0) to camera coordinates (y down)."""
    a = np.deg2rad(CAMERA_PITCH_DEG)
    flip = np.diag([1.0, -1.0, 1.0])  # y up -> y down
    pitch = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    R = pitch @ flip
    t = -R @ np.array([0.0, CAMERA_HEIGHT_M, 0.0])
    return R, t


def project(K: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """Camera-space points (N, 3) to pixels (N, 2)."""
    uvw = pts_cam @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


def background(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Dark wall above the table's far edge, a darker wooden table below, gentle vignette and grain."""
    w, h = size
    R, t = camera_from_table()
    far_edge = project(K, (R @ np.array([[-2.0, 0, 1.4], [2.0, 0, 1.4]]).T).T + t)
    rng = np.random.default_rng(SEED)
    grain = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 6)
    grain = grain / (np.abs(grain).max() + 1e-6)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    edge_y = far_edge[0, 1] + (far_edge[1, 1] - far_edge[0, 1]) * xs / (w - 1)
    table = ys > edge_y
    img = np.empty((h, w, 3), np.float32)
    img[:] = (58, 52, 50)  # wall, BGR
    wood = np.array([38, 52, 72], np.float32) * (1 + 0.25 * np.sin(xs / 23.0 + 3 * grain))[..., None]
    img[table] = wood[table]
    img += 10 * grain[..., None]
    vignette = 1 - 0.35 * (((xs - w / 2) / (w / 2)) ** 2 + ((ys - h / 2) / (h / 2)) ** 2) / 2
    return np.clip(img * vignette[..., None], 0, 255).astype(np.uint8)


def draw_box(img: np.ndarray, K: np.ndarray, frame: int) -> None:
    """A lit cuboid standing on the table, faces drawn far to near with back faces culled."""
    R, t = camera_from_table()
    sx, sy, sz = 0.12, 0.17, 0.08
    corners = np.array([[x, y, z] for x in (-sx / 2, sx / 2) for y in (0, sy) for z in (-sz / 2, sz / 2)])
    yaw = np.deg2rad(25 + 0.2 * frame)
    Ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    world = corners @ Ry.T + np.array([0.06, 0.0, 0.62])
    cam = world @ R.T + t
    uv = project(K, cam)
    # Soft contact shadow: the footprint, pushed away from the light and blurred, darkens the table.
    base = world[[0, 1, 5, 4]]
    foot = base.mean(axis=0) + 1.25 * (base - base.mean(axis=0)) + np.array([0.04, 0.0, 0.05])
    mask = np.zeros(img.shape[:2], np.float32)
    cv2.fillConvexPoly(mask, np.round(project(K, foot @ R.T + t) * 16).astype(np.int32), 1.0, cv2.LINE_AA, shift=4)
    mask = cv2.GaussianBlur(mask, (0, 0), 12)[..., None]
    img[:] = (img * (1 - 0.55 * mask)).astype(np.uint8)
    faces = {  # corner indices (x, y, z bits: 4x + 2y + z) around each face; BGR colour
        "top": ([2, 3, 7, 6], (70, 150, 215)), "front": ([0, 2, 6, 4], (40, 105, 170)),
        "back": ([1, 5, 7, 3], (40, 100, 160)), "left": ([0, 1, 3, 2], (30, 80, 135)),
        "right": ([4, 6, 7, 5], (50, 120, 190)),
    }
    visible = []
    for idx, colour in faces.values():
        centre = cam[idx].mean(axis=0)
        outward = centre - cam.mean(axis=0)  # the box is convex
        if np.dot(outward, -centre) > 0:  # facing the camera (which sits at the origin)
            visible.append((centre[2], idx, colour))
    for _, idx, colour in sorted(visible, key=lambda v: -v[0]):
        poly = np.round(uv[idx] * 16).astype(np.int32)
        cv2.fillConvexPoly(img, poly, colour, cv2.LINE_AA, shift=4)
        cv2.polylines(img, [poly], True, (25, 55, 90), 2, cv2.LINE_AA, shift=4)


def hand_joints(side: str, frame: int) -> np.ndarray:
    """21 joints (wrist, then 4 per finger thumb..little) in camera metres for one hand at one frame."""
    s = frame / max(NUM_FRAMES - 1, 1)
    mirror = 1.0 if side == "right" else -1.0
    curl = 0.12 + (0.35 * s if side == "right" else 0.1 + 0.08 * np.sin(6 * s))
    # Hand frame: v along the fingers, n out of the back of the hand, u toward the thumb.
    v = np.array([-0.3 * mirror, -0.75, 0.6])
    v /= np.linalg.norm(v)
    n = np.cross(v, np.array([1.0, 0, 0]))
    n = -n / np.linalg.norm(n) if n[1] > 0 else n / np.linalg.norm(n)
    u = np.cross(n, v) * mirror
    if side == "right":  # reach toward the box
        wrist = np.array([0.17, 0.20, 0.34]) + s * np.array([-0.09, -0.06, 0.10])
    else:
        wrist = np.array([-0.17, 0.20, 0.36]) + 0.015 * np.array([np.sin(4 * s), np.cos(3 * s), 0])
    joints = [wrist]
    bases = [(0.026, 0.020), (0.030, 0.085), (0.010, 0.09), (-0.010, 0.085), (-0.030, 0.075)]  # (across, along)
    lengths = [(0.035, 0.030, 0.026), (0.040, 0.025, 0.020), (0.045, 0.028, 0.022), (0.042, 0.026, 0.021),
               (0.034, 0.020, 0.018)]
    for finger, ((a, b), segs) in enumerate(zip(bases, lengths)):
        p = wrist + a * u + b * v
        direction = (0.7 * u + 0.7 * v) if finger == 0 else v - 0.15 * (finger - 2) * u
        direction = direction / np.linalg.norm(direction)
        joints.append(p)
        for k, seg in enumerate(segs):
            bend = curl * (k + 1) * (0.4 if finger == 0 else 0.6)
            d = np.cos(bend) * direction - np.sin(bend) * n  # fingers curl away from the back of the hand
            p = p + seg * d
            joints.append(p)
    return np.array(joints)


def draw_hand(img: np.ndarray, K: np.ndarray, joints: np.ndarray) -> None:
    """Forearm, palm and capsule fingers, thickness from depth, each part with a darker rim."""
    f = K[0, 0]
    wrist, middle_base = joints[0], joints[9]
    elbow_way = wrist - 2.6 * (middle_base - wrist) + np.array([0.0, 0.05, 0.0])  # toward the image bottom
    pts = np.vstack([joints, elbow_way])
    uv = project(K, pts)

    def r_px(i: int, metres: float) -> int:
        return max(2, int(round(f * metres / pts[i, 2])))

    def capsule(a: int, b: int, metres: float) -> None:
        pa, pb = (tuple(int(c) for c in np.round(uv[i] * 16)) for i in (a, b))
        for colour, grow in ((SKIN_EDGE_BGR, 2), (SKIN_BGR, 0)):
            cv2.line(img, pa, pb, colour, 2 * r_px(b, metres) + 2 * grow, cv2.LINE_AA, shift=4)

    capsule(21, 0, 0.024)  # forearm
    hull = cv2.convexHull(np.round(uv[[0, 1, 5, 9, 13, 17]] * 16).astype(np.int32))
    for colour, grow in ((SKIN_EDGE_BGR, 2), (SKIN_BGR, 0)):
        cv2.fillConvexPoly(img, hull, colour, cv2.LINE_AA, shift=4)
        cv2.polylines(img, [hull], True, colour, 2 * r_px(0, 0.010) + 2 * grow, cv2.LINE_AA, shift=4)
    for finger in range(5):  # one finger at a time, so neighbours keep their outlines
        chain = [0 if finger == 0 else 1 + 4 * finger] + [2 + 4 * finger + k for k in range(3)]
        if finger == 0:
            chain = [1, 2, 3, 4]
        for a, b in zip(chain, chain[1:]):
            capsule(a, b, 0.0085 if finger else 0.0095)


def render(frame: int, K: np.ndarray, size: tuple[int, int], base: np.ndarray) -> np.ndarray:
    img = base.copy()
    draw_box(img, K, frame)
    for side in ("left", "right"):
        draw_hand(img, K, hand_joints(side, frame))
    return img


def write_sample(out_dir: Path, num_frames: int = NUM_FRAMES) -> tuple[Path, Path]:
    """Write sample.mp4 and cam.json into out_dir, each to a temporary name first."""
    cam = Intrinsics(**H2O_INTRINSICS)
    K, size = cam.matrix(), cam.size
    out_dir.mkdir(parents=True, exist_ok=True)
    video = out_dir / "sample.mp4"
    tmp = str(out_dir / f".sample.{os.getpid()}.mp4")  # the writer needs the .mp4 suffix to pick the container
    try:
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), FPS, size)
        if not writer.isOpened():
            raise RuntimeError("OpenCV cannot write mp4v video here (no FFmpeg backend?)")
        base = background(K, size)
        for i in range(num_frames):
            writer.write(render(i, K, size, base))
        writer.release()
        os.replace(tmp, video)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return video, cam.to_json(out_dir / "cam.json")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out-dir", type=Path, default=Path(__file__).resolve().parent,
                   help="folder for sample.mp4 and cam.json (default: this script's folder)")
    p.add_argument("--frames", type=int, default=NUM_FRAMES, help=f"number of frames (default {NUM_FRAMES})")
    args = p.parse_args(argv)
    video, cam = write_sample(args.out_dir, args.frames)
    print(f"wrote {video} ({video.stat().st_size / 1e6:.2f} MB, {args.frames} frames at {FPS} fps) and {cam}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
