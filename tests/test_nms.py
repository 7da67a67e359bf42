"""Bounded compiled detector NMS: the runtime's selection equals the reference's (official YOLOv7) exactly.

The reference is `sharp_ref.yolov7_nms` (torch, torchvision's arithmetic); the runtime is
`runtime.core.detection.non_max_suppression` (numpy candidates + onnxruntime's NonMaxSuppression kernel).
Equal means the same rows in the same order, bit for bit: kept boxes, scores and classes.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import onnx
import pytest
import torch

from runtime.core import detection as R
from runtime.core import nms
from runtime.core.facts import DETECTOR_CLASS_OFFSET, DETECTOR_MAX_DETECTIONS, DETECTOR_MAX_NMS_CANDIDATES, stage_facts
from runtime.models import DetectorModel
from runtime.session import RuntimeModelError
from sharp_ref import yolov7_nms as ref

NC = 8


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """The reference loops over kept boxes with small tensor ops: extra threads only add contention."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def clustered_predictions(n: int, clusters: int, seed: int, nc: int = NC, one_class: bool = False,
                          spread: float = 1.0) -> np.ndarray:
    """(1, n, 5+nc) decoded predictions: boxes jittered around `clusters` objects, so same-class IoUs
    spread over the whole 0..1 range (many near 0.45; `spread` < 1 packs them tighter); scores on a 0.01
    grid, so there are many ties; one row in ten has two equally best classes; one box in twenty (x
    spread) has a class other than its cluster's."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(20, 620, (clusters, 2))
    size = rng.uniform(10, 90, (clusters, 2))
    k = rng.integers(0, clusters, n)
    wh = size[k] * np.exp(rng.normal(0, 0.2 * spread, (n, 2)))
    xy = centre[k] + rng.normal(0, 0.15 * spread, (n, 2)) * wh
    obj = np.round(rng.uniform(0.55, 1.0, n), 2)
    cls = np.zeros(n, np.int64) if one_class else k % nc
    stray = rng.random(n) < 0.05 * spread
    cls[stray] = rng.integers(0, nc, stray.sum())
    scores = rng.uniform(0, 0.5, (n, nc))
    scores[np.arange(n), cls] = np.round(rng.uniform(0.5, 1.0, n), 2)
    twin = rng.random(n) < 0.1
    scores[twin, (cls[twin] + 1) % nc] = scores[twin, cls[twin]]  # a tie between two classes
    return np.concatenate([xy, wh, obj[:, None], scores], 1).astype(np.float32)[None]


def reference(p: np.ndarray, **kw) -> list[np.ndarray]:
    return [d.numpy() for d in ref.non_max_suppression(torch.from_numpy(p), **kw)]


def assert_same_selection(p: np.ndarray, **kw) -> list[np.ndarray]:
    want = reference(p, **kw)
    got = R.non_max_suppression(p, **kw)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.shape == w.shape and g.dtype == np.float32
        np.testing.assert_array_equal(g, w)  # same boxes, scores, classes, in the same order
    return got


def near_threshold_pairs(det: np.ndarray, iou: float, band: float, first: int = 1500) -> int:
    """Same-class pairs among the `first` best candidates whose IoU lies within `band` of `iou`."""
    det = det[np.argsort(-det[:, 4], kind="stable")[:first]]
    count = 0
    for i in range(len(det) - 1):
        same = det[i + 1:][det[i + 1:, 5] == det[i, 5]]
        if len(same):
            count += int((np.abs(R.box_iou(det[i, :4], same[:, :4]) - iou) < band).sum())
    return count


# --- the kernel ------------------------------------------------------------------------------------
def test_hand_encoded_nms_model_is_valid():
    model = onnx.load_from_string(nms.nms_model())
    onnx.checker.check_model(model, full_check=True)
    assert [n.op_type for n in model.graph.node] == ["NonMaxSuppression"]
    assert [i.name for i in model.graph.input] == ["boxes", "scores", "max_keep", "iou_threshold"]


def test_kernel_worked_answers():
    # A (0..10)^2 0.9; B (1..11)^2 0.8: IoU 81/119 = 0.68 -> suppressed at 0.45, kept at 0.7;
    # C far away 0.7; D = A with score 0.9 at a higher index: tie with A -> A first, D suppressed.
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60], [0, 0, 10, 10]], np.float32)
    scores = np.array([0.9, 0.8, 0.7, 0.9], np.float32)
    assert nms.greedy_nms(boxes, scores, 0.45).tolist() == [0, 2]
    assert nms.greedy_nms(boxes, scores, 0.7).tolist() == [0, 1, 2]
    assert nms.greedy_nms(boxes, scores, 0.45, max_keep=1).tolist() == [0]
    assert nms.greedy_nms(boxes[[3, 0]], scores[[3, 0]], 0.45).tolist() == [0]  # the lower index wins the tie
    assert nms.greedy_nms(boxes, scores, 1.0).tolist() == [0, 3, 1, 2]  # nothing exceeds IoU 1
    assert nms.greedy_nms(boxes[:0], scores[:0], 0.45).tolist() == []
    assert nms.greedy_nms(boxes, scores, 0.45, max_keep=0).tolist() == []
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        nms.greedy_nms(boxes, scores, 1.5)


def test_iou_exactly_at_the_threshold_is_decided_as_torchvision():
    """IoU > threshold suppresses; the float32 IoU is compared with the threshold in double precision.
    At 0.45: A (0..10) x (0..1), B (1..20) x (0..1): 9 / 20 = 0.45 exactly; float32 0.45 is below it,
    so B stays. At 0.3: A (0..5), B (2..10): 3 / 10, whose float32 is above 0.3, so B goes (a kernel fed
    float32(0.3) as its threshold would keep it: float32_threshold feeds the float32 just below)."""
    for b_box, t, kept in (((1, 0, 20, 1), 0.45, [0, 1]), ((2, 0, 10, 1), 0.3, [0])):
        a_box = (0, 0, 10, 1) if t == 0.45 else (0, 0, 5, 1)
        boxes = np.array([a_box, b_box], np.float32)
        scores = np.array([0.9, 0.8], np.float32)
        assert ref.box_nms(torch.from_numpy(boxes), torch.from_numpy(scores), t).tolist() == kept
        assert nms.greedy_nms(boxes, scores, t).tolist() == kept
    assert nms.float32_threshold(0.3) < np.float32(0.3) and nms.float32_threshold(0.45) == np.float32(0.45)


# --- the whole rule against the reference --------------------------------------------------------
def test_pairs_at_the_threshold_are_decided_as_the_reference():
    """1,000 same-class pairs whose real IoU is 0.45 +- 1e-5 at random places and classes, in one image
    (rows 2 px apart never touch): float32 rounding of the class-shifted corners, the IoU and the
    threshold all decide here. OpenCV's double-precision NMSBoxesBatched gets ~40% of such pairs
    differently; the runtime must get none."""
    rng = np.random.default_rng(8)
    pairs = 1000
    x, d = rng.uniform(0, 600, pairs), rng.uniform(0.5, 1.5, pairs)
    inter = 10 - d
    length = inter / 0.45 - 10 + inter + rng.normal(0, 1e-5, pairs)  # union 10 + length - inter = inter / 0.45
    cls = rng.integers(0, NC, pairs)
    p = np.zeros((1, 2 * pairs, 5 + NC), np.float32)
    rows = 2.0 * np.arange(pairs) + 0.5
    p[0, 0::2, :5] = np.stack([x + 5, rows, np.full(pairs, 10.0), np.ones(pairs), np.full(pairs, 0.9)], 1)
    p[0, 1::2, :5] = np.stack([x + d + length / 2, rows, length, np.ones(pairs), np.full(pairs, 0.9)], 1)
    p[0, 0::2][np.arange(pairs), 5 + cls] = 1.0
    p[0, 1::2][np.arange(pairs), 5 + cls] = 0.9
    (det,) = assert_same_selection(p, max_det=None)
    assert pairs < len(det) < 2 * pairs  # some second boxes survive, some do not


@pytest.mark.parametrize("seed,clusters,spread", [(0, 250, 1.0), (1, 25, 0.6)])
def test_25000_clustered_candidates_select_exactly_as_the_reference(seed, clusters, spread):
    p = clustered_predictions(25000, clusters, seed, spread=spread)
    (det,) = assert_same_selection(p)
    cands = R.candidates(p[0])
    assert len(cands) == 25000  # every row passes the 0.25 threshold
    if spread == 1.0:  # the 300 cap ends the pass early
        assert len(det) == DETECTOR_MAX_DETECTIONS
    else:  # fewer than 300 survive: every candidate goes through the kernel
        assert len(det) < DETECTOR_MAX_DETECTIONS
    assert near_threshold_pairs(cands, 0.45, 0.005) > 50  # the IoU threshold really is exercised
    assert len(np.unique(det[:, 4])) < len(det)  # and so are equal scores among the kept


def test_all_one_class_and_single_class_models():
    assert_same_selection(clustered_predictions(25000, 280, seed=2, one_class=True))
    p = clustered_predictions(3000, 60, seed=3)[..., :6]  # nc = 1: score = objectness
    (det,) = assert_same_selection(p)
    assert len(det) and (det[:, 5] == 0).all()


def test_more_than_30000_candidates_are_capped_by_score():
    p = clustered_predictions(DETECTOR_MAX_NMS_CANDIDATES + 5000, 290, seed=4)
    assert_same_selection(p)
    (det,) = assert_same_selection(p, max_det=None)
    cands, everything = R.candidates(p[0]), R.candidates(p[0], max_candidates=10 ** 6)
    assert len(cands) == DETECTOR_MAX_NMS_CANDIDATES < len(everything)
    order = np.argsort(-everything[:, 4], kind="stable")  # the cap keeps the 30,000 best, ties by index
    np.testing.assert_array_equal(cands, everything[order[:DETECTOR_MAX_NMS_CANDIDATES]])
    (uncapped,) = R.non_max_suppression(p, max_det=None, max_candidates=10 ** 6)
    assert len(uncapped) > len(det)  # the dropped 5,000 would have added detections


def test_more_than_300_kept_are_cut_to_the_best_300():
    p = clustered_predictions(6000, 1500, seed=5)
    (everything,) = assert_same_selection(p, max_det=None)
    (capped,) = assert_same_selection(p)
    assert len(everything) > 2 * DETECTOR_MAX_DETECTIONS
    np.testing.assert_array_equal(capped, everything[:DETECTOR_MAX_DETECTIONS])


def test_no_candidates_and_batches():
    p = clustered_predictions(500, 10, seed=6)
    low = p.copy()
    low[..., 4] = 0.2  # objectness at or below 0.25: nothing passes
    weak = p.copy()
    weak[..., 4], weak[..., 5:] = 0.5, 0.4  # objectness passes, 0.5 x 0.4 = 0.2 does not
    got = assert_same_selection(np.concatenate([low, weak, p]))
    assert got[0].shape == (0, 6) and got[1].shape == (0, 6) and len(got[2]) > 0
    (one,) = R.non_max_suppression(p[0])  # a single image without its batch axis
    np.testing.assert_array_equal(one, got[2])


def test_broken_boxes_never_suppress_as_in_the_reference():
    """NaN coordinates and negative sizes: IoU arithmetic gives no overlap in the reference; the compiled
    kernel would reorder corners or drop NaNs, so such boxes go in empty."""
    p = clustered_predictions(2000, 40, seed=7)
    p[0, ::7, 2] *= -1  # negative widths
    p[0, 3::11, 1] = np.nan
    p[0, 5::13, 5:] = np.nan  # NaN class scores: the reference's max propagates NaN, the row is dropped
    assert_same_selection(p)


def test_class_offset_is_the_official_one():
    # Two identical boxes of classes 0 and 1 do not suppress each other: class 1 sits 4096 px away.
    p = np.zeros((1, 2, 5 + NC), np.float32)
    p[0, :, :5] = [100, 100, 50, 50, 0.9]
    p[0, 0, 5], p[0, 1, 6] = 1.0, 0.8
    (det,) = assert_same_selection(p)
    assert det[:, 5].tolist() == [0, 1] and DETECTOR_CLASS_OFFSET == 4096


def test_thresholds_outside_0_1_are_refused_clearly():
    io = SimpleNamespace(get_inputs=lambda: [SimpleNamespace(name="images", shape=["B", 3, 640, 640])],
                         get_outputs=lambda: [SimpleNamespace(name="predictions")])
    for key, value in (("conf_threshold", 1.5), ("iou_threshold", -0.1), ("iou_threshold", float("nan"))):
        stage = SimpleNamespace(path=Path("detector.onnx"), session=io, facts={**stage_facts("detector"), key: value})
        with pytest.raises(RuntimeModelError, match=r"detector.onnx: metadata thresholds must lie in \[0, 1\]"):
            DetectorModel(stage)
    with pytest.raises(ValueError, match=r"conf_threshold must be in \[0, 1\]"):
        R.non_max_suppression(clustered_predictions(10, 2, seed=9), conf_threshold=-0.5)
