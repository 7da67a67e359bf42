"""H2O layout reading, the synthetic generator, loaders and augmentations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from runtime.core.facts import H2O_INTRINSICS
from runtime.core.frame_vector import sample_indices
from sharp_ref import h2o
from sharp_ref.geometry import lift
from sharp_ref.training.augment import (
    PoseAugmentation,
    PoseSample,
    augment_pose,
    random_resized_crop_box,
    rotate,
    rotate_clip,
    vanish,
)
from sharp_ref.training.datasets import ActionClips, PoseFrames, heatmap_targets
from sharp_ref.training.synthetic_h2o import ACTION_LABELS, make_synthetic_h2o

SHARED_H2O = Path(__file__).resolve().parents[1].parent / "shared" / "h2o"
W, H = 1280, 720


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth_h2o")
    make_synthetic_h2o(root, {"train": 12, "val": 4, "test": 2}, {"train": 2, "val": 1, "test": 1}, seed=3)
    return root


# --- the real split lists ------------------------------------------------------------------------
def test_real_pose_split_lists():
    counts = {s: len(h2o.read_pose_split(h2o.split_file(SHARED_H2O, "pose", s))) for s in h2o.SPLITS}
    assert counts == {"train": 55742, "val": 11638, "test": 23391}
    first = h2o.read_pose_split(SHARED_H2O / "pose_train.txt")[0]
    assert first.cam_dir == Path("subject1/h1/0/cam4") and first.index == 0
    assert first.sibling(h2o.DEPTH_CACHE_DIR, ".png") == Path("subject1/h1/0/cam4/depth_est_low/000000.png")


def test_real_action_split_lists():
    train = h2o.read_action_split(SHARED_H2O / "action_train.txt")
    val = h2o.read_action_split(SHARED_H2O / "action_val.txt")
    test = h2o.read_action_split(SHARED_H2O / "action_test.txt")
    assert (len(train), len(val), len(test)) == (569, 122, 242)
    assert all(c.label is None for c in test) and all(1 <= c.label <= 36 for c in train + val)
    lengths = [len(c.frames) for c in train]
    assert (min(lengths), max(lengths)) == (22, 683)
    assert round(float(np.mean(lengths))) == 98
    assert (train[0].path, train[0].label, train[0].start_act, train[0].end_act) == ("subject1/h1/0", 16, 0, 61)


def test_split_names_and_bad_files(tmp_path):
    (tmp_path / "train_pose.txt").write_text("subject1/h1/0/cam4/rgb/000000.png\n")
    assert h2o.split_file(tmp_path, "pose", "train").name == "train_pose.txt"  # the authors' naming
    with pytest.raises(h2o.H2OError, match="no pose split list for 'val'"):
        h2o.split_file(tmp_path, "pose", "val")
    bad = tmp_path / "hand.txt"
    bad.write_text("1 2 3")
    with pytest.raises(h2o.H2OError, match=r"hand.txt: expected 128 numbers, found 3"):
        h2o.read_hand_pose(bad)
    (tmp_path / "a.txt").write_text("id path start_act\n1 x 0\n")
    with pytest.raises(h2o.H2OError, match="unexpected header"):
        h2o.read_action_split(tmp_path / "a.txt")


def test_yolo_labels_follow_the_authors_rule(tmp_path):
    # ascending confidence; per class the first line is kept; the last class first seen wins
    f = tmp_path / "000000.txt"
    f.write_text("2 0.5 0.5 0.2 0.1\n5 0.25 0.5 0.1 0.2\n2 0.1 0.1 0.1 0.1\n")
    box, label = h2o.read_yolo_labels(f, (W, H))
    assert label == 6
    np.testing.assert_allclose(box, [0.2 * W, 0.4 * H, 0.3 * W, 0.6 * H])
    assert h2o.read_yolo_labels(tmp_path / "missing.txt", (W, H)) == (None, None)


# --- the synthetic dataset -------------------------------------------------------------------------
def test_synthetic_layout(synth):
    cam = synth / "subject1/h1/0/cam4"
    for folder, suffix in (("rgb", ".png"), ("depth", ".png"), ("hand_pose", ".txt"), ("obj_pose", ".txt"),
                           ("depth_est_low", ".png"), ("action_label", ".txt")):
        assert (cam / folder / f"000000{suffix}").is_file(), folder
    import cv2

    rgb = cv2.imread(str(cam / "rgb/000000.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(cam / "depth/000000.png"), cv2.IMREAD_UNCHANGED)
    cache = cv2.imread(str(cam / "depth_est_low/000000.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (720, 1280, 3) and depth.dtype == np.uint16 and depth.shape == (720, 1280)
    assert cache.dtype == np.uint8 and cache.shape == (384, 384) and cache.max() == 255
    cam_k = h2o.sequence_intrinsics(cam)
    assert (cam_k.fx, cam_k.cx, cam_k.width) == (H2O_INTRINSICS["fx"], H2O_INTRINSICS["cx"], 1280)
    assert len((cam / "hand_pose/000000.txt").read_text().split()) == 128
    assert len(h2o.read_pose_split(synth / "pose_train.txt")) == 12
    assert len(h2o.read_action_split(synth / "action_train.txt")) == 2 * len(ACTION_LABELS)


def test_pose_frames_shapes_flags_and_projection(synth):
    frames = h2o.read_pose_split(synth / "pose_val.txt")
    data = PoseFrames(synth, frames, train=False, input_size=128)
    for i in range(len(data)):
        s = data[i]
        assert s["image"].shape == (3, 128, 128) and s["heatmaps"].shape == (42, 32, 32)
        xyz_m, present = h2o.read_hand_pose(synth / frames[i].sibling("hand_pose", ".txt"))
        np.testing.assert_array_equal(s["present"].numpy(), present.astype(np.int64))
        for hand in range(2):
            j = slice(21 * hand, 21 * hand + 21)
            if not present[hand]:
                assert float(s["heatmaps"][j].abs().sum()) == 0 and float(s["xyz"][j].abs().sum()) == 0
                continue
            X, Y, Z = xyz_m[j].T * 1000.0
            i_ = H2O_INTRINSICS
            u, v = i_["fx"] * X / Z + i_["cx"], i_["fy"] * Y / Z + i_["cy"]  # pinhole, written out
            np.testing.assert_allclose(s["uv"][j, 0].numpy(), u, atol=1e-2)
            np.testing.assert_allclose(s["uv"][j, 1].numpy(), v, atol=1e-2)
            np.testing.assert_allclose(s["z"][j].numpy(), Z, atol=1e-3)
            # lifting the projected joints with their depth gives the annotation back
            back = lift(s["uv"][None, j].double(), s["z"][None, j].double(), s["K"][None].double())[0]
            np.testing.assert_allclose(back.numpy(), s["xyz"][j].numpy(), atol=0.05)
            # heatmap peaks sit at the authors' pixel int(u / W * 32)
            hm = s["heatmaps"][j].reshape(21, -1).argmax(1)
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            np.testing.assert_array_equal((hm % 32).numpy()[inside], (u / W * 32).astype(int)[inside])
            np.testing.assert_array_equal((hm // 32).numpy()[inside], (v / H * 32).astype(int)[inside])


def test_masking_blanks_the_background(synth):
    frames = h2o.read_pose_split(synth / "pose_val.txt")[:1]
    masked = PoseFrames(synth, frames, train=False, input_size=128)[0]["image"]
    plain = PoseFrames(synth, frames, train=False, input_size=128, mask=False)[0]["image"]
    black = torch.tensor([-0.485 / 0.229, -0.456 / 0.224, -0.406 / 0.225]).reshape(3, 1, 1)
    blanked = (masked - black).abs().amax(0) < 1e-4
    assert 0.5 < float(blanked.float().mean()) < 0.999  # the far background (1.5 m) goes, hands and object stay
    assert float((plain - black).abs().amax(0).lt(1e-4).float().mean()) < 0.01


def test_heatmap_targets_rule():
    uv = np.full((42, 2), 0.5)
    uv[0] = (10.5 / 128, 30.9 / 128)
    uv[1] = (60.0 / 128, 3.0 / 128)
    hm = heatmap_targets(uv, np.array([True, False]))
    assert hm.shape == (42, 128, 128) and hm[0].max() == pytest.approx(1.0)
    assert np.unravel_index(hm[0].argmax(), hm[0].shape) == (30, 10)  # int(), not round()
    g = np.exp(-0.5 * (np.arange(3) / 3.0) ** 2)  # sigma 3
    np.testing.assert_allclose(hm[0, 30, 10:13] / hm[0, 30, 10], g, rtol=0.02)
    # the authors' cv2 blur reflects at the border: 3 px from the edge, the edge row is brightest
    assert np.unravel_index(hm[1].argmax(), hm[1].shape) == (0, 60)
    assert hm[21:].sum() == 0


# --- augmentations ---------------------------------------------------------------------------------
def marked_sample() -> PoseSample:
    """A frame with a red 31x31 patch at the left wrist and a green one at the right wrist."""
    image = np.zeros((H, W, 3), np.uint8)
    uv = np.zeros((42, 2))
    uv[0], uv[21] = (300.0, 200.0), (900.0, 500.0)
    for (u, v), colour in ((uv[0], (255, 0, 0)), (uv[21], (0, 255, 0))):
        image[int(v) - 15:int(v) + 16, int(u) - 15:int(u) + 16] = colour
    z = np.arange(42, dtype=np.float64)
    return PoseSample(image, uv, np.array([True, False]), z, np.zeros((42, 3)))


def colour_at(image: np.ndarray, uv: np.ndarray) -> tuple[int, ...]:
    """The patch colour under a point, as (255,0,0) / (0,255,0) / (0,0,0)."""
    px = image[int(round(uv[1])), int(round(uv[0]))]
    return tuple(255 if c > 127 else 0 for c in px)


def test_flips_swap_hands_and_keep_points_on_their_pixels():
    kinds = set()
    cfg = PoseAugmentation(flip_p=1.0, geometry_weights=(1.0, 0.0, 0.0))
    for seed in range(12):
        s0 = marked_sample()
        s, swapped = augment_pose(s0, 256, np.random.default_rng(seed), cfg)
        left_colour, right_colour = colour_at(s.image, s.uv[0]), colour_at(s.image, s.uv[21])
        if swapped:  # one mirror: what is now called left is the old right hand, with all its labels
            assert (left_colour, right_colour) == ((0, 255, 0), (255, 0, 0))
            assert s.present.tolist() == [False, True] and s.z[0] == 21 and s.z[21] == 0
            kinds.add("mirror")
        else:  # both flips: a half turn, hands keep their names
            assert (left_colour, right_colour) == ((255, 0, 0), (0, 255, 0))
            assert s.present.tolist() == [True, False]
            np.testing.assert_allclose(s.uv[0], ((W - 1 - 300) * 0.2, (H - 1 - 200) * 256 / 720))
            kinds.add("half turn")
    assert kinds == {"mirror", "half turn"}


def test_rotation_moves_points_with_the_image():
    s = rotate(marked_sample(), 25.0)
    assert colour_at(s.image, s.uv[0]) == (255, 0, 0) and colour_at(s.image, s.uv[21]) == (0, 255, 0)


def test_random_crop_on_a_16_9_frame_is_the_centre_square():
    for seed in range(5):  # a square of >= 0.7 of the area never fits: albumentations' fallback
        assert random_resized_crop_box(720, 1280, np.random.default_rng(seed), (0.7, 1.0), (1.0, 1.0)) == (280, 0, 720, 720)
    x0, y0, w, h = random_resized_crop_box(1000, 1000, np.random.default_rng(0), (0.7, 1.0), (1.0, 1.0))
    assert w == h and 0.69 * 1e6 <= w * h <= 1e6 and 0 <= x0 <= 1000 - w


def test_clip_rotation_and_vanishing():
    frames = np.zeros((20, 135), np.float32)
    frames[:, 0:3] = (0.5 + 100 / W, 0.5, 0.4)  # left wrist 100 px right of the centre, z 0.4 m
    frames[:, 126:134] = 0.5
    frames[:, 134] = 3
    out = rotate_clip(frames, 90.0, (W, H))
    np.testing.assert_allclose(out[0, 0:3], (0.5, 0.5 + 100 / H, 0.4), atol=1e-6)  # +x turns to +y
    assert np.all(out[:, 63:126] == 0)  # the absent right hand stays absent
    assert np.all(out[:, 134] == 3)
    v = vanish(frames, 2)
    assert np.all(v[:, 126:134] == 0) and np.all(v[:, :126] == frames[:, :126]) and np.all(v[:, 134] == 3)


# --- action clips ----------------------------------------------------------------------------------
def test_action_clip_vectors_from_ground_truth(synth):
    clips = h2o.read_action_split(synth / "action_val.txt")
    data = ActionClips(synth, clips, train=False)
    clip = clips[0]
    sample = data[0]
    assert sample["frames"].shape == (20, 135) and int(sample["label"]) == clip.label - 1
    f = clip.start_act + int(sample_indices(len(clip.frames))[5])
    cam = synth / clip.cam_dir
    xyz, present = h2o.read_hand_pose(cam / "hand_pose" / f"{f:06d}.txt")
    obj_id, pts = h2o.read_obj_pose(cam / "obj_pose" / f"{f:06d}.txt")
    i_ = H2O_INTRINSICS
    u = i_["fx"] * xyz[21, 0] / xyz[21, 2] + i_["cx"]
    v = sample["frames"][5].numpy()
    np.testing.assert_allclose(v[63:66], (u / W, (i_["fy"] * xyz[21, 1] / xyz[21, 2] + i_["cy"]) / H, xyz[21, 2]), rtol=1e-5)
    pu = i_["fx"] * pts[:, 0] / pts[:, 2] + i_["cx"]
    assert v[126] == pytest.approx(pu.min() / W, rel=1e-5) and v[128] == pytest.approx(pu.max() / W, rel=1e-5)
    assert v[134] == obj_id
    test_sample = ActionClips(synth, h2o.read_action_split(synth / "action_test.txt"), train=False)[0]
    assert int(test_sample["label"]) == -1


def test_action_clip_vectors_from_predictions_and_detector(synth, tmp_path):
    clip = h2o.read_action_split(synth / "action_val.txt")[0]
    pose_root = tmp_path / "poses"
    det = synth / clip.cam_dir / "det_test"
    det.mkdir(exist_ok=True)
    for n, f in enumerate(clip.frames):
        p = pose_root / clip.cam_dir / h2o.PRED_POSE_DIR / f"{f:06d}.txt"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(" ".join(["640 360 500"] * 42))
        if n % 2 == 0:  # odd frames have no detection: zero box, GT label kept
            (det / f"{f:06d}.txt").write_text("4 0.5 0.5 0.25 0.5\n")
    v = h2o.clip_vectors(synth, clip, "pred", "detector", pose_root, h2o.PRED_POSE_DIR, "det_test")
    np.testing.assert_allclose(v[:, :126], np.tile([0.5, 0.5, 0.5], (len(v), 42)), rtol=1e-6)
    np.testing.assert_allclose(v[0, 126:135], [0.375, 0.25, 0.625, 0.25, 0.375, 0.75, 0.625, 0.75, 5])
    gt_id, _ = h2o.read_obj_pose(synth / clip.cam_dir / "obj_pose" / f"{clip.start_act + 1:06d}.txt")
    assert np.all(v[1, 126:134] == 0) and v[1, 134] == gt_id
