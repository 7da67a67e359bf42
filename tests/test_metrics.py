"""runtime.core.metrics against answers worked out by hand."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from runtime.core.metrics import HandErrorAccumulator, handedness_present, joint_errors, mpjpe, top1_accuracy


def offset(gt: np.ndarray, left: tuple[float, float, float], right: tuple[float, float, float]) -> np.ndarray:
    pred = gt.copy()
    pred[:21] += left
    pred[21:] += right
    return pred


@pytest.fixture()
def two_frames() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    gt = rng.uniform(-200, 600, (2, 42, 3))
    pred = np.stack([offset(gt[0], (3, 4, 0), (0, 0, 12)),   # left 5 mm, right 12 mm
                     offset(gt[1], (30, 40, 0), (1, 2, 2))])  # left 50 mm (unannotated), right 3 mm
    return pred, gt


def test_joint_errors_are_euclidean():
    gt = np.zeros((1, 42, 3))
    pred = gt.copy()
    pred[0, :, 0], pred[0, :, 1] = 3.0, 4.0
    np.testing.assert_allclose(joint_errors(pred, gt), np.full((1, 42), 5.0))


def test_mpjpe_annotated_hands_only(two_frames):
    pred, gt = two_frames
    present = np.array([[True, True], [False, True]])
    r = mpjpe(pred, gt, present)
    # left: frame 0 only -> 5; right: (12 + 3) / 2 = 7.5; both: mean of the two hands = 6.25
    assert r["left"] == pytest.approx(5.0)
    assert r["right"] == pytest.approx(7.5)
    assert r["both"] == pytest.approx(6.25)
    assert (r["left_frames"], r["right_frames"]) == (1, 2)


def test_mpjpe_also_needs_predicted_presence(two_frames):
    pred, gt = two_frames
    present = np.array([[True, True], [False, True]])
    predicted = np.array([[True, False], [True, True]])  # right hand of frame 0 missed
    r = mpjpe(pred, gt, present, predicted)
    assert r["left"] == pytest.approx(5.0)
    assert r["right"] == pytest.approx(3.0)
    assert r["both"] == pytest.approx(4.0)


def test_per_frame_mean_then_mean_over_frames():
    gt = np.zeros((2, 42, 3))
    pred = gt.copy()
    pred[0, :21:2, 2] = 10.0  # 11 of 21 left joints off by 10: frame mean 110/21
    pred[1, :21, 2] = 1.0     # frame mean 1
    r = mpjpe(pred, gt, np.array([[True, False], [True, False]]))
    assert r["left"] == pytest.approx((110 / 21 + 1.0) / 2)
    assert math.isnan(r["right"]) and r["right_frames"] == 0
    assert r["both"] == pytest.approx(r["left"])  # a hand never seen does not drag "both" to NaN


def test_streaming_equals_one_shot(two_frames):
    pred, gt = two_frames
    present = np.array([[True, True], [True, True]])
    acc = HandErrorAccumulator()
    acc.update(pred[:1], gt[:1], present[:1])
    acc.update(pred[1:], gt[1:], present[1:])
    assert acc.result() == mpjpe(pred, gt, present)
    assert acc.result()["left"] == pytest.approx(27.5)  # (5 + 50) / 2


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="matching"):
        joint_errors(np.zeros((1, 42, 3)), np.zeros((1, 21, 3)))


def test_handedness_present_is_argmax_one():
    logits = np.array([[[0.1, 0.9], [2.0, -1.0]], [[-3.0, -2.0], [0.0, 0.0]]])
    np.testing.assert_array_equal(handedness_present(logits), [[True, False], [True, False]])  # ties: absent


def test_top1_accuracy():
    logits = np.array([[0.1, 2.0, 0.3], [5.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert top1_accuracy(logits, np.array([1, 0, 0])) == pytest.approx(2 / 3)
    assert top1_accuracy(np.array([2, 2]), np.array([2, 1])) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        top1_accuracy(np.array([1, 2]), np.array([1]))


def test_metrics_import_without_torch():
    code = "import sys, runtime.core.metrics; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
