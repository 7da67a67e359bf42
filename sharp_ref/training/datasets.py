"""Torch datasets over an H2O-layout folder: pose frames for EffHandEgoNet3D, 20-frame clips for the action model.

Randomness is drawn from a generator seeded by (seed, epoch, index), so a run is reproducible with any
number of DataLoader workers and a resumed run sees exactly the samples it would have seen.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from runtime.core.facts import (
    CLIP_LENGTH,
    DEFAULT_THRESHOLD_U8,
    HEATMAP_SIZE,
    IMAGENET_MEAN,
    IMAGENET_STD,
    JOINTS_PER_HAND,
    NUM_JOINTS,
    POSE_INPUT_SIZE,
)
from runtime.core.frame_vector import sample_indices
from sharp_ref import h2o
from sharp_ref.masking import authors_mask
from sharp_ref.training.augment import (
    ActionAugmentation,
    PoseAugmentation,
    PoseSample,
    augment_clip,
    augment_pose,
    resize,
)

TRAIN_THRESHOLDS = (0, DEFAULT_THRESHOLD_U8)  # drawn per sample; 0 = unmasked
EVAL_THRESHOLDS = (DEFAULT_THRESHOLD_U8,)
HEATMAP_SIGMA = 3.0  # at 128x128; the authors blur a one-hot map with a 51x51 Gaussian of sigma 3
HEATMAP_KERNEL = 51


def heatmap_targets(uv_norm: np.ndarray, present: np.ndarray, size: int = HEATMAP_SIZE) -> np.ndarray:
    """(42,2) joints as fractions of the input image -> (42,size,size) float32 targets, the authors' rule.

    A one-hot pixel at (int(x*size), int(y*size)) (skipped when outside), Gaussian-blurred (51x51, sigma
    3 at 128; both scale with `size`), divided by its max; absent hands are all zero.
    """
    scale = size / HEATMAP_SIZE
    sigma = HEATMAP_SIGMA * scale
    k = max(3, int(round(HEATMAP_KERNEL * scale)) | 1)
    out = np.zeros((NUM_JOINTS, size, size), np.float32)
    for j, (x, y) in enumerate(np.asarray(uv_norm)):
        if not present[j // JOINTS_PER_HAND] or not (np.isfinite(x) and np.isfinite(y)):
            continue
        xi, yi = int(x * size), int(y * size)
        if 0 <= xi < size and 0 <= yi < size:
            one = np.zeros((size, size), np.float32)
            one[yi, xi] = 1.0
            blurred = cv2.GaussianBlur(one, (k, k), sigma)
            out[j] = blurred / blurred.max()
    return out


def normalise(image_uint8: np.ndarray) -> torch.Tensor:
    """(H,W,3) uint8 RGB -> (3,H,W) ImageNet-normalised float32, the pose net's input."""
    x = image_uint8.astype(np.float32) / 255.0
    x = (x - np.asarray(IMAGENET_MEAN, np.float32)) / np.asarray(IMAGENET_STD, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


class PoseFrames(Dataset):
    """One H2O pose frame a sample, masked by its cached pseudo-depth like the authors' training.

    Returns image (3,S,S) normalised, heatmaps (42,S/4,S/4), present (2,) int64, z (42,) mm, xyz (42,3) mm,
    uv (42,2) in original-frame pixels (the target's, after augmentation), K (3,3), image_size (2,).
    """

    def __init__(self, root: str | Path, frames: list[h2o.PoseFrame], train: bool,
                 input_size: int = POSE_INPUT_SIZE, mask: bool = True,
                 thresholds: tuple[int, ...] | None = None, augmentation: PoseAugmentation | None = None,
                 seed: int = 0, cache_images: bool = False) -> None:
        self.root = h2o.check_root(root)
        self.frames = list(frames)
        self.cache_images = cache_images  # keep decoded frames and depth maps in memory (small datasets)
        self._cache: dict[tuple[int, str], np.ndarray] = {}
        self.train = train
        self.input_size = input_size
        self.heatmap_size = input_size // 4
        self.mask = mask
        self.thresholds = thresholds or (TRAIN_THRESHOLDS if train else EVAL_THRESHOLDS)
        self.augmentation = augmentation or PoseAugmentation()
        self.seed = seed
        self.epoch = 0
        self._intrinsics: dict[Path, h2o.Intrinsics] = {}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.frames)

    def intrinsics(self, frame: h2o.PoseFrame) -> h2o.Intrinsics:
        cam = self.root / frame.cam_dir
        if cam not in self._intrinsics:
            self._intrinsics[cam] = h2o.sequence_intrinsics(cam)
        return self._intrinsics[cam]

    def _read(self, i: int, kind: str, load) -> np.ndarray:
        if not self.cache_images:
            return load()
        if (i, kind) not in self._cache:
            self._cache[(i, kind)] = load()
        return self._cache[(i, kind)]

    def annotation(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, h2o.Intrinsics]:
        """(uv (42,2) px, xyz (42,3) mm, present (2,)) with absent hands zeroed, and the camera."""
        frame = self.frames[i]
        xyz_m, present = h2o.read_hand_pose(self.root / frame.sibling(h2o.HAND_POSE_DIR, ".txt"))
        cam = self.intrinsics(frame)
        uv = h2o.project(xyz_m, cam.matrix())
        absent = np.repeat(~present, JOINTS_PER_HAND)
        uv[absent] = 0.0
        xyz = xyz_m * 1000.0
        xyz[absent] = 0.0
        return uv, xyz, present, cam

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, i])
        frame = self.frames[i]
        image = self._read(i, "rgb", lambda: h2o.read_rgb(self.root / frame.rgb))
        uv, xyz, present, cam = self.annotation(i)
        h, w = image.shape[:2]
        threshold = int(rng.choice(self.thresholds))
        if self.mask and threshold > 0:
            q = self._read(i, "depth", lambda: h2o.read_depth_cache(self.root / frame.sibling(h2o.DEPTH_CACHE_DIR, ".png")))
            image = image * authors_mask(q, (h, w), threshold)[..., None].astype(np.uint8)
        sample = PoseSample(image, uv, present.copy(), xyz[:, 2].copy(), xyz)
        if self.train:
            sample, _ = augment_pose(sample, self.input_size, rng, self.augmentation)
        else:
            sample = resize(sample, self.input_size)
        uv_norm = sample.uv / self.input_size
        absent = np.repeat(~sample.present.astype(bool), JOINTS_PER_HAND)
        uv_norm[absent] = 0.0
        return {
            "image": normalise(sample.image),
            "heatmaps": torch.from_numpy(heatmap_targets(uv_norm, sample.present, self.heatmap_size)),
            "present": torch.from_numpy(sample.present.astype(np.int64)),
            "z": torch.from_numpy(sample.z.astype(np.float32)),
            "xyz": torch.from_numpy(sample.xyz.astype(np.float32)),
            "uv": torch.from_numpy((uv_norm * np.array([w, h])).astype(np.float32)),
            "K": torch.from_numpy(cam.matrix().astype(np.float32)),
            "image_size": torch.tensor([float(w), float(h)]),
            "threshold": torch.tensor(float(threshold)),
            "index": torch.tensor(i),
        }


