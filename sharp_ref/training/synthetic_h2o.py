"""A tiny synthetic dataset in the exact H2O layout, for tests and for trying the training commands.

Pose sequences are rendered at 1280x720: a textured far background (1.5 m), a box object (0.5-0.7 m) and
two stick-figure hands (0.35-0.6 m) drawn from 21-joint skeletons. The left hand is the mirror image of
the right one, so handedness is visible in the picture (finger colours run in opposite orders) and a
flipped image really shows the other hand. Each frame gets the GT annotation files, the 16-bit depth in
mm, and the SHARP pseudo-depth cache (uint8 inverse depth, 384x384) in `depth_est_low/`.

Action sequences hold separable clips "grab <object>": the class sets the object (as in H2O, where
the object is the strongest cue) and which hand moves towards or away from the camera. They are written as
annotation files only (no rgb) unless `render_actions=True`, to keep test set-up fast.

`python -m sharp_ref.training.synthetic_h2o DIR` (or `sharp-train synth-data DIR`) writes one.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from runtime.core.facts import DEPTH_INPUT_SIZE, H2O_FRAME_SIZE, H2O_INTRINSICS
from sharp_ref import h2o
from sharp_ref.masking import quantise_depth

W, H = H2O_FRAME_SIZE
BACKGROUND_MM = 1500.0
FINGER_COLOURS = ((230, 60, 60), (240, 200, 40), (60, 200, 60), (50, 120, 240), (200, 60, 220))  # thumb..little
PALM_COLOUR = (225, 180, 150)
ACTION_LABELS = (1, 2, 3, 4)  # grab book, espresso, lotion, spray: object ids 1..4, one motion each
MOTIONS = ((1, -1.0), (1, 1.0), (0, -1.0), (0, 1.0))  # (moving hand, z direction): right nearer, right away, left ...


def intrinsics_matrix() -> np.ndarray:
    i = H2O_INTRINSICS
    return np.array([[i["fx"], 0, i["cx"]], [0, i["fy"], i["cy"]], [0, 0, 1]], np.float64)


# --- hands -----------------------------------------------------------------------------------------
def right_hand_skeleton() -> np.ndarray:
    """(21,3) mm in hand coordinates: wrist at 0, fingers towards -y, thumb on the -x side (H2O joint order)."""
    bases = ((-30.0, -25.0), (-22.0, -80.0), (-7.0, -85.0), (8.0, -82.0), (22.0, -75.0))
    dirs = ((-0.6, -0.8), (-0.1, -1.0), (0.0, -1.0), (0.1, -1.0), (0.25, -1.0))
    lengths = ((30.0, 25.0, 20.0), (35.0, 25.0, 20.0), (38.0, 28.0, 20.0), (35.0, 25.0, 18.0), (28.0, 20.0, 16.0))
    pts = [np.zeros(3)]
    for (bx, by), (dx, dy), segs in zip(bases, dirs, lengths):
        d = np.array([dx, dy, 0.0]) / np.hypot(dx, dy)
        p = np.array([bx, by, 0.0])
        pts.append(p.copy())
        for s in segs:
            p = p + d * s + np.array([0.0, 0.0, -3.0])  # fingertips slightly towards the camera
            pts.append(p.copy())
    return np.array(pts)


def place_hand(skeleton: np.ndarray, centre_mm: np.ndarray, angle_deg: float, mirror: bool) -> np.ndarray:
    """Hand coordinates -> camera space (mm): optional mirror (left hand), in-plane rotation, translation."""
    s = skeleton.copy()
    if mirror:
        s[:, 0] = -s[:, 0]
    t = np.radians(angle_deg)
    r = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    return s @ r.T + centre_mm


def box_points(centre_mm: np.ndarray, size_mm: np.ndarray) -> np.ndarray:
    """H2O's 21 object points: centre, 8 corners, 12 edge midpoints (mm)."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    corners = centre_mm + signs * size_mm / 2
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.abs(signs[a] - signs[b]).sum() == 2]
    mids = [(corners[a] + corners[b]) / 2 for a, b in edges]
    return np.vstack([centre_mm, corners, mids])


