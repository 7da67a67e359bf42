"""The contract is built from runtime.core.facts and serialises exactly as the published shapes say."""

from __future__ import annotations

import json

from runtime.core import contract as C
from runtime.core.facts import DEFAULT_THRESHOLD, DEFAULT_THRESHOLD_U8, RESAMPLE_RULES, stage_facts


def _specs(*specs: tuple) -> list[dict]:
    return [{"name": n, "shape": list(s), "dtype": "float32"} for n, s in specs]


# Written out by hand from the README's contract tables (not derived from the code under test).
POSE_OUT = _specs(("heatmaps", ("batch", 42, 128, 128)), ("handedness", ("batch", 2, 2)), ("z", ("batch", 42)),
                  ("uv", ("batch", 42, 2)), ("xyz", ("batch", 42, 3)))
CAMERA_IN = _specs(("K", ("batch", 3, 3)), ("image_size", ("batch", 2)), ("threshold", (1,)))
EXPECTED = {
    "depth": {"inputs": _specs(("image", ("batch", 3, 384, 384))), "outputs": _specs(("depth", ("batch", 384, 384)))},
    "pose": {"inputs": _specs(("image", ("batch", 3, 512, 512)), ("depth", ("batch", 1, "depth_h", "depth_w")))
             + CAMERA_IN, "outputs": POSE_OUT},
    "action": {"inputs": _specs(("frames", ("batch", 20, 135))), "outputs": _specs(("logits", ("batch", 36)))},
    "detector": {"inputs": _specs(("images", ("batch", 3, 640, 640))),
                 "outputs": _specs(("predictions", ("batch", "anchors", "5+nc")))},
    "frame": {"inputs": _specs(("image_depth", ("batch", 3, 384, 384)), ("image", ("batch", 3, 512, 512))) + CAMERA_IN,
              "outputs": POSE_OUT + _specs(("depth", ("batch", 384, 384)))},
}
EXPECTED_DETECTOR_NMS = {
    "inputs": _specs(("images", ("batch", 3, 640, 640)), ("conf_threshold", (1,)), ("iou_threshold", (1,))),
    "outputs": _specs(("predictions", ("batch", "anchors", "5+nc")), ("detections", ("detections", 7))),
}


def test_every_stage_serialises_byte_for_byte_as_published():
    assert set(C.STAGES) == set(EXPECTED)
    for stage, contract in C.STAGES.items():
        got = C.encode(contract.as_dict())
        assert got == json.dumps(EXPECTED[stage], sort_keys=True), stage
        assert json.dumps(contract.as_dict()) == json.dumps(EXPECTED[stage]), stage  # key order too
    assert json.dumps(C.DETECTOR_NMS.as_dict()) == json.dumps(EXPECTED_DETECTOR_NMS)


def test_a_depth_size_changes_only_the_depth_shapes():
    got = C.depth_contract(252).as_dict()
    assert got == {"inputs": _specs(("image", ("batch", 3, 252, 252))), "outputs": _specs(("depth", ("batch", 252, 252)))}


def test_version_1_2_is_a_minor_step_that_reads_older_files():
    assert C.CONTRACT_VERSION == "1.2"
    assert C.major("1.0") == C.major("1.1") == C.major(C.CONTRACT_VERSION) == 1


def test_the_mask_threshold_is_120_of_255():
    assert DEFAULT_THRESHOLD_U8 == 120 and DEFAULT_THRESHOLD == 120.0 / 255.0
    assert round(DEFAULT_THRESHOLD, 4) == 0.4706


def test_pose_and_detector_facts_name_their_resize_rule():
    for stage in ("pose", "detector"):
        assert stage_facts(stage)["resample"] == "cv2_linear" and "cv2_linear" in RESAMPLE_RULES
    assert stage_facts("frame")["pose"]["resample"] == "cv2_linear"
    assert stage_facts("pose")["soft_argmax"] == stage_facts("frame")["pose"]["soft_argmax"] == "marginals"
    assert stage_facts("depth")["resample"] == "pil_bilinear"
    assert stage_facts("pose")["resize"] == "bilinear to 512x512 (cv2.INTER_LINEAR)"  # the 1.0 text, unchanged