# --- action clips ----------------------------------------------------------------------------------

class ActionClips(Dataset):
    """One action clip a sample: frames (20,135) float32, label (action_label - 1; -1 when hidden), id.

    All frame vectors are read once at construction (the authors' 1000 epochs would otherwise re-read
    100k small files each epoch); sampling and augmentation are per epoch.
    """

    def __init__(self, root: str | Path, clips: list[h2o.ActionClip], train: bool, pose_source: str = "gt",
                 object_source: str = "gt", pose_root: str | Path | None = None,
                 pose_folder: str = h2o.PRED_POSE_DIR, detector_folder: str = h2o.DETECTOR_DIR,
                 augmentation: ActionAugmentation | None = None, seed: int = 0, progress=None) -> None:
        self.root = h2o.check_root(root)
        self.clips = list(clips)
        self.train = train
        self.augmentation = augmentation or ActionAugmentation()
        self.seed = seed
        self.epoch = 0
        self.vectors: list[np.ndarray] = []
        self.frame_sizes: list[tuple[int, int]] = []
        for n, clip in enumerate(self.clips):
            self.vectors.append(h2o.clip_vectors(self.root, clip, pose_source, object_source,
                                             Path(pose_root) if pose_root else None, pose_folder, detector_folder))
            cam = h2o.sequence_intrinsics(self.root / clip.cam_dir)
            self.frame_sizes.append((cam.width, cam.height))
            if progress is not None:
                progress.update(n + 1)
        if progress is not None:
            progress.close()

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, i])
        vectors = self.vectors[i]
        idx = sample_indices(len(vectors), CLIP_LENGTH, "random" if self.train else "uniform", rng)
        frames = vectors[idx]
        if self.train:
            frames = augment_clip(frames, rng, self.frame_sizes[i], self.augmentation)
        label = self.clips[i].label
        return {
            "frames": torch.from_numpy(np.ascontiguousarray(frames, np.float32)),
            "label": torch.tensor(-1 if label is None else label - 1),
            "id": torch.tensor(self.clips[i].id),
        }