@dataclass
class FrameState:
    hands: np.ndarray  # (42,3) mm, zeros for an absent hand
    present: np.ndarray  # (2,) bool
    object_id: int
    object_points: np.ndarray  # (21,3) mm
    action: int = 0


def random_frame(rng: np.random.Generator) -> FrameState:
    present = rng.random(2) < 0.85
    if not present.any():
        present[rng.integers(0, 2)] = True
    skel = right_hand_skeleton()
    hands = np.zeros((42, 3))
    for hand, mirror in ((0, True), (1, False)):
        if present[hand]:
            x = rng.uniform(-170, -40) if hand == 0 else rng.uniform(40, 170)
            centre = np.array([x, rng.uniform(-20, 110), rng.uniform(350, 600)])
            hands[hand * 21:(hand + 1) * 21] = place_hand(skel, centre, rng.uniform(-35, 35), mirror)
    obj_centre = np.array([rng.uniform(-200, 200), rng.uniform(-100, 100), rng.uniform(550, 750)])
    return FrameState(hands, present, int(rng.integers(1, 9)), box_points(obj_centre, rng.uniform(60, 140, 3)))


# --- rendering -------------------------------------------------------------------------------------
def background(rng: np.random.Generator) -> np.ndarray:
    low = rng.uniform(40, 200, (6, 10, 3)).astype(np.float32)
    img = np.clip(cv2.resize(low, (W, H), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)
    for _ in range(12):  # far clutter: distractor shapes, masked away by the pseudo-depth like real background
        centre = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.circle(img, centre, int(rng.integers(10, 60)), colour, int(rng.choice([-1, 4])), cv2.LINE_AA)
    return img


def render(state: FrameState, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8 (720,1280,3), depth uint16 mm (720,1280)), painted far to near."""
    K = intrinsics_matrix()
    image = background(rng)
    depth = np.full((H, W), BACKGROUND_MM, np.float32)
    layers = [("object", float(state.object_points[0, 2]), None)]
    for hand in range(2):
        if state.present[hand]:
            j = state.hands[hand * 21:(hand + 1) * 21]
            layers.append(("hand", float(j[:, 2].mean()), j))
    for kind, z, joints in sorted(layers, key=lambda t: -t[1]):
        if kind == "object":
            uv = h2o.project(state.object_points[1:9], K)
            hull = cv2.convexHull(np.round(uv).astype(np.int32))
            colour = tuple(int(c) for c in rng.uniform(60, 160, 3))
            cv2.fillConvexPoly(image, hull, colour)
            cv2.fillConvexPoly(depth, hull, z)
            continue
        uv = np.round(h2o.project(joints, K)).astype(np.int32)
        width = max(3, int(round(14.0 * K[0, 0] / z)))
        palm = cv2.convexHull(uv[[0, 1, 5, 9, 13, 17]])
        cv2.fillConvexPoly(image, palm, PALM_COLOUR)
        cv2.fillConvexPoly(depth, palm, z)
        for f, colour in enumerate(FINGER_COLOURS):
            chain = [0] + list(range(1 + 4 * f, 5 + 4 * f))
            for a, b in zip(chain[:-1], chain[1:]):
                cv2.line(image, tuple(uv[a]), tuple(uv[b]), colour, width, cv2.LINE_AA)
                cv2.line(depth, tuple(uv[a]), tuple(uv[b]), z, width)
        for p in uv:
            cv2.circle(image, tuple(p), max(2, width // 2), (250, 250, 250), -1, cv2.LINE_AA)
    return image, np.clip(depth, 0, 65535).astype(np.uint16)


def pseudo_depth(depth_mm: np.ndarray) -> np.ndarray:
    """The cache PNG a DPT-Hybrid run would leave: uint8 inverse depth at 384x384 (quantise_depth)."""
    small = cv2.resize(depth_mm.astype(np.float32), (DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE),
                       interpolation=cv2.INTER_NEAREST)
    return quantise_depth(1000.0 / np.maximum(small, 1.0))


# --- files -----------------------------------------------------------------------------------------
def hand_pose_text(state: FrameState) -> str:
    values = []
    for hand in range(2):
        values.append(1.0 if state.present[hand] else 0.0)
        values.extend((state.hands[hand * 21:(hand + 1) * 21] / 1000.0).reshape(-1))
    return " ".join(f"{v:.6f}" for v in values) + "\n"


def obj_pose_text(state: FrameState) -> str:
    values = [float(state.object_id), *(state.object_points / 1000.0).reshape(-1)]
    return " ".join(f"{v:.6f}" for v in values) + "\n"


def write_frame(cam: Path, index: int, state: FrameState, rng: np.random.Generator, render_rgb: bool) -> None:
    (cam / h2o.HAND_POSE_DIR / h2o.frame_name(index, ".txt")).write_text(hand_pose_text(state))
    (cam / h2o.OBJ_POSE_DIR / h2o.frame_name(index, ".txt")).write_text(obj_pose_text(state))
    (cam / h2o.ACTION_LABEL_DIR / h2o.frame_name(index, ".txt")).write_text(f"{state.action}\n")
    if render_rgb:
        image, depth = render(state, rng)
        cv2.imwrite(str(cam / h2o.RGB_DIR / h2o.frame_name(index, ".png")), cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])
        cv2.imwrite(str(cam / h2o.DEPTH_DIR / h2o.frame_name(index, ".png")), depth, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        cv2.imwrite(str(cam / h2o.DEPTH_CACHE_DIR / h2o.frame_name(index, ".png")), pseudo_depth(depth))


def make_sequence(root: Path, rel: str, render_rgb: bool) -> Path:
    cam = root / rel / h2o.CAMERA
    folders = [h2o.HAND_POSE_DIR, h2o.OBJ_POSE_DIR, h2o.ACTION_LABEL_DIR]
    if render_rgb:
        folders += [h2o.RGB_DIR, h2o.DEPTH_DIR, h2o.DEPTH_CACHE_DIR]
    for folder in folders:
        (cam / folder).mkdir(parents=True, exist_ok=True)
    i = H2O_INTRINSICS
    (cam / h2o.INTRINSICS_FILE).write_text(f"{i['fx']} {i['fy']} {i['cx']} {i['cy']} {i['width']} {i['height']}\n")
    return cam


def action_states(label_index: int, length: int, rng: np.random.Generator) -> list[FrameState]:
    """One clip: one hand moves ~150 mm towards or away from the camera (depth survives the in-plane
    rotation augmentation, so the classes stay separable); the other rests; random object."""
    hand, dz = MOTIONS[label_index]
    skel = right_hand_skeleton()
    centres = [np.array([rng.uniform(-170, -60), rng.uniform(0, 100), 0.0]),
               np.array([rng.uniform(60, 170), rng.uniform(0, 100), 0.0])]
    rest_z = rng.uniform(400, 500)
    start_z = 500.0 if dz < 0 else 400.0
    obj = box_points(np.array([rng.uniform(-150, 150), rng.uniform(-80, 80), 650.0]), np.array([80.0, 120, 80]))
    obj_id = ACTION_LABELS[label_index]  # grab <object>: H2O object id = label for labels 1..8
    angles = (rng.uniform(-20, 20), rng.uniform(-20, 20))
    states = []
    for t in range(length):
        frac = t / max(1, length - 1)
        joints = []
        for h, mirror in ((0, True), (1, False)):
            z = start_z + dz * 150.0 * frac if h == hand else rest_z
            centre = centres[h] + np.array([0.0, 0.0, z]) + rng.normal(0, 2.0, 3)
            joints.append(place_hand(skel, centre, angles[h], mirror))
        states.append(FrameState(np.vstack(joints), np.array([True, True]), obj_id, obj, ACTION_LABELS[label_index]))
    return states


@dataclass
class SyntheticLayout:
    root: Path
    pose_frames: dict[str, int]
    action_clips: dict[str, int]


def make_synthetic_h2o(root: str | Path, pose_frames: dict[str, int] | None = None,
                       clips_per_class: dict[str, int] | None = None, seed: int = 0,
                       render_actions: bool = False, frames_per_sequence: int = 12) -> SyntheticLayout:
    """Write the dataset and its six split lists (pose_*.txt, action_*.txt) into `root`."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    pose_frames = pose_frames or {"train": 24, "val": 8, "test": 4}
    clips_per_class = clips_per_class or {"train": 6, "val": 3, "test": 1}
    subject = {"train": 1, "val": 2, "test": 3}
    for split, count in pose_frames.items():
        rows = []
        for start in range(0, count, frames_per_sequence):
            rel = f"subject{subject[split]}/h1/{start // frames_per_sequence}"
            cam = make_sequence(root, rel, True)
            for i in range(min(frames_per_sequence, count - start)):
                write_frame(cam, i, random_frame(rng), rng, True)
                rows.append(f"{rel}/{h2o.CAMERA}/{h2o.RGB_DIR}/{h2o.frame_name(i, '.png')}")
        (root / f"pose_{split}.txt").write_text("\n".join(rows) + "\n")
    for split, per_class in clips_per_class.items():
        rel = f"subject{subject[split]}/k1/0"
        cam = make_sequence(root, rel, render_actions)
        lines, frame, clip_id = [], 0, 1
        order = [c for c in range(len(ACTION_LABELS)) for _ in range(per_class)]
        rng.shuffle(order)
        first = frame
        for c in order:
            length = int(rng.integers(16, 40))  # some shorter than 20: the floor(i*T/20) sampling rule
            gap = FrameState(np.zeros((42, 3)), np.array([False, False]), 0, np.zeros((21, 3)))
            for _ in range(3):
                write_frame(cam, frame, gap, rng, render_actions)
                frame += 1
            begin = frame
            for s in action_states(c, length, rng):
                write_frame(cam, frame, s, rng, render_actions)
                frame += 1
            label = f" {ACTION_LABELS[c]}" if split != "test" else ""
            lines.append((clip_id, rel, label, begin, frame - 1))
            clip_id += 1
        header = "id path action_label start_act end_act start_frame end_frame" if split != "test" \
            else "id path start_act end_act start_frame end_frame"
        body = [f"{i} {r}{lab} {a} {b} {first} {frame - 1}" for i, r, lab, a, b in lines]
        (root / f"action_{split}.txt").write_text("\n".join([header, *body]) + "\n")
    return SyntheticLayout(root, dict(pose_frames), {k: v * len(ACTION_LABELS) for k, v in clips_per_class.items()})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sharp-train synth-data", description="Write a tiny synthetic H2O-layout dataset.")
    p.add_argument("out", type=Path)
    p.add_argument("--train-frames", type=int, default=24)
    p.add_argument("--val-frames", type=int, default=8)
    p.add_argument("--test-frames", type=int, default=4)
    p.add_argument("--clips-per-class", type=int, default=6)
    p.add_argument("--render-actions", action="store_true", help="also render rgb for the action sequences")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    layout = make_synthetic_h2o(a.out, {"train": a.train_frames, "val": a.val_frames, "test": a.test_frames},
                                {"train": a.clips_per_class, "val": max(1, a.clips_per_class // 2), "test": 1},
                                seed=a.seed, render_actions=a.render_actions)
    print(f"synthetic H2O layout in {layout.root}: pose frames {layout.pose_frames}, action clips {layout.action_clips}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
